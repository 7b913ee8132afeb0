"""Sub-pixel centre of a detected hole (paper §III-A: "a binary mask ... greyscale thresholding and
centroids computation").

Inside a detector box the hole is a dark ellipse; the speckle pattern around it has dark dots
too, many touching the rim.  So:

1. Otsu threshold of the box's neighbourhood -> dark pixels, cut to the box grown a little (the
   hole's ellipse touches its box's four sides, so darker pixels beyond are speckle or
   background); the dark component at the box centre.
2. Morphological opening by an ellipse homothetic to the hole (``shape_fraction`` of its
   axes): the opening of a convex set by a smaller homothetic copy is the set itself, while
   speckles clinging to the rim, narrower than the element, are cut off -> the hole's mask.
3. Sub-pixel rim points: along rays from the mask centroid, the crossing of the grey level half
   way between hole and paper, kept where it agrees with the mask's ellipse and, when the
   speckle ink is measurably lighter than the hole, where the profile goes from hole straight
   to paper, not through ink (a touching speckle moves the crossing outward).
4. A least-squares ellipse through the kept points, re-gated asymmetrically (a speckle only
   pushes a crossing outward).
5. The fit must agree with its box (centre and size, `HoleCentreConfig`); otherwise the rays
   are cast again from the box centre; failing that, the mask's centroid or the box centre is
   returned with a larger uncertainty.
6. Grey-level refinement (`fit_grey_rim`): the ellipse seeds a model of the image around the
   rim, I(x) = lo + (hi - lo) Phi(d(x) / s), d the signed distance to the ellipse and s the
   edge blur, fitted by robust Levenberg-Marquardt to every pixel near the rim.  The loss is
   asymmetric: darker than the model (ink merged with the rim) redescends, brighter (paper where
   the model says hole) never does, so ink pulls no more than it weighs while the hole cannot
   grow over paper.  Graduated: wide robust scales first (a basin that converges from the
   seed), then a narrow one that rejects the ink the wide one still half-weighs.

The centre is the centre of the rim ellipse.  The image of a circle's centre is not quite that
(perspective); the localize stage corrects it with the hole normal of the reconstructed surface
(`vision.localize.circle_centre_shift_px`).  The measured errors are in the detector's
MODEL_CARD.md.  Known limit: where ink as dark as the hole merges with a long stretch of a thin
(grazing) rim the data do not say where the rim is.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import ndtr

from peghole_cli.config import HoleCentreConfig
from peghole_cli.vision.rim_edges import first_rise

_DEFAULT = HoleCentreConfig()


@dataclass(frozen=True)
class HoleCentre:
    centre_xy: np.ndarray  # the rim ellipse's centre, image px
    sigma_px: float
    ellipse: tuple  # cv2 RotatedRect ((cx, cy), (axis, axis), angle_deg), image px
    mask: np.ndarray  # uint8 0/255 over the ROI
    origin_xy: tuple[int, int]  # ROI top-left in the image
    n_rim_points: int


def _roi(shape: tuple[int, int], box: np.ndarray, grow: float) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = (float(v) for v in box)
    m = grow * max(x1 - x0, y1 - y0) + 3
    h, w = shape
    return (max(int(np.floor(x0 - m)), 0), max(int(np.floor(y0 - m)), 0),
            min(int(np.ceil(x1 + m)), w), min(int(np.ceil(y1 + m)), h))


def _component_at(bw: np.ndarray, c_xy: np.ndarray, scale: float) -> np.ndarray | None:
    """The connected component of ``bw`` at (or, failing that, nearest to) ``c_xy``."""
    n, labels, stats, cents = cv2.connectedComponentsWithStats(bw, connectivity=4)
    if n <= 1:
        return None
    ix, iy = int(round(c_xy[0])), int(round(c_xy[1]))
    if 0 <= iy < bw.shape[0] and 0 <= ix < bw.shape[1] and labels[iy, ix] > 0:
        best = labels[iy, ix]
    else:
        d = np.linalg.norm(cents[1:] - c_xy, axis=1) / max(scale, 1.0)
        area = stats[1:, cv2.CC_STAT_AREA].astype(float)
        best = 1 + int(np.argmin(d - 0.5 * area / max(area.max(), 1.0)))
    return np.where(labels == best, 255, 0).astype(np.uint8)


def _moment_ellipse(mask: np.ndarray):
    """(centre, semi-axes (a >= b), angle of a [rad]) of a filled ellipse with mask's moments."""
    m = cv2.moments(mask, binaryImage=True)
    if m["m00"] < 4:
        return None
    c = np.array([m["m10"] / m["m00"], m["m01"] / m["m00"]])
    cov = np.array([[m["mu20"], m["mu11"]], [m["mu11"], m["mu02"]]]) / m["m00"]
    w, v = np.linalg.eigh(cov)
    a, b = 2.0 * np.sqrt(np.maximum(w[::-1], 1e-6))
    return c, (a, b), float(np.arctan2(v[1, 1], v[0, 1]))


