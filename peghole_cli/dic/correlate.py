"""Subset DIC between two images: `correlate` and its `CorrelationResult`.

Sub-pixel matching is the inverse-compositional Gauss-Newton algorithm (IC-GN) on the ZNSSD
criterion with first-order (affine) or second-order (quadratic) shape functions and bicubic
B-spline interpolation of the target (paper §III-B; Pan et al., Exp. Mech. 2013).  The
integer initial guess is found by the engine when none is given: points are chained along
grid rows, the first point of a chain (and any point whose neighbour-predicted start fails)
is found by a ZNCC search of +- ``search_px``, every other point starts from its converged
neighbour's warp, so IC-GN typically needs two iterations.  Chains run in parallel (numba).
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

    def __len__(self) -> int:
        return len(self.zncc)

    @property
    def valid_fraction(self) -> float:
        return float(np.mean(self.valid)) if len(self) else 0.0


def _as_spline(image, name: str, sigma: float = 0.0) -> SplineImage:
    if isinstance(image, SplineImage):
        return image
    try:
        return spline_image(image, prefilter_sigma=sigma)
    except ValueError as e:
        raise ValueError(str(e).replace("image", name, 1)) from None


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
        for a, b in zip(starts[:-1], starts[1:]):
            new.extend(range(a + piece, b, piece))
            new.append(b)
        starts = np.asarray(new)
    return order.astype(np.int64), starts.astype(np.int64)


def _pre_reasons(pts, M, shape_hw, mask) -> np.ndarray:
    """Reasons known before correlating: reference subset off the image, or masked."""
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
    if mask is not None:
        bad = (~mask).astype(np.int32)
        integral = np.zeros((h + 1, w + 1), np.int64)
        integral[1:, 1:] = bad.cumsum(0).cumsum(1)
        ok = reason == 0
        cx = np.rint(xs[ok]).astype(np.int64)
        cy = np.rint(ys[ok]).astype(np.int64)
        x0 = np.clip(cx - M - 1, 0, w)
        x1 = np.clip(cx + M + 2, 0, w)
        y0 = np.clip(cy - M - 1, 0, h)
        y1 = np.clip(cy + M + 2, 0, h)
        count = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
        idx = np.flatnonzero(ok)
        reason[idx[count > 0]] = Reason.MASKED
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
    min_std: float = 3.0,
    max_iter: int = 25,
    tol: float = 1e-3,
    warm_tol: float | None = None,
    prefilter_sigma: float = 0.6,
    num_threads: int | None = None,
) -> CorrelationResult:
    """Match ``points`` of ``reference`` in ``target`` by subset DIC (IC-GN, ZNSSD).

    Args:
      reference, target: single-channel (H, W) images of equal size (any real dtype), or
        `SplineImage` objects from `bspline.spline_image` to reuse the prefiltering.
      points: (N, 2) x/y subset centres in the reference image (N >= 1).
      subset: subset side in pixels (odd, >= 5).
      shape: "affine" (first-order) or "quadratic" (second-order) shape function.
      initial: None to let the engine find the displacement, or (N, 2) initial displacements
        (x/y pixels, integer accuracy is enough), or (N, 6) initial affine parameters in
        `AFFINE_PARAMS` order; rows with NaN are found by the engine.
      search_px: half-size of the integer ZNCC search window (around zero, or around the
        chain neighbour's displacement) used where no initial guess is given.
      init_tol_px: a neighbour-predicted start is preferred to the given initial guess when
        they agree within this many pixels (it is sub-pixel and carries the gradients).
      init_search_px: half-size of the integer search around a given initial guess from which
        IC-GN failed to converge.
      mask: optional bool (H, W) image of the reference, True where the surface is usable;
        a subset covering any False pixel (e.g. a hole) is rejected with Reason.MASKED.
      zncc_min: matches below this ZNCC are rejected (Reason.LOW_ZNCC).
      min_std: reference subsets with a grey-level standard deviation below this are
        rejected (Reason.LOW_TEXTURE).
      max_iter, tol: IC-GN stops when ``||dp|| < tol`` (displacement-equivalent norm, the
        gradients scaled by the subset half-width) or after ``max_iter`` iterations.
      warm_tol: a start predicted from a converged neighbour is accepted after one step
        when that step is below ``warm_tol`` (it is then within noise of the optimum);
        default 0.02 (affine) / 0.05 (quadratic, whose second-order terms are noisier): the
        result differs from full convergence by < 4e-4 px RMS.
      prefilter_sigma: Gaussian low-pass (pixels) applied to both images before the spline
        (reduces interpolation bias and noise); 0 = none.  The 0.6 px default keeps the
        bias below 0.002 px on a 4-5 px speckle.  Ignored for `SplineImage` inputs.
      num_threads: numba threads (default: numba's current setting).

    Raises:
      ValueError: colour images, mismatched image sizes, empty or malformed points, bad
        options.
    """
    if shape not in SHAPES:
        raise ValueError(f"unknown shape {shape!r}; valid shapes: {sorted(SHAPES)}")
    if subset < 5 or subset % 2 == 0:
        raise ValueError(f"subset must be an odd number of pixels >= 5, got {subset}")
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
    threads = nb.get_num_threads() if num_threads is None else int(num_threads)
    pre = _pre_reasons(pts, M, ref.shape, mask)
    order, starts = _chains(pts, threads)
    out_p = np.zeros((n, 12))
    out_z = np.zeros(n)
    out_r = np.zeros(n, np.uint8)
    out_it = np.zeros(n, np.int32)
    old = nb.get_num_threads()
    nb.set_num_threads(threads)
    try:
        K.correlate_chains(
            ref.image, ref.grad_x, ref.grad_y, ref.coeffs, tgt.image, tgt.coeffs, pts, order,
            starts, init, pre, M, quad, int(max_iter), float(tol), float(warm_tol), float(zncc_min),
            float(min_std), int(search_px), float(2 * M), float(init_tol_px), int(init_search_px), out_p, out_z, out_r, out_it,
        )  # fmt: skip
    finally:
        nb.set_num_threads(old)
    valid = out_r == Reason.OK
    disp = np.column_stack([out_p[:, 0], out_p[:, 6]])
    disp[~valid] = np.nan
    params = out_p if quad else out_p[:, [0, 1, 2, 6, 7, 8]]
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
