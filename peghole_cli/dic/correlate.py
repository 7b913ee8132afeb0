"""Subset DIC between two images: `correlate` and its `CorrelationResult`.

Sub-pixel matching is the inverse-compositional Gauss-Newton algorithm (IC-GN) on the ZNSSD
criterion with first-order (affine) or second-order (quadratic) shape functions and bicubic
B-spline interpolation of the target (paper §III-B; Pan et al., Exp. Mech. 2013).

Propagation is reliability-guided (Pan 2009; the way OpenCorr and pyvale grow their fields):
a few seeds are correlated on their own (their guess, then an integer ZNCC search around it),
and must reach the stricter ``seed_zncc``; from them the growth visits the points in order of
ZNCC through a heap, every point starting from a converged neighbour's warp (tried from up to
``max_attempts`` neighbours, and from its own guess where that disagrees), so IC-GN typically
needs two iterations and a bad guess never hides a good neighbour.  A point is valid only if
IC-GN converged, its ZNCC passes, and (stereo) it lies within ``epipolar.tol_px`` of its
epipolar line.  The grid is cut into bands grown in parallel (numba), then across the band
edges; the bands depend on the point count only, so the result does not depend on the
number of threads.  ``propagation="chains"`` keeps the older row-chain engine.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from peghole_cli.dic import _kernels as K
from peghole_cli.dic.bspline import SplineImage, spline_image

SHAPES = {"affine": 6, "quadratic": 12}
AFFINE_PARAMS = ("u", "ux", "uy", "v", "vx", "vy")
QUADRATIC_PARAMS = ("u", "ux", "uy", "uxx", "uxy", "uyy", "v", "vx", "vy", "vxx", "vxy", "vyy")


class Reason(enum.IntEnum):
    """Why a point is invalid (``CorrelationResult.reason``)."""

    OK = K.OK
    OUTSIDE = K.OUTSIDE  # reference or warped subset leaves the image
    LOW_TEXTURE = K.LOW_TEXTURE  # subset grey-level std below min_std, or singular Hessian
    MASKED = K.MASKED  # subset covers pixels the mask rejects (e.g. a hole)
    NOT_CONVERGED = K.NOT_CONVERGED  # IC-GN did not converge within max_iter
    LOW_ZNCC = K.LOW_ZNCC  # converged with ZNCC below zncc_min
    NO_INITIAL = K.NO_INITIAL  # no integer guess could be found in the search window
    EPIPOLAR = K.EPIPOLAR  # converged, but too far from its epipolar line (stereo)
    BAD_PIXELS = K.BAD_PIXELS  # the subset covers NaN / infinite pixels (either image)
    SATURATED = K.SATURATED  # the reference subset covers saturated pixels


@dataclass(frozen=True)
class CorrelationResult:
    """Matches of reference points in the target image.

    Attributes:
      reference_points: (N, 2) x/y of the subset centres in the reference image.
      points: (N, 2) matched x/y in the target image (NaN where invalid).
      displacement: (N, 2) ``points - reference_points`` (NaN where invalid).
      params: (N, 6) affine ``AFFINE_PARAMS`` or (N, 12) ``QUADRATIC_PARAMS`` shape parameters.
      zncc: (N,) zero-normalised cross-correlation of the final match (1 = identical).
      valid: (N,) bool, ``reason == Reason.OK``.
      reason: (N,) uint8 `Reason` codes.
      iterations: (N,) IC-GN iterations spent (all attempts).
      shape, subset: the shape function and the subset side used.
      grown_from: (N,) index of the neighbour whose warp a point converged from; -1 for a
        seed (a point that stood on its own) and for invalid points.
    """

    reference_points: np.ndarray
    points: np.ndarray
    displacement: np.ndarray
    params: np.ndarray
    zncc: np.ndarray
    valid: np.ndarray
    reason: np.ndarray
    iterations: np.ndarray
    shape: str
    subset: int
    grown_from: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.zncc)

    @property
    def valid_fraction(self) -> float:
        return float(np.mean(self.valid)) if len(self) else 0.0

    def reason_counts(self) -> dict[str, int]:
        """Number of points per `Reason` name (only the reasons that occur)."""
        codes, counts = np.unique(self.reason, return_counts=True)
        return {Reason(int(c)).name: int(k) for c, k in zip(codes, counts, strict=False)}


@dataclass(frozen=True)
class Epipolar:
    """Epipolar constraint of a stereo match (reference = left, target = right image).

    ``lines``: (N, 3) per reference point, the line (a, b, c), a^2 + b^2 = 1, on which its
    match must lie in the target camera's undistorted normalised plane; ``K``, ``dist``: the
    target camera (OpenCV model, up to 8 coefficients); ``tol_px``: the largest distance.
    """

    lines: np.ndarray
    K: np.ndarray
    dist: np.ndarray
    tol_px: float


def _as_spline(image, name: str, sigma: float = 0.0) -> SplineImage:
    if isinstance(image, SplineImage):
        return image
    try:
        return spline_image(image, prefilter_sigma=sigma)
    except ValueError as e:
        raise ValueError(str(e).replace("image", name, 1)) from None


def _integral(bad: np.ndarray) -> np.ndarray:
    h, w = bad.shape
    out = np.zeros((h + 1, w + 1), np.int64)
    out[1:, 1:] = bad.astype(np.int64).cumsum(0).cumsum(1)
    return out


def _neighbours(pts: np.ndarray, max_gap: float, n_nbr: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """CSR lists of each point's (up to) ``n_nbr`` nearest neighbours within ``max_gap``
    pixels: on a grid the 4-connected ones, whose warps extrapolate over one step only."""
    from scipy.spatial import cKDTree

    n = len(pts)
    k = min(n_nbr + 1, n)
    fin = np.isfinite(pts).all(1)
    safe = np.where(fin[:, None], pts, -1e9 - np.arange(n)[:, None] * 1e3)
    d, j = cKDTree(safe).query(safe, k=k, distance_upper_bound=max_gap)
    d = d.reshape(n, k)
    j = j.reshape(n, k)
    keep = np.isfinite(d) & (j != np.arange(n)[:, None]) & (j < n)
    counts = keep.sum(1)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return start, np.ascontiguousarray(j[keep].astype(np.int64))


def _bands(pts: np.ndarray, priority: np.ndarray | None) -> tuple[np.ndarray, ...]:
    """Cut the points (row-major) into bands of about `BAND_POINTS`; within each band the
    seed candidates in order of ``priority`` (default: nearest the band's centre first)."""
    n = len(pts)
    fin = np.isfinite(pts).all(1)
    y = np.where(fin, pts[:, 1], 0.0)
    x = np.where(fin, pts[:, 0], 0.0)
    order = np.lexsort((x, np.rint(y)))
    nb_ = max(1, min(MAX_BANDS, n // BAND_POINTS))
    cuts = np.linspace(0, n, nb_ + 1).round().astype(np.int64)
    band_of = np.empty(n, np.int64)
    band_order = np.empty(n, np.int64)
    for b in range(nb_):
        idx = order[cuts[b] : cuts[b + 1]]
        band_of[idx] = b
        if priority is None:
            c = np.median(pts[idx][fin[idx]], axis=0) if fin[idx].any() else np.zeros(2)
            key = np.hypot(x[idx] - c[0], y[idx] - c[1])
        else:
            key = priority[idx]
        band_order[cuts[b] : cuts[b + 1]] = idx[np.lexsort((idx, key))]
    return band_of, cuts, band_order


BAND_POINTS = 3000
MAX_BANDS = 32


def _check_points(points, n_name="points") -> np.ndarray:
    pts = np.asarray(points, dtype=np.float64)
    if pts.ndim == 1 and pts.size == 2:
        pts = pts.reshape(1, 2)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"{n_name} must be an (N, 2) array of x/y pixels, got shape {pts.shape}")
    if len(pts) == 0:
        raise ValueError(f"{n_name} is empty: give at least one point to correlate")
    return np.ascontiguousarray(pts)


def _chains(pts: np.ndarray, n_threads: int) -> tuple[np.ndarray, np.ndarray]:
    """Order points row by row (left to right) and cut the order into chains (rows)."""
    row = np.rint(pts[:, 1]).astype(np.int64)
    order = np.lexsort((pts[:, 0], row))
    r = row[order]
    cuts = np.flatnonzero(np.diff(r)) + 1
    starts = np.concatenate([[0], cuts, [len(order)]])
    # few long rows would starve the threads: split them into pieces
    want = 4 * n_threads
    if len(starts) - 1 < want and len(order) >= 2 * want:
        piece = max(8, math.ceil(len(order) / want))
        new = [0]
        for a, b in zip(starts[:-1], starts[1:], strict=False):
            new.extend(range(a + piece, b, piece))
            new.append(b)
        starts = np.asarray(new)
    return order.astype(np.int64), starts.astype(np.int64)


def _pre_reasons(pts, M, shape_hw, mask, bad=None, saturated=None) -> np.ndarray:
    """Reasons known before correlating: reference subset off the image, covering bad
    (NaN / infinite) or saturated pixels, or masked."""
    h, w = shape_hw
    x, y = pts[:, 0], pts[:, 1]
    reason = np.zeros(len(pts), np.uint8)
    finite = np.isfinite(x) & np.isfinite(y)
    xs = np.where(finite, x, -1e9)
    ys = np.where(finite, y, -1e9)
    # one extra pixel when the centre is fractional (the interpolant's support)
    frac = (xs != np.floor(xs)) | (ys != np.floor(ys))
    lo = M + frac.astype(float)
    inside = (xs >= lo) & (xs <= w - 1 - lo) & (ys >= lo) & (ys <= h - 1 - lo)
    reason[~inside] = Reason.OUTSIDE
    for m, code in ((bad, Reason.BAD_PIXELS), (saturated, Reason.SATURATED),
                    (None if mask is None else ~mask, Reason.MASKED)):  # fmt: skip
        if m is None:
            continue
        integral = _integral(m)
        ok = reason == 0
        cx = np.rint(xs[ok]).astype(np.int64)
        cy = np.rint(ys[ok]).astype(np.int64)
        x0 = np.clip(cx - M - 1, 0, w)
        x1 = np.clip(cx + M + 2, 0, w)
        y0 = np.clip(cy - M - 1, 0, h)
        y1 = np.clip(cy + M + 2, 0, h)
        count = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
        idx = np.flatnonzero(ok)
        reason[idx[count > 0]] = code
    return reason


def _initial_params(initial, n: int) -> np.ndarray:
    """(N, 12) full parameter vectors from None, (N, 2) displacements or (N, 6) affine."""
    init = np.full((n, 12), np.nan)
    if initial is None:
        return init
    a = np.asarray(initial, dtype=np.float64)
    if a.ndim != 2 or a.shape[0] != n or a.shape[1] not in (2, 6):
        raise ValueError(
            f"initial must have shape ({n}, 2) (displacements) or ({n}, 6) (affine "
            f"parameters) like points, got {a.shape}"
        )
    init[:, 1:6] = 0.0
    init[:, 7:12] = 0.0
    if a.shape[1] == 2:
        init[:, 0] = a[:, 0]
        init[:, 6] = a[:, 1]
    else:
        init[:, [0, 1, 2, 6, 7, 8]] = a
    bad = ~np.all(np.isfinite(a), axis=1)
    init[bad] = np.nan
    return init


def _epipolar_args(epipolar, n):
    if epipolar is None:
        return False, np.zeros((1, 3)), np.eye(3), np.zeros(8), 0.0
    lines = np.ascontiguousarray(np.asarray(epipolar.lines, np.float64))
    if lines.shape != (n, 3):
        raise ValueError(f"epipolar.lines must have shape ({n}, 3) like points, got {lines.shape}")
    d = np.asarray(epipolar.dist, np.float64).ravel()
    if d.size > 8 and np.any(d[8:] != 0):
        raise ValueError("only the (k1, k2, p1, p2, k3, k4, k5, k6) distortion model is supported")
    dist = np.zeros(8)
    dist[: min(8, d.size)] = d[:8]
    K_ = np.ascontiguousarray(np.asarray(epipolar.K, np.float64).reshape(3, 3))
    return True, lines, K_, dist, float(epipolar.tol_px)


def correlate(
    reference,
    target,
    points,
    *,
    subset: int = 21,
    shape: str = "affine",
    initial=None,
    search_px: int = 16,
    init_tol_px: float = 3.0,
    init_search_px: int = 3,
    mask: np.ndarray | None = None,
    zncc_min: float = 0.9,
    seed_zncc: float | None = None,
    min_std: float = 3.0,
    max_iter: int = 25,
    tol: float = 1e-3,
    warm_tol: float | None = None,
    prefilter_sigma: float = 0.6,
    epipolar: Epipolar | None = None,
    seed_priority=None,
    max_attempts: int = 4,
    propagation: str = "reliability",
    num_threads: int | None = None,
) -> CorrelationResult:
    """Match ``points`` of ``reference`` in ``target`` by subset DIC (IC-GN, ZNSSD).

    Args:
      reference, target: single-channel (H, W) images of equal size, any depth (8/12/16-bit
        integers, float; NaN allowed), each put on a common grey scale by
        `bspline.normalise_image`; or `SplineImage` objects from `bspline.spline_image` to
        reuse the prefiltering.
      points: (N, 2) x/y subset centres in the reference image (N >= 1).
      subset: subset side in pixels (odd, >= 5).
      shape: "affine" (first-order) or "quadratic" (second-order) shape function.
      initial: None to let the engine find the displacement, or (N, 2) initial displacements
        (x/y pixels, integer accuracy is enough), or (N, 6) initial affine parameters in
        `AFFINE_PARAMS` order; rows with NaN are found by the engine.  With reliability-guided
        propagation a guess is needed only where a point has to stand on its own (a seed).
      search_px: half-size of the integer ZNCC search window around zero for a seed with no
        initial guess.
      init_tol_px: a grown point also tries its own initial guess when the neighbour's warp
        failed and the two differ by more than this (x or y, pixels).
      init_search_px: half-size of the integer search around a seed's initial guess from
        which IC-GN failed to converge.
      mask: optional bool (H, W) image of the reference, True where the surface is usable;
        a subset covering any False pixel (e.g. a hole) is rejected with Reason.MASKED.
      zncc_min: matches below this ZNCC are rejected (Reason.LOW_ZNCC).
      seed_zncc: a point that no converged neighbour reached (a seed) must reach this ZNCC
        (default ``max(zncc_min, 0.95)``): a lone match has no neighbour to vouch for it.
      min_std: reference subsets with a grey-level standard deviation below this are
        rejected (Reason.LOW_TEXTURE); grey levels of the common scale (`GREY_SPAN` = 255
        over the image's 0.1-99.9 percentile range), so it is relative to each image's range.
      max_iter, tol: IC-GN stops when ``||dp|| < tol`` (displacement-equivalent norm, the
        gradients scaled by the subset half-width) or after ``max_iter`` iterations.
      warm_tol: a start predicted from a converged neighbour is accepted after one step
        when that step is below ``warm_tol`` (it is then within noise of the optimum);
        default 0.02 (affine) / 0.05 (quadratic, whose second-order terms are noisier): the
        result differs from full convergence by < 4e-4 px RMS.
      prefilter_sigma: Gaussian low-pass (pixels) applied to both images before the spline
        (reduces interpolation bias and noise); 0 = none.  The 0.6 px default keeps the
        bias below 0.002 px on a 4-5 px speckle.  Ignored for `SplineImage` inputs.
      epipolar: optional `Epipolar` constraint (stereo): a match farther from its line than
        ``tol_px`` is invalid (Reason.EPIPOLAR) and is not grown from.
      seed_priority: optional (N,) seed order within each band, lowest first (e.g. the
        distance to the nearest feature match); default: nearest the band's centre first.
      max_attempts: how many converged neighbours a point may start from before it fails.
      propagation: "reliability" (default) or "chains" (the row-chain engine of before; no
        epipolar check, no seed_zncc).
      num_threads: numba threads (default: numba's current setting); the result does not
        depend on it.

    Raises:
      ValueError: colour images, mismatched image sizes, unusable images (constant, all
        NaN), empty or malformed points, bad options.
    """
    if shape not in SHAPES:
        raise ValueError(f"unknown shape {shape!r}; valid shapes: {sorted(SHAPES)}")
    if subset < 5 or subset % 2 == 0:
        raise ValueError(f"subset must be an odd number of pixels >= 5, got {subset}")
    if propagation not in ("reliability", "chains"):
        raise ValueError(f"propagation must be 'reliability' or 'chains', got {propagation!r}")
    ref = _as_spline(reference, "reference", prefilter_sigma)
    tgt = _as_spline(target, "target", prefilter_sigma)
    if ref.shape != tgt.shape:
        raise ValueError(
            f"reference {ref.shape} and target {tgt.shape} images differ in size; "
            "both must come from the same sensor resolution"
        )
    pts = _check_points(points)
    n = len(pts)
    init = _initial_params(initial, n)
    if mask is not None:
        mask = np.asarray(mask, dtype=bool)
        if mask.shape != ref.shape:
            raise ValueError(f"mask {mask.shape} must have the reference's size {ref.shape}")
    M = subset // 2
    quad = shape == "quadratic"
    if warm_tol is None:
        warm_tol = 0.05 if quad else 0.02
    if seed_zncc is None:
        seed_zncc = max(zncc_min, 0.95)
    threads = nb.get_num_threads() if num_threads is None else int(num_threads)
    pre = _pre_reasons(pts, M, ref.shape, mask, ref.bad, ref.saturated)
    out_p = np.zeros((n, 12))
    out_z = np.zeros(n)
    out_r = np.zeros(n, np.uint8)
    out_it = np.zeros(n, np.int32)
    out_from = np.full(n, -1, np.int64)
    old = nb.get_num_threads()
    nb.set_num_threads(threads)
    try:
        if propagation == "chains":
            order, starts = _chains(pts, threads)
            K.correlate_chains(
                ref.image, ref.grad_x, ref.grad_y, ref.coeffs, tgt.image, tgt.coeffs, pts,
                order, starts, init, pre, M, quad, int(max_iter), float(tol), float(warm_tol),
                float(zncc_min), float(min_std), int(search_px), float(2 * M),
                float(init_tol_px), int(init_search_px), out_p, out_z, out_r, out_it,
            )  # fmt: skip
        else:
            epi_on, lines, eK, edist, etol = _epipolar_args(epipolar, n)
            tbad_on = tgt.bad is not None
            tbad = _integral(tgt.bad) if tgt.bad is not None else np.zeros((1, 1), np.int64)
            nbr_start, nbr_idx = _neighbours(pts, float(2 * M))
            prio = None
            if seed_priority is not None:
                prio = np.asarray(seed_priority, np.float64).ravel()
                if prio.shape != (n,):
                    raise ValueError(f"seed_priority must have shape ({n},), got {prio.shape}")
                prio = np.where(np.isfinite(prio), prio, np.inf)
            band_of, band_start, band_order = _bands(pts, prio)
            K.correlate_rg(
                ref.image, ref.grad_x, ref.grad_y, ref.coeffs, tgt.image, tgt.coeffs, pts, init,
                pre, nbr_start, nbr_idx, band_of, band_start, band_order, M, quad, int(max_iter),
                float(tol), float(warm_tol), float(zncc_min), float(seed_zncc), float(min_std),
                int(search_px), float(init_tol_px), int(init_search_px), int(max_attempts),
                epi_on, lines, eK, edist, etol, tbad_on, tbad,
                out_p, out_z, out_r, out_it, out_from,
            )  # fmt: skip
    finally:
        nb.set_num_threads(old)
    valid = out_r == Reason.OK
    disp = np.column_stack([out_p[:, 0], out_p[:, 6]])
    disp[~valid] = np.nan
    params = out_p if quad else out_p[:, [0, 1, 2, 6, 7, 8]]
    out_from[~valid] = -1
    return CorrelationResult(
        reference_points=pts,
        points=pts + disp,
        displacement=disp,
        params=np.ascontiguousarray(params),
        zncc=out_z,
        valid=valid,
        reason=out_r,
        iterations=out_it,
        shape=shape,
        subset=subset,
        grown_from=out_from,
    )


def grid_points(shape_hw, *, step: int = 5, subset: int = 21, roi=None) -> np.ndarray:
    """Regular grid of integer x/y points whose subsets fit in an (H, W) image.

    ``roi`` is an optional (x0, y0, x1, y1) inclusive pixel box.  Points are in row-major
    order (the order `correlate` chains them in).
    """
    h, w = shape_hw
    M = subset // 2
    x0, y0, x1, y1 = (M, M, w - 1 - M, h - 1 - M) if roi is None else roi
    x0, y0 = max(x0, M), max(y0, M)
    x1, y1 = min(x1, w - 1 - M), min(y1, h - 1 - M)
    xs = np.arange(x0, x1 + 1, step)
    ys = np.arange(y0, y1 + 1, step)
    gx, gy = np.meshgrid(xs, ys)
    return np.column_stack([gx.ravel(), gy.ravel()]).astype(np.float64)
