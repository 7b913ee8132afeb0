"""Sub-pixel centre of a detected hole (paper §III-A: "a binary mask ... greyscale thresholding and
centroids computation").

Inside a detector box the hole is the dark disc/ellipse; the speckle pattern around it has dark
dots too, some of them touching the rim.  So:
  1. Otsu threshold of the box's neighbourhood → dark pixels;
  2. morphological opening with a disc larger than a speckle but smaller than the hole, which cuts
     speckles off the rim (the opening of an ellipse by a smaller disc is the ellipse);
  3. the connected dark component at (or nearest to) the box centre → the binary mask;
  4. sub-pixel rim points: along rays from the mask centroid, the first crossing of the level half
     way between the hole's and the paper's grey (bilinear samples, linear interpolation);
  5. a robust ellipse fit (rays whose crossing lies far out — a touching speckle — are rejected);
     the ellipse centre is the hole centre, the scatter of the rim residuals its uncertainty.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

N_RAYS = 90
RAY_STEP_PX = 0.25


@dataclass(frozen=True)
class HoleCentre:
    centre_xy: np.ndarray
    sigma_px: float
    ellipse: tuple  # cv2 RotatedRect ((cx, cy), (major, minor), angle_deg), image px
    mask: np.ndarray  # uint8 0/255 over the ROI
    origin_xy: tuple[int, int]  # ROI top-left in the image
    n_rim_points: int


def _roi(shape: tuple[int, int], box: np.ndarray, grow: float) -> tuple[int, int, int, int]:
    x0, y0, x1, y1 = (float(v) for v in box)
    m = grow * max(x1 - x0, y1 - y0) + 3
    h, w = shape
    return (max(int(np.floor(x0 - m)), 0), max(int(np.floor(y0 - m)), 0),
            min(int(np.ceil(x1 + m)), w), min(int(np.ceil(y1 + m)), h))


def _otsu(values: np.ndarray) -> float:
    t, _ = cv2.threshold(values.reshape(-1, 1), 0, 255, cv2.THRESH_BINARY | cv2.THRESH_OTSU)
    return float(t)


def hole_threshold(roi_blur: np.ndarray) -> float:
    """Grey level below which a pixel belongs to the hole.

    Otsu splits dark from paper white; the dark class holds the hole and the speckles.  Where the
    hole is darker than the speckle ink (the through-hole shows the shadowed table), a second Otsu
    inside the dark class separates them; it is used when the two sub-classes are distinct.
    """
    t1 = _otsu(roi_blur)
    dark = roi_blur[roi_blur <= t1]
    if dark.size < 20:
        return t1
    t2 = _otsu(dark)
    lo, hi = dark[dark <= t2], dark[dark > t2]
    if lo.size < 10 or hi.size < 10:
        return t1
    spread = np.sqrt(0.5 * (lo.var() + hi.var())) + 0.5
    return t2 if (hi.mean() - lo.mean()) > 4.0 * spread else t1


def dark_mask(roi: np.ndarray, box_local: np.ndarray) -> np.ndarray | None:
    """Binary mask (uint8 0/255) of the dark connected region at the box centre, or None."""
    blur = cv2.GaussianBlur(roi, (3, 3), 0)
    t = hole_threshold(blur)
    bw = np.where(blur <= t, 255, 0).astype(np.uint8)
    bw_w, bw_h = box_local[2] - box_local[0], box_local[3] - box_local[1]
    k = int(np.clip(0.3 * min(bw_w, bw_h), 3, 21)) | 1
    opened = cv2.morphologyEx(bw, cv2.MORPH_OPEN, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (k, k)))
    n, labels, stats, cents = cv2.connectedComponentsWithStats(opened, connectivity=4)
    if n <= 1:
        return None
    c = np.array([(box_local[0] + box_local[2]) / 2, (box_local[1] + box_local[3]) / 2])
    # The hole is the component at the box centre; among candidates prefer near and big ones.
    d = np.linalg.norm(cents[1:] - c, axis=1)
    area = stats[1:, cv2.CC_STAT_AREA].astype(float)
    cost = d / max(min(bw_w, bw_h), 1.0) - 0.5 * area / max(area.max(), 1.0)
    best = 1 + int(np.argmin(cost))
    return np.where(labels == best, 255, 0).astype(np.uint8)


def _first_at_or_above(prof: np.ndarray, level: float, start: np.ndarray) -> np.ndarray:
    """Per row, the first index >= start where prof >= level (len if none)."""
    idx = np.arange(prof.shape[1])[None, :]
    hit = (prof >= level) & (idx >= start[:, None])
    first = np.argmax(hit, axis=1)
    first[~hit[np.arange(len(prof)), first]] = prof.shape[1]
    return first


def _rim_points(roi_f: np.ndarray, c0: np.ndarray, r_max: float, hole_gl: float,
                paper_gl: float, noise_gl: float, edge_px: float = 3.0) -> np.ndarray:
    """Sub-pixel rim crossings along N_RAYS rays from c0 inside the hole; (M, 2) x, y.

    Along each ray the profile leaves the hole's grey at the first sample above ``hole_gl`` plus a
    few noise sigmas.  A clean rim (hole → paper) then reaches the paper's grey within
    ``edge_px``; a rim touched by a speckle stays at the ink's grey and the ray is dropped.  On
    clean rays the rim is the crossing of the level half way between hole and paper, which a
    symmetric blur does not move.
    """
    th = np.linspace(0, 2 * np.pi, N_RAYS, endpoint=False)
    r = np.arange(0.0, r_max, RAY_STEP_PX, dtype=np.float32)
    xs = (c0[0] + np.cos(th)[:, None] * r[None, :]).astype(np.float32)
    ys = (c0[1] + np.sin(th)[:, None] * r[None, :]).astype(np.float32)
    prof = cv2.remap(roi_f, xs, ys, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    span = paper_gl - hole_gl
    lo = hole_gl + max(4.0 * noise_gl, 0.04 * span)
    mid = hole_gl + 0.5 * span
    hi = hole_gl + 0.8 * span
    n = prof.shape[1]
    zero = np.zeros(len(prof), dtype=int)
    i_lo = _first_at_or_above(prof, lo, zero)
    i_mid = _first_at_or_above(prof, mid, i_lo)
    i_hi = _first_at_or_above(prof, hi, i_lo)
    win = int(round(edge_px / RAY_STEP_PX))
    ok = (i_lo > 0) & (i_hi < n) & (i_hi - i_lo <= win) & (i_mid > 0) & (i_mid < n)
    rows = np.nonzero(ok)[0]
    i = i_mid[rows]
    p0, p1 = prof[rows, i - 1], prof[rows, i]
    frac = np.clip((mid - p0) / np.maximum(p1 - p0, 1e-6), 0.0, 1.0)
    rr = r[i - 1] + frac * RAY_STEP_PX
    return np.column_stack([c0[0] + np.cos(th[rows]) * rr, c0[1] + np.sin(th[rows]) * rr])


def _ellipse_residuals(pts: np.ndarray, ell) -> np.ndarray:
    """Approximate signed radial distance of points to a cv2 ellipse [px]."""
    (cx, cy), (a2, b2), ang = ell
    a, b = max(a2 / 2, 1e-6), max(b2 / 2, 1e-6)
    t = np.deg2rad(ang)
    dx, dy = pts[:, 0] - cx, pts[:, 1] - cy
    u = np.cos(t) * dx + np.sin(t) * dy
    v = -np.sin(t) * dx + np.cos(t) * dy
    rho = np.hypot(u, v)
    phi = np.arctan2(v, u)
    r_ell = a * b / np.maximum(np.hypot(b * np.cos(phi), a * np.sin(phi)), 1e-9)
    return rho - r_ell


def _robust_ellipse(pts: np.ndarray, rng: np.random.Generator, n_hyp: int = 60,
                    inlier_px: float = 0.2):
    """Ellipse through the rim points, robust to the rays a touching speckle pushed outward.

    RANSAC over 5-point ellipses, scored by the inliers within ``inlier_px``; points well inside
    a hypothesis count against it (a speckle can only push a crossing outward, so a hypothesis
    with many points inside it is too big).  The best inlier set is refined by least squares.
    """
    n = len(pts)
    p32 = pts.astype(np.float32)
    best, best_score = None, -np.inf
    for _ in range(n_hyp):
        idx = np.sort(rng.choice(n, 5, replace=False))
        try:
            ell = cv2.fitEllipse(p32[idx])
        except cv2.error:
            continue
        if not np.all(np.isfinite(ell[1])) or min(ell[1]) < 1.0:
            continue
        res = _ellipse_residuals(pts, ell)
        score = np.sum(np.abs(res) < inlier_px) - 2.0 * np.sum(res < -3.0 * inlier_px)
        if score > best_score:
            best, best_score = ell, score
    if best is None:
        return None
    ell = best
    keep = np.abs(_ellipse_residuals(pts, ell)) < inlier_px
    for _ in range(3):
        if keep.sum() < 6:
            return None
        ell = cv2.fitEllipse(p32[keep])
        res = _ellipse_residuals(pts, ell)
        sig = 1.4826 * np.median(np.abs(res[keep]))
        new = np.abs(res) < min(max(3.0 * sig, 0.1), inlier_px)
        if np.array_equal(new, keep):
            break
        keep = new
    return ell, keep


def hole_centre(gray: np.ndarray, box_xyxy: np.ndarray, grow: float = 0.35) -> HoleCentre | None:
    """The hole's sub-pixel centre in image px (pixel centres at integer coordinates), or None."""
    x0, y0, x1, y1 = _roi(gray.shape, box_xyxy, grow)
    if x1 - x0 < 5 or y1 - y0 < 5:
        return None
    roi = gray[y0:y1, x0:x1]
    box_local = np.asarray(box_xyxy, dtype=float) - [x0, y0, x0, y0]
    mask = dark_mask(roi, box_local)
    if mask is None:
        return None
    m = cv2.moments(mask, binaryImage=True)
    if m["m00"] < 5:
        return None
    # Rays start at the point deepest inside the dark region: inside the hole even when
    # speckles cling to it (they are narrower than the hole).
    dist = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    c0 = np.array(np.unravel_index(int(np.argmax(dist)), dist.shape)[::-1], dtype=float)
    # The hole's own grey and noise from its core (the attached speckles are thin, not deep).
    inner = dist >= 0.5 * dist.max()
    outer = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (7, 7))) == 0
    vals = roi[inner].astype(np.float64)
    hole_gl = float(np.median(vals))
    noise_gl = 1.4826 * float(np.median(np.abs(vals - hole_gl))) + 0.5
    ring = roi[outer]
    paper_gl = float(np.percentile(ring, 90)) if ring.size else 255.0
    if paper_gl - hole_gl < 20:
        return None
    r_eq = np.sqrt(m["m00"] / np.pi)
    pts = _rim_points(roi.astype(np.float32), c0, 2.2 * r_eq + 4, hole_gl, paper_gl, noise_gl)
    if len(pts) < 10:
        return None
    # Seeded by the box, so the same image always gives the same centre.
    seed = int(abs(hash(tuple(np.round(box_xyxy, 2).tolist()))) % (2**32))
    ell = _robust_ellipse(pts, np.random.default_rng(seed))
    if ell is None:
        return None
    ell, keep = ell
    res = _ellipse_residuals(pts[keep, :2], ell)
    n = int(keep.sum())
    # Centre of a least-squares ellipse fit: σ ≈ σ_rim √(2/n) per coordinate.
    sigma = float(np.sqrt(np.mean(res**2)) * np.sqrt(2.0 / max(n - 5, 1)))
    (cx, cy), axes, ang = ell
    centre = np.array([cx + x0, cy + y0])
    return HoleCentre(centre, sigma, ((centre[0], centre[1]), axes, ang), mask, (x0, y0), n)