def _ellipse_kernel(a: float, b: float, ang: float) -> np.ndarray:
    half = int(np.ceil(max(a, b))) + 1
    k = np.zeros((2 * half + 1, 2 * half + 1), np.uint8)
    cv2.ellipse(k, (half, half), (max(int(round(a)), 1), max(int(round(b)), 1)),
                np.degrees(ang), 0, 360, 1, -1)
    return k


def hole_mask(roi: np.ndarray, box_local: np.ndarray, p: HoleCentreConfig = _DEFAULT):
    """Binary mask (uint8 0/255) of the hole in the ROI and its moment ellipse, or None."""
    blur = cv2.GaussianBlur(roi, (3, 3), 0)
    _, bw = cv2.threshold(blur, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    bw_w, bw_h = box_local[2] - box_local[0], box_local[3] - box_local[1]
    # The hole's ellipse touches the four sides of its box: dark pixels beyond the box (grown for
    # a network box's error) are speckle or background, never hole.
    g = max(p.box_grow_px, p.box_grow_fraction * max(bw_w, bw_h))
    inside = np.zeros_like(bw)
    inside[max(int(np.floor(box_local[1] - g)), 0):max(int(np.ceil(box_local[3] + g)) + 1, 0),
           max(int(np.floor(box_local[0] - g)), 0):max(int(np.ceil(box_local[2] + g)) + 1, 0)] = 255
    bw = cv2.bitwise_and(bw, inside)
    c_box = np.array([(box_local[0] + box_local[2]) / 2, (box_local[1] + box_local[3]) / 2])
    k = int(np.clip(0.45 * min(bw_w, bw_h), 3, 31)) | 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k))
    first = cv2.morphologyEx(bw, cv2.MORPH_OPEN, disc)
    comp = _component_at(first, c_box, min(bw_w, bw_h))
    if comp is None:
        comp = _component_at(bw, c_box, min(bw_w, bw_h))
        if comp is None:
            return None
    mask = comp
    for _ in range(2):
        ell = _moment_ellipse(mask)
        if ell is None:
            return None
        c, (a, b), ang = ell
        kern = _ellipse_kernel(p.shape_fraction * a, p.shape_fraction * b, ang)
        opened = cv2.morphologyEx(bw, cv2.MORPH_OPEN, kern)
        new = _component_at(opened, c, b)
        if new is None:
            break
        mask = new
    ell = _moment_ellipse(mask)
    return (mask, ell) if ell is not None else None


