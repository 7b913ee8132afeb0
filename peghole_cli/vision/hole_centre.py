"""Sub-pixel centre of a detected hole (paper §III-A: "a binary mask ... greyscale thresholding and
centroids computation").

Inside a detector box the hole is a dark disc/ellipse; the speckle pattern around it has dark
dots too, many touching the rim (at 50 % ink coverage, about half the rim).  So:
  1. Otsu threshold of the box's neighbourhood → dark pixels, cut to the box grown by 15 % (the
     hole's ellipse touches its box's four sides, so darker pixels beyond are speckle or
     background); the dark component at the box centre;
  2. morphological opening by an ellipse homothetic to the hole (0.6 x its axes, from the
     component's second moments after a first opening by a disc): the opening of a convex set by
     a smaller homothetic copy is the set itself, while speckles clinging to the rim, narrower
     than the element, are cut off → the binary mask of the hole;
  3. sub-pixel rim points: along rays from the mask centroid, the crossing of the grey level half
     way between the hole and the paper (bilinear samples, linear interpolation), kept where it
     agrees with the mask's ellipse and, when the speckle ink is measurably lighter than the hole
     (the sim paints it so; a real through-hole shows the shadowed table), where the profile goes
     from the hole straight to paper, not through ink (a touching speckle moves the crossing out);
  4. a least-squares ellipse through the kept points, re-gated asymmetrically (a speckle only
     pushes a crossing outward: 1.2 sigma outside, 3 sigma inside); its centre is the hole
     centre, the rim residuals give its uncertainty;
  5. the fit must agree with the box it was asked about (centre within 30 % of the box's smaller
     side, bounding box 0.6-1.5 x the box's): otherwise the rays are cast again from the box
     centre with the box as the prior; failing that, the mask's centroid (if it agrees with the
     box) or the box centre is returned with a larger uncertainty.  This removes the gross
     failures (a speckle cluster or a neighbouring dark region taken for the hole: errors of
     10-160 px before).

  6. grey-level refinement (`fit_grey_rim`): the ellipse of step 4 (or the mask's, step 5) seeds
     a model of the image itself around the rim, I(x) = lo + (hi - lo) Phi(d(x) / s), d the
     signed distance to the ellipse, s the edge blur, fitted by iteratively reweighted
     Levenberg-Marquardt to every pixel within 3 px of the rim.  The loss is asymmetric: a pixel
     darker than the model (ink or background merged with the rim) is redescending (Tukey), one
     brighter than the model (paper where the model says hole) is never discounted (Huber), so
     ink pulls no more than it weighs while the hole cannot grow over paper.  It uses every
     edge pixel, not 120 threshold crossings, and needs no threshold level: on the test split
     it takes the mean centre error from 0.42 to about 0.3 px and halves the grazing tail.  It
     is kept only when it converges and agrees with the box (step 5's test).  The fit is
     graduated: passes with a wide Tukey scale (15 % of the contrast) converge from the seed,
     then a pass with a narrow one (5 %, about 10 grey levels, under the 17 between the speckle
     ink and the hole) stops the ink merged with the rim from still half-pulling: on the
     validation split (true boxes) the mean centre error 0.260 -> 0.235 px, p95 0.77 -> 0.65,
     every tilt class alike (0-50 deg 0.223 -> 0.199, 50-62 0.307 -> 0.283, 62-90 0.534 ->
     0.492).

  7. perspective (`perspective_centre`, only when the camera's intrinsics are given): the image
     of a circle's centre is not the centre of its image ellipse (the nearer half of the rim
     looks bigger).  From the fitted ellipse's conic and the intrinsics, the two planes that cut
     the cone of rim rays in a circle (`circle_centre_candidates`) give two candidate centres,
     the poles of their vanishing lines; the table normal in the camera frame (``up_cam``: the
     hole axes are within 60 deg of it) rules one out when it is farther from up than that.
     Without intrinsics (a user's image), without up, or when up rules out neither, the
     ellipse centre stays.  Measured with the renders' intrinsics and camera poses (steps 1-6
     as they are now), matched detections: validation split mean 0.257 -> 0.247 px, test split
     0.287 -> 0.271 px (54-57 % of the holes resolved, among them every hole tilted more than 50 deg).

Measured on the test split, both changes together (step 6's narrow pass and step 7): mean centre
error 0.309 -> 0.271 px, median 0.199 -> 0.177, p95 0.87 -> 0.73; by tilt 0-50 / 50-62 / 62-75
deg: 0.242 / 0.381 / 0.777 -> 0.205 / 0.339 / 0.743 px.

Known limit: where ink as dark as the hole merges with a long stretch of a thin (grazing) rim the
data do not say where the rim is; see the detector's MODEL_CARD.md for the measured centre error.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from scipy.special import ndtr

N_RAYS = 120
RAY_STEP_PX = 0.25
SHAPE_FRACTION = 0.6
SIGMA_FLOOR_PX = 0.15
BOX_GROW_PX = 2.0  # dark pixels further than this (or the fraction of the box) outside the box
BOX_GROW_FRACTION = 0.15  # are not hole
# A rim fit must agree with the box it was asked about: centre within this fraction of the box's
# smaller side (at least BOX_CENTRE_PX) of the box centre, its bounding box of similar size.
BOX_CENTRE_FRACTION = 0.3
BOX_CENTRE_PX = 1.5
BOX_SIZE_RATIO = (0.6, 1.5)
RIM_BOX_GROW_PX = 1.0  # rim points further outside the box than this (or the fraction of its
RIM_BOX_GROW_FRACTION = 0.1  # larger side) are speckle-shifted
# Grey-level rim model (step 6): pixels within GREY_BAND_PX of the seed rim; the robust scale is
# the larger of GREY_NOISE_K x the noise and K x the hole/paper contrast, K = GREY_CONTRAST_K for
# up to GREY_PASSES[0] passes from the seed, then GREY_FINE_K for up to GREY_PASSES[1] more.
GREY_BAND_PX = 3.0
GREY_NOISE_K = 4.0
GREY_CONTRAST_K = 0.15
GREY_FINE_K = 0.05
GREY_PASSES = (2, 1)
GREY_MOVED_PX = 0.02  # a pass that moves the centre less than this ends its stage
GREY_ITERS = 20
GREY_TOL_PX = 1e-3
GREY_BLUR0_PX = 0.8
GREY_BLUR_RANGE_PX = (0.3, 4.0)


# Perspective (step 7): a hole axis is within this angle of the table normal (the sheet stands on
# the table, its tilted region bent by at most WorkpieceConfig's 60 deg); two candidate centres
# closer than PERSPECTIVE_TIE_PX make the ambiguity moot.
MAX_AXIS_FROM_UP_DEG = 60.0
PERSPECTIVE_TIE_PX = 0.05

Intrinsics = tuple[float, float, float, float]
"""(fx, fy, cx, cy) [px] of an undistorted pinhole image, pixel centres at integer coordinates."""


@dataclass(frozen=True)
class HoleCentre:
    centre_xy: np.ndarray  # the image of the rim circle's centre (step 7), else the ellipse centre
    sigma_px: float
    ellipse: tuple  # cv2 RotatedRect ((cx, cy), (axis, axis), angle_deg), image px
    mask: np.ndarray  # uint8 0/255 over the ROI
    origin_xy: tuple[int, int]  # ROI top-left in the image
    n_rim_points: int
    ellipse_centre_xy: np.ndarray | None = None  # centre of the fitted rim ellipse, image px
    normal_cam: np.ndarray | None = None  # the rim plane's unit normal (camera frame), if resolved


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


def hole_mask(roi: np.ndarray, box_local: np.ndarray):
    """Binary mask (uint8 0/255) of the hole in the ROI and its moment ellipse, or None."""
    blur = cv2.GaussianBlur(roi, (3, 3), 0)
    _, bw = cv2.threshold(blur, 0, 255, cv2.THRESH_BINARY_INV | cv2.THRESH_OTSU)
    bw_w, bw_h = box_local[2] - box_local[0], box_local[3] - box_local[1]
    # The hole's ellipse touches the four sides of its box: dark pixels beyond the box (grown for
    # a network box's error) are speckle or background, never hole.
    g = max(BOX_GROW_PX, BOX_GROW_FRACTION * max(bw_w, bw_h))
    inside = np.zeros_like(bw)
    inside[max(int(np.floor(box_local[1] - g)), 0):max(int(np.ceil(box_local[3] + g)) + 1, 0),
           max(int(np.floor(box_local[0] - g)), 0):max(int(np.ceil(box_local[2] + g)) + 1, 0)] = 255
    bw = cv2.bitwise_and(bw, inside)
    c_box = np.array([(box_local[0] + box_local[2]) / 2, (box_local[1] + box_local[3]) / 2])
    k = int(np.clip(0.45 * min(bw_w, bw_h), 3, 31)) | 1
    first = cv2.morphologyEx(bw, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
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
        kern = _ellipse_kernel(SHAPE_FRACTION * a, SHAPE_FRACTION * b, ang)
        opened = cv2.morphologyEx(bw, cv2.MORPH_OPEN, kern)
        new = _component_at(opened, c, b)
        if new is None:
            break
        mask = new
    ell = _moment_ellipse(mask)
    return (mask, ell) if ell is not None else None


def _rim_crossings(roi_f: np.ndarray, c0: np.ndarray, r_max: float, level: float):
    """First crossing of ``level`` (dark → bright) along N_RAYS rays from c0: angles, radii."""
    th = np.linspace(0, 2 * np.pi, N_RAYS, endpoint=False)
    r = np.arange(0.0, r_max, RAY_STEP_PX, dtype=np.float32)
    xs = (c0[0] + np.cos(th)[:, None] * r[None, :]).astype(np.float32)
    ys = (c0[1] + np.sin(th)[:, None] * r[None, :]).astype(np.float32)
    prof = cv2.remap(roi_f, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    above = prof >= level
    first = np.argmax(above, axis=1)
    ok = above[np.arange(N_RAYS), first] & (first > 0)
    i = first[ok]
    rows = np.nonzero(ok)[0]
    p0, p1 = prof[rows, i - 1], prof[rows, i]
    frac = np.clip((level - p0) / np.maximum(p1 - p0, 1e-6), 0.0, 1.0)
    return th[rows], r[i - 1] + frac * RAY_STEP_PX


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


def _fit_rim(roi_f, smooth, c0, prior, mid, ink_level, gate_px, box_local=None):
    """Rays from c0 → clean rim points → gated least-squares ellipse; (ell, sigma, n) or None."""
    a, b, ang = prior
    r_max = 1.6 * max(a, b) + 4
    th, rr = _rim_crossings(roi_f, c0, r_max, mid)
    keep = np.abs(rr - _ellipse_radius(th, a, b, ang)) < gate_px
    if box_local is not None:
        # The rim lies in its box: crossings beyond it (grown for a network box's error) were
        # pushed out by a speckle touching the rim.
        g = max(RIM_BOX_GROW_PX, RIM_BOX_GROW_FRACTION * max(box_local[2] - box_local[0],
                                                            box_local[3] - box_local[1]))
        px, py = c0[0] + np.cos(th) * rr, c0[1] + np.sin(th) * rr
        keep &= ((px >= box_local[0] - g) & (px <= box_local[2] + g)
                 & (py >= box_local[1] - g) & (py <= box_local[3] + g))
    if ink_level is not None:
        th_l, rr_l = _rim_crossings(smooth, c0, r_max, ink_level)
        rl = dict(zip(np.round(th_l, 6), rr_l))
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
                 blur: float = GREY_BLUR0_PX, passes: tuple[int, int] | None = None):
    """Refine a rim ellipse (cv2 RotatedRect, ROI px) on the grey levels around it.

    Robust (`_asymmetric_loss`) Levenberg-Marquardt on the pixels within GREY_BAND_PX of the
    rim; each pass re-selects the pixels around the previous pass's rim (the band follows the
    rim when the seed was off).  The passes are graduated: the first ones with a wide robust
    scale (GREY_CONTRAST_K of the contrast: a basin wide enough to converge from the rays'
    ellipse), then ones with a narrow one (GREY_FINE_K, about 10 grey levels on this paper,
    less than the 17 between ink and hole) that rejects the ink merged with the rim which the
    wide scale still half-weighs (graduated non-convexity).  ``passes`` = (wide, narrow), GREY_PASSES by default; a stage
    ends early when a pass moves the centre less than GREY_MOVED_PX.  On the validation split
    the narrow pass takes the mean centre error from 0.260 to 0.235 px (a second one: 0.234, for
    more time).
    Returns (RotatedRect, centre sigma [px], n edge pixels kept, (lo, hi, blur)) or None.
    """
    best = None
    for k, n_passes in zip((GREY_CONTRAST_K, GREY_FINE_K), passes or GREY_PASSES):
        for _ in range(n_passes):
            res = _fit_grey_once(roi_f, ell, lo, hi, noise, blur, k)
            if res is None:
                return best
            moved = np.hypot(res[0][0][0] - ell[0][0], res[0][0][1] - ell[0][1])
            best = res
            ell, (lo, hi, blur) = res[0], res[3]
            if moved < GREY_MOVED_PX:
                break
    return best


def _fit_grey_once(roi_f: np.ndarray, ell, lo: float, hi: float, noise: float, blur: float,
                   contrast_k: float = GREY_CONTRAST_K):
    """One robust LM fit of `grey_rim_model` on the pixels within GREY_BAND_PX of ``ell``."""
    (cx, cy), (w, h), ang = ell
    if not (np.isfinite(cx) and np.isfinite(cy) and w > 0 and h > 0):
        return None
    p = np.array([cx, cy, np.log(max(w / 2, 0.8)), np.log(max(h / 2, 0.8)), np.deg2rad(ang),
                  lo, hi, np.log(np.clip(blur, *GREY_BLUR_RANGE_PX))])
    hh, ww = roi_f.shape
    ys, xs = np.mgrid[0:hh, 0:ww]
    xs, ys = xs.ravel().astype(np.float64), ys.ravel().astype(np.float64)
    gl = roi_f.ravel().astype(np.float64)
    sel = np.abs(grey_rim_model(p, xs, ys)[1]) < GREY_BAND_PX
    xs, ys, gl = xs[sel], ys[sel], gl[sel]
    if len(gl) < 30:
        return None
    c = max(GREY_NOISE_K * noise, contrast_k * max(hi - lo, 1.0))
    ls_lo, ls_hi = np.log(GREY_BLUR_RANGE_PX[0]), np.log(GREY_BLUR_RANGE_PX[1])

    def evaluate(q):
        m, d, J = grey_rim_model(q, xs, ys, jac=True)
        r = gl - m
        rho, wt = _asymmetric_loss(r, c)
        return float(rho.sum()), r, wt, d, J

    cost, r, wt, d, J = evaluate(p)
    lam = 1e-3
    for _ in range(GREY_ITERS):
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
        if step is None or np.abs(step[:2]).max() < GREY_TOL_PX:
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


def _agrees_with_box(ell, box_local: np.ndarray) -> bool:
    """Whether a cv2 RotatedRect ellipse is plausibly the hole of ``box_local`` (ROI px)."""
    (cx, cy), (w, h), ang = ell
    bw, bh = box_local[2] - box_local[0], box_local[3] - box_local[1]
    tol = max(BOX_CENTRE_PX, BOX_CENTRE_FRACTION * min(bw, bh))
    bc = 0.5 * (box_local[:2] + box_local[2:])
    if not (np.isfinite(cx) and np.isfinite(cy)) or np.hypot(cx - bc[0], cy - bc[1]) > tol:
        return False
    t = np.deg2rad(ang)
    ex = np.hypot(0.5 * w * np.cos(t), 0.5 * h * np.sin(t)) * 2
    ey = np.hypot(0.5 * w * np.sin(t), 0.5 * h * np.cos(t)) * 2
    lo, hi = BOX_SIZE_RATIO
    return bool(lo * bw - 2 <= ex <= hi * bw + 2 and lo * bh - 2 <= ey <= hi * bh + 2)


def ellipse_conic(ell) -> np.ndarray:
    """The 3 x 3 symmetric conic C of a cv2 RotatedRect ellipse: x^T C x = 0, x = (u, v, 1) [px].

    C = [[A, -A c], [-c^T A, c^T A c - 1]] with A = R diag(a^-2, b^-2) R^T, c the centre, a, b the
    semi-axes (a along the RotatedRect's angle) and R the rotation by that angle.
    """
    (cx, cy), (w, h), ang = ell
    t = np.deg2rad(ang)
    R = np.array([[np.cos(t), -np.sin(t)], [np.sin(t), np.cos(t)]])
    A = R @ np.diag([(2.0 / w) ** 2, (2.0 / h) ** 2]) @ R.T
    c = np.array([cx, cy], dtype=float)
    C = np.empty((3, 3))
    C[:2, :2] = A
    C[:2, 2] = C[2, :2] = -A @ c
    C[2, 2] = c @ A @ c - 1.0
    return C


def _camera_matrix(intrinsics: Intrinsics) -> np.ndarray:
    fx, fy, cx, cy = (float(v) for v in intrinsics)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def circle_centre_candidates(ell, intrinsics: Intrinsics):
    """The two (plane normal, image of the centre) a circle imaged as ``ell`` can have.

    In normalised coordinates (x_n = K^-1 x) the rays through the rim form the cone
    X^T Q X = 0, Q = K^T C K (C = `ellipse_conic`).  With Q's eigenvalues l1 >= l2 > 0 > l3
    (eigenvectors e1, e2, e3; Q negated if it has two negative ones), the planes cutting the
    cone in a circle have the normals
        n = +-sqrt((l1 - l2) / (l1 - l3)) e1 + sqrt((l2 - l3) / (l1 - l3)) e3
    (on them (l1 - l2) x1^2 = (l2 - l3) x3^2 up to a linear term, so X^T Q X = l2 |X|^2 + linear:
    the section lies on a sphere).  The plane's vanishing line is n itself, and the image of the
    circle's centre is its pole: x_c ~ K Q^-1 n (the ellipse centre is the pole of the image's
    line at infinity instead, which is why the two differ in perspective).  Which sign is the
    hole's, a single conic cannot say (`perspective_centre` decides).

    Returns (normals (2, 3), unit, camera frame, each facing the camera; centres (2, 2) [px]),
    or None for a conic that is not a real ellipse in front of the camera.
    """
    K = _camera_matrix(intrinsics)
    Q = K.T @ ellipse_conic(ell) @ K
    lam, V = np.linalg.eigh(Q / np.abs(Q).max())
    if np.sum(lam > 0) == 1:
        lam = -lam
    if np.sum(lam > 0) != 2:
        return None
    order = np.argsort(-lam)
    (l1, l2, l3), V = lam[order], V[:, order]
    p = np.sqrt(max(l1 - l2, 0.0) / (l1 - l3))
    q = np.sqrt((l2 - l3) / (l1 - l3))
    Q_inv = np.linalg.inv(Q)
    normals, centres = [], []
    for sign in (1.0, -1.0):
        n = V @ np.array([sign * p, 0.0, q])
        x = Q_inv @ n
        if abs(x[2]) < 1e-12:
            return None
        x = x / x[2]
        if n @ x > 0:  # the hole's side faces the camera: n . X_c < 0 for its centre X_c
            n = -n
        normals.append(n / np.linalg.norm(n))
        centres.append((K @ x)[:2])
    return np.array(normals), np.array(centres)


def perspective_centre(ell, intrinsics: Intrinsics, up_cam: np.ndarray | None = None):
    """The image of the rim circle's centre: (centre_xy [px], normal (camera frame) or None).

    Of the two `circle_centre_candidates`, the hole's is decided by the table normal ``up_cam``
    (the base frame's +z in the camera frame, known on the robot from the flange pose and the
    hand-eye mount): the sheet stands on the table and its holes' axes are within
    MAX_AXIS_FROM_UP_DEG of it (WorkpieceConfig's largest bend).  A candidate whose normal is
    farther from up than that cannot be the hole's; when exactly one is within it, that one is
    taken.  When both are, nothing says which (the other candidate is the hole's plane mirrored
    about the line of sight: looking down along up at a hole on the sheet's tilted part, both are
    as far from up as the bend), and the ellipse centre stays (normal None), as it does without
    ``up_cam``.  Where the two candidate centres are within PERSPECTIVE_TIE_PX the choice is moot
    and their mean is returned.

    Measured on the validation split (true boxes): this rule resolves 54 % of the holes (every
    hole tilted more than 50 deg among them), 8 % are ties; mean centre error 0.254 -> 0.243 px.  Taking the
    candidate nearer up whenever it is within 60 deg would do better there (0.235 px: the
    split's views are drawn around each hole's own normal) but picks the mirrored plane for the
    tilted-part holes of a top-down scan view (tests/test_detector_shipped.py).  Consistency
    among the holes of one image does not settle it either: the mirrored solutions of coplanar
    holes agree with one another about as well as the true ones (median 17 vs 16 deg between
    the holes of one image).
    """
    ell_c = np.array(ell[0], dtype=float)
    cand = circle_centre_candidates(ell, intrinsics)
    if cand is None:
        return ell_c, None
    normals, centres = cand
    if np.hypot(*(centres[0] - centres[1])) < PERSPECTIVE_TIE_PX:
        return centres.mean(axis=0), None
    if up_cam is None:
        return ell_c, None
    up = np.asarray(up_cam, dtype=float) / np.linalg.norm(up_cam)
    feasible = normals @ up >= np.cos(np.deg2rad(MAX_AXIS_FROM_UP_DEG))
    if feasible.sum() != 1:
        return ell_c, None
    k = int(np.argmax(feasible))
    return centres[k], normals[k]


def hole_centre(gray: np.ndarray, box_xyxy: np.ndarray, grow: float = 0.35,
                intrinsics: Intrinsics | None = None,
                up_cam: np.ndarray | None = None) -> HoleCentre | None:
    """The hole's sub-pixel centre in image px (pixel centres at integer coordinates), or None.

    With the camera's ``intrinsics`` (an undistorted image) the centre of the fitted rim ellipse
    is moved to the image of the rim circle's centre (`perspective_centre`, step 7; ``up_cam``
    resolves its two-fold ambiguity); without them (a user's own image of unknown camera) it is
    the ellipse centre.
    """
    x0, y0, x1, y1 = _roi(gray.shape, box_xyxy, grow)
    if x1 - x0 < 5 or y1 - y0 < 5:
        return None
    roi = gray[y0:y1, x0:x1]
    box_local = np.asarray(box_xyxy, dtype=float) - [x0, y0, x0, y0]
    found = hole_mask(roi, box_local)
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
    fit = _fit_rim(roi_f, smooth, c0, (a, b, ang), mid, ink_level, gate_px=2.0)
    if fit is not None and not _agrees_with_box(fit[0], box_local):
        fit = None
    if fit is None:
        # The mask misled the rays (speckle merged with it): seed them from the box instead.
        bc = 0.5 * (box_local[:2] + box_local[2:])
        ba, bb = 0.5 * (box_local[2] - box_local[0]), 0.5 * (box_local[3] - box_local[1])
        fit = _fit_rim(roi_f, smooth, bc, (ba, bb, 0.0), mid, ink_level,
                       gate_px=max(2.0, 0.25 * min(ba, bb) * 2))
        if fit is not None:
            (fx, fy), (fw, fh), fang = fit[0]
            fit2 = _fit_rim(roi_f, smooth, np.array([fx, fy]), (fw / 2, fh / 2, np.deg2rad(fang)),
                            mid, ink_level, gate_px=0.8)
            fit = fit2 if fit2 is not None and _agrees_with_box(fit2[0], box_local) else fit
        if fit is not None and not _agrees_with_box(fit[0], box_local):
            fit = None
    if fit is None and not _agrees_with_box(((c0[0], c0[1]), (2 * a, 2 * b), np.degrees(ang)),
                                            box_local):
        # Neither the rim nor the mask agrees with the box: the box centre, a loose sigma.
        bc = 0.5 * (box_local[:2] + box_local[2:])
        bw_, bh_ = box_local[2] - box_local[0], box_local[3] - box_local[1]
        centre = bc + [x0, y0]
        return HoleCentre(centre, 0.25 * min(bw_, bh_), ((centre[0], centre[1]), (bw_, bh_), 0.0),
                          mask, (x0, y0), 0)
    # Step 6: the grey-level rim model, seeded by the rim fit (or, failing that, the mask).
    seed = fit[0] if fit is not None else ((c0[0], c0[1]), (2 * a, 2 * b), np.degrees(ang))
    grey = fit_grey_rim(roi_f, seed, hole_gl, paper_gl, noise)
    if grey is not None and grey[2] >= 12 and _agrees_with_box(grey[0], box_local):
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
    sigma = float(np.hypot(sigma, SIGMA_FLOOR_PX))
    (cx, cy), axes, angle = ell
    ell_c = np.array([cx + x0, cy + y0])
    ell_img = ((ell_c[0], ell_c[1]), axes, angle)
    centre, normal = ell_c, None
    if intrinsics is not None:
        centre, normal = perspective_centre(ell_img, intrinsics, up_cam)
    return HoleCentre(centre, sigma, ell_img, mask, (x0, y0), n, ell_c, normal)