def _rim_crossings(roi_f: np.ndarray, c0: np.ndarray, r_max: float, level: float,
                   p: HoleCentreConfig):
    """First crossing of ``level`` (dark → bright) along ``p.n_rays`` rays from c0: angles,
    radii."""
    th = np.linspace(0, 2 * np.pi, p.n_rays, endpoint=False)
    r = np.arange(0.0, r_max, p.ray_step_px, dtype=np.float32)
    xs = (c0[0] + np.cos(th)[:, None] * r[None, :]).astype(np.float32)
    ys = (c0[1] + np.sin(th)[:, None] * r[None, :]).astype(np.float32)
    prof = cv2.remap(roi_f, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    rr = first_rise(prof, r, level)
    ok = np.isfinite(rr)
    return th[ok], rr[ok]


def _ellipse_radius(th: np.ndarray, a: float, b: float, ang: float) -> np.ndarray:
    phi = th - ang
    return a * b / np.maximum(np.hypot(b * np.cos(phi), a * np.sin(phi)), 1e-9)


def _residuals(pts: np.ndarray, ell) -> np.ndarray:
    """Approximate signed radial distance of points to a cv2 RotatedRect ellipse [px]."""
    (cx, cy), (w, h), ang = ell
    t = np.deg2rad(ang)
    dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
    u = np.cos(t) * dx + np.sin(t) * dy
    v = -np.sin(t) * dx + np.cos(t) * dy
    rho = np.hypot(u, v)
    return rho - _ellipse_radius(np.arctan2(v, u), max(w / 2, 1e-6), max(h / 2, 1e-6), 0.0)


def _fit_rim(roi_f, smooth, c0, prior, mid, ink_level, gate_px, p: HoleCentreConfig,
             box_local=None):
    """Rays from c0 → clean rim points → gated least-squares ellipse; (ell, sigma, n) or None."""
    a, b, ang = prior
    if not np.isfinite([a, b, ang, c0[0], c0[1]]).all():
        return None
    # A diverged seed fit can have axes of thousands of px; rays never need to leave the ROI
    # (cv2.remap also refuses maps of SHRT_MAX columns or more).
    r_max = min(1.6 * max(a, b) + 4, float(np.hypot(*roi_f.shape)) + 4)
    th, rr = _rim_crossings(roi_f, c0, r_max, mid, p)
    keep = np.abs(rr - _ellipse_radius(th, a, b, ang)) < gate_px
    if box_local is not None:
        # The rim lies in its box: crossings beyond it (grown for a network box's error) were
        # pushed out by a speckle touching the rim.
        g = max(p.rim_box_grow_px, p.rim_box_grow_fraction * max(box_local[2] - box_local[0],
                                                                box_local[3] - box_local[1]))
        px, py = c0[0] + np.cos(th) * rr, c0[1] + np.sin(th) * rr
        keep &= ((px >= box_local[0] - g) & (px <= box_local[2] + g)
                 & (py >= box_local[1] - g) & (py <= box_local[3] + g))
    if ink_level is not None:
        th_l, rr_l = _rim_crossings(smooth, c0, r_max, ink_level, p)
        rl = dict(zip(np.round(th_l, 6), rr_l, strict=False))
        r_lo = np.array([rl.get(t, -np.inf) for t in np.round(th, 6)])
        # Clean rim: from the ink level to the mid level within the blurred edge's width; clean
        # rims are the majority, so their edge width sets the bar (the blur varies).
        width = rr - r_lo
        ok = np.isfinite(width)
        bar = (np.percentile(width[ok], 25) if ok.any() else 1.0) + 0.5
        keep &= width < max(bar, 1.0)
    pts = np.column_stack([c0[0] + np.cos(th) * rr, c0[1] + np.sin(th) * rr])
    ell = None
    for _ in range(6):
        if keep.sum() < 12:
            return None
        ell = cv2.fitEllipse(pts[keep].astype(np.float32))
        res = _residuals(pts, ell)
        sig = 1.4826 * np.median(np.abs(res[keep] - np.median(res[keep])))
        # A speckle only ever pushes a crossing outward: gate the outside harder.
        new = (res < max(1.2 * sig, 0.1)) & (res > -max(3.0 * sig, 0.12))
        if np.array_equal(new, keep):
            break
        keep = new
    res = _residuals(pts[keep], ell)
    n = int(keep.sum())
    # Centre of a least-squares ellipse fit: sigma ~ sigma_rim sqrt(2 / n) per coordinate.
    sigma = float(np.sqrt(np.mean(res**2)) * np.sqrt(2.0 / max(n - 5, 1)))
    return ell, sigma, n


_SQRT_2PI = float(np.sqrt(2.0 * np.pi))


def grey_rim_model(p: np.ndarray, xs: np.ndarray, ys: np.ndarray, jac: bool = False):
    """Grey levels of a blurred dark ellipse on paper at (xs, ys): (model, d[, Jacobian (N, 8)]).

    ``p`` = (cx, cy, ln a, ln b, angle [rad], lo, hi, ln s): lo inside, hi outside, a Gaussian
    edge of width s across the rim.  d is the first-order signed distance to the rim,
    d = (f^2 - f) / H with f = |(u / a, v / b)| (1 on the rim) and H = |(u / a^2, v / b^2)|
    (= f |grad f|), (u, v) the point in the ellipse's frame.
    """
    cx, cy, la, lb, t, lo, hi, ls = p
    a, b, s = np.exp(la), np.exp(lb), np.exp(ls)
    c, sn = np.cos(t), np.sin(t)
    dx, dy = xs - cx, ys - cy
    u = c * dx + sn * dy
    v = -sn * dx + c * dy
    U, V = u / a, v / b
    f = np.maximum(np.hypot(U, V), 1e-9)
    H = np.maximum(np.hypot(U / a, V / b), 1e-12)
    q = f * f - f
    d = q / H
    z = d / s
    phi = ndtr(z)
    m = lo + (hi - lo) * phi
    if not jac:
        return m, d
    h3 = H * H * H
    k = (2.0 * f - 1.0) / (f * H)
    d_u = k * U - q * U / (a * a * h3)  # dd/dU
    d_v = k * V - q * V / (b * b * h3)  # dd/dV
    g = (hi - lo) * np.exp(-0.5 * z * z) / (_SQRT_2PI * s)  # dm/dd
    J = np.empty((len(xs), 8))
    J[:, 0] = g * (d_u * (-c / a) + d_v * (sn / b))
    J[:, 1] = g * (d_u * (-sn / a) + d_v * (-c / b))
    J[:, 2] = g * (-d_u * U + q * U * U / (a * a * h3))
    J[:, 3] = g * (-d_v * V + q * V * V / (b * b * h3))
    J[:, 4] = g * (d_u * (v / a) - d_v * (u / b))
    J[:, 5] = 1.0 - phi
    J[:, 6] = phi
    J[:, 7] = -g * d
    return m, d, J


def _asymmetric_loss(r: np.ndarray, c: float) -> tuple[np.ndarray, np.ndarray]:
    """(rho, IRLS weight) of residuals r = image - model.

    Darker than the model (r < 0: ink or background touching the rim) redescends (Tukey
    biweight, scale c): such pixels stop pulling.  Brighter than the model (r > 0: paper where
    the model has hole) is Huber with the same c: never discounted, so the hole cannot grow over
    paper to swallow a merged speckle.
    """
    rho = np.empty_like(r)
    w = np.empty_like(r)
    neg = r < 0
    z = np.minimum((r[neg] / c) ** 2, 1.0)
    rho[neg] = c * c / 6.0 * (1.0 - (1.0 - z) ** 3)
    w[neg] = (1.0 - z) ** 2
    rp = r[~neg]
    small = rp <= c
    rho[~neg] = np.where(small, 0.5 * rp * rp, c * (rp - 0.5 * c))
    w[~neg] = np.where(small, 1.0, c / np.maximum(rp, 1e-12))
    return rho, w


def fit_grey_rim(roi_f: np.ndarray, ell, lo: float, hi: float, noise: float,
                 blur: float | None = None, p: HoleCentreConfig = _DEFAULT):
    """Refine a rim ellipse (cv2 RotatedRect, ROI px) on the grey levels around it.

    Robust (`_asymmetric_loss`) Levenberg-Marquardt on the pixels within ``p.grey_band_px`` of
    the rim; each pass re-selects the pixels around the previous pass's rim (the band follows
    the rim when the seed was off).  The passes are graduated (graduated non-convexity): up to
    ``p.grey_passes[0]`` with a wide robust scale (``p.grey_contrast_k`` of the contrast: a
    basin wide enough to converge from the rays' ellipse), then up to ``p.grey_passes[1]`` with
    a narrow one (``p.grey_fine_k``, less than the grey levels between ink and hole) that
    rejects the ink merged with the rim which the wide scale still half-weighs.  A stage ends
    early when a pass moves the centre less than ``p.grey_moved_px``.

    Returns (RotatedRect, centre sigma [px], n edge pixels kept, (lo, hi, blur)) or None.
    """
    blur = p.grey_blur0_px if blur is None else blur
    best = None
    for k, n_passes in zip((p.grey_contrast_k, p.grey_fine_k), p.grey_passes, strict=True):
        for _ in range(n_passes):
            res = _fit_grey_once(roi_f, ell, lo, hi, noise, blur, k, p)
            if res is None:
                return best
            moved = np.hypot(res[0][0][0] - ell[0][0], res[0][0][1] - ell[0][1])
            best = res
            ell, (lo, hi, blur) = res[0], res[3]
            if moved < p.grey_moved_px:
                break
    return best


def _fit_grey_once(roi_f: np.ndarray, ell, lo: float, hi: float, noise: float, blur: float,
                   contrast_k: float, cfg: HoleCentreConfig):
    """One robust LM fit of `grey_rim_model` on the pixels within ``cfg.grey_band_px`` of
    ``ell``."""
    (cx, cy), (w, h), ang = ell
    if not (np.isfinite(cx) and np.isfinite(cy) and w > 0 and h > 0):
        return None
    p = np.array([cx, cy, np.log(max(w / 2, 0.8)), np.log(max(h / 2, 0.8)), np.deg2rad(ang),
                  lo, hi, np.log(np.clip(blur, *cfg.grey_blur_range_px))])
    hh, ww = roi_f.shape
    ys, xs = np.mgrid[0:hh, 0:ww]
    xs, ys = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    gl = roi_f.ravel().astype(np.float64)
    sel = np.abs(grey_rim_model(p, xs, ys)[1]) < cfg.grey_band_px
    xs, ys, gl = xs[sel], ys[sel], gl[sel]
    if len(gl) < 30:
        return None
    c = max(cfg.grey_noise_k * noise, contrast_k * max(hi - lo, 1.0))
    ls_lo, ls_hi = np.log(cfg.grey_blur_range_px[0]), np.log(cfg.grey_blur_range_px[1])

    def evaluate(q):
        m, d, J = grey_rim_model(q, xs, ys, jac=True)
        r = gl - m
        rho, wt = _asymmetric_loss(r, c)
        return float(rho.sum()), r, wt, d, J

    cost, r, wt, d, J = evaluate(p)
    lam = 1e-3
    for _ in range(cfg.grey_iterations):
        A = J.T @ (wt[:, None] * J)
        g = J.T @ (wt * r)
        step = None
        for _ in range(8):
            try:
                dp = np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-9), g)
            except np.linalg.LinAlgError:
                return None
            q = p + dp
            q[7] = np.clip(q[7], ls_lo, ls_hi)
            res = evaluate(q)
            if res[0] < cost:
                p, (cost, r, wt, d, J) = q, res
                lam = max(lam / 3.0, 1e-7)
                step = dp
                break
            lam *= 5.0
        if step is None or np.abs(step[:2]).max() < cfg.grey_tol_px:
            break
    if not np.all(np.isfinite(p)):
        return None
    A = J.T @ (wt[:, None] * J)
    try:
        cov = np.linalg.inv(A)
    except np.linalg.LinAlgError:
        return None
    s2 = float(np.sum(wt * r * r) / max(wt.sum() - 8.0, 1.0))
    sigma = float(np.sqrt(max(0.5 * (cov[0, 0] + cov[1, 1]) * s2, 0.0)))
    n_edge = int(np.sum((wt > 0.5) & (np.abs(d) < 1.5)))
    a, b = np.exp(p[2]), np.exp(p[3])
    return ((float(p[0]), float(p[1])), (float(2 * a), float(2 * b)), float(np.degrees(p[4]))), \
        sigma, n_edge, (float(p[5]), float(p[6]), float(np.exp(p[7])))


def _agrees_with_box(ell, box_local: np.ndarray, p: HoleCentreConfig) -> bool:
    """Whether a cv2 RotatedRect ellipse is plausibly the hole of ``box_local`` (ROI px)."""
    (cx, cy), (w, h), ang = ell
    bw, bh = box_local[2] - box_local[0], box_local[3] - box_local[1]
    tol = max(p.box_centre_px, p.box_centre_fraction * min(bw, bh))
    bc = 0.5 * (box_local[:2] + box_local[2:])
    if not (np.isfinite(cx) and np.isfinite(cy)) or np.hypot(cx - bc[0], cy - bc[1]) > tol:
        return False
    t = np.deg2rad(ang)
    ex = np.hypot(0.5 * w * np.cos(t), 0.5 * h * np.sin(t)) * 2
    ey = np.hypot(0.5 * w * np.sin(t), 0.5 * h * np.cos(t)) * 2
    lo, hi = p.box_size_ratio
    return bool(lo * bw - 2 <= ex <= hi * bw + 2 and lo * bh - 2 <= ey <= hi * bh + 2)


def hole_centre(gray: np.ndarray, box_xyxy: np.ndarray,
                p: HoleCentreConfig = _DEFAULT) -> HoleCentre | None:
    """The hole's sub-pixel centre in image px (pixel centres at integer coordinates): the
    centre of its fitted rim ellipse, or None where no hole is found in the box."""
    x0, y0, x1, y1 = _roi(gray.shape, box_xyxy, p.grow)
    if x1 - x0 < 5 or y1 - y0 < 5:
        return None
    roi = gray[y0:y1, x0:x1]
    box_local = np.asarray(box_xyxy, dtype=float) - [x0, y0, x0, y0]
    found = hole_mask(roi, box_local, p)
    if found is None:
        return None
    mask, (c0, (a, b), ang) = found
    core = cv2.erode(mask, _ellipse_kernel(0.5 * a, 0.5 * b, ang)) > 0
    if not core.any():
        core = mask > 0
    hole_gl = float(np.median(roi[core]))
    outside = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))) == 0
    paper_gl = float(np.percentile(roi[outside], 90)) if outside.any() else 255.0
    if paper_gl - hole_gl < 20:
        return None
    vals = roi[core].astype(np.float64)
    noise = 1.4826 * float(np.median(np.abs(vals - hole_gl))) + 0.5
    ring = roi[outside & (roi < 0.5 * (hole_gl + paper_gl))]
    ink_gl = float(np.percentile(ring, 25)) if ring.size > 10 else paper_gl
    mid = 0.5 * (hole_gl + paper_gl)
    roi_f = roi.astype(np.float32)
    smooth = cv2.GaussianBlur(roi_f, (0, 0), 1.0)
    # The ink of the speckles is lighter than the hole (through which the shadowed table shows):
    # where the two differ by more than the noise (on a copy smoothed by σ = 1 px: noise / 3.5),
    # a level between them tells a rim touched by a speckle from a clean one.
    ink_level = hole_gl + 0.5 * (ink_gl - hole_gl) if ink_gl - hole_gl > 4.0 * noise / 3.5 else None
    # One pass of rays from the mask: the grey-level model (step 6) refines it (a second pass of
    # rays from the fitted centre, as before the model, made the result no better, only slower).
    fit = _fit_rim(roi_f, smooth, c0, (a, b, ang), mid, ink_level, 2.0, p)
    if fit is not None and not _agrees_with_box(fit[0], box_local, p):
        fit = None
    if fit is None:
        # The mask misled the rays (speckle merged with it): seed them from the box instead.
        bc = 0.5 * (box_local[:2] + box_local[2:])
        ba, bb = 0.5 * (box_local[2] - box_local[0]), 0.5 * (box_local[3] - box_local[1])
        fit = _fit_rim(roi_f, smooth, bc, (ba, bb, 0.0), mid, ink_level,
                       max(2.0, 0.25 * min(ba, bb) * 2), p)
        if fit is not None:
            (fx, fy), (fw, fh), fang = fit[0]
            fit2 = _fit_rim(roi_f, smooth, np.array([fx, fy]), (fw / 2, fh / 2, np.deg2rad(fang)),
                            mid, ink_level, 0.8, p)
            fit = fit2 if fit2 is not None and _agrees_with_box(fit2[0], box_local, p) else fit
        if fit is not None and not _agrees_with_box(fit[0], box_local, p):
            fit = None
    mask_ell = ((c0[0], c0[1]), (2 * a, 2 * b), np.degrees(ang))
    if fit is None and not _agrees_with_box(mask_ell, box_local, p):
        # Neither the rim nor the mask agrees with the box: the box centre, a loose sigma.
        bc = 0.5 * (box_local[:2] + box_local[2:])
        bw_, bh_ = box_local[2] - box_local[0], box_local[3] - box_local[1]
        centre = bc + [x0, y0]
        return HoleCentre(centre, 0.25 * min(bw_, bh_), ((centre[0], centre[1]), (bw_, bh_), 0.0),
                          mask, (x0, y0), 0)
    # Step 6: the grey-level rim model, seeded by the rim fit (or, failing that, the mask).
    seed = fit[0] if fit is not None else mask_ell
    grey = fit_grey_rim(roi_f, seed, hole_gl, paper_gl, noise, p=p)
    if grey is not None and grey[2] >= 12 and _agrees_with_box(grey[0], box_local, p):
        fit = grey[:3]
    if fit is None:
        # Too few clean rim points (a rim crowded by speckles): the mask's centroid, with
        # an uncertainty of a quarter of its minor semi-axis.
        centre = c0 + [x0, y0]
        return HoleCentre(centre, 0.25 * b, ((centre[0], centre[1]), (2 * a, 2 * b),
                                             np.degrees(ang)), mask, (x0, y0), 0)
    ell, sigma, n = fit
    # The fit's own scatter misses the systematic part (edge blur asymmetry, perspective: the
    # centre of the imaged rim is not the image of the hole centre): a floor in quadrature.
    sigma = float(np.hypot(sigma, p.sigma_floor_px))
    (cx, cy), axes, angle = ell
    centre = np.array([cx + x0, cy + y0])
    return HoleCentre(centre, sigma, ((centre[0], centre[1]), axes, angle), mask, (x0, y0), n)
