"""Bicubic B-spline image interpolation: coefficients once per image, numba evaluation.

The interpolant is the cubic B-spline that passes through every pixel value (Unser's
prefilter, scipy's ``spline_filter`` with mirror boundaries).  Pixel centres are at integer
coordinates, ``x`` is the column and ``y`` the row.  Coefficients are padded by `PAD` mirrored
pixels on every side so that evaluation anywhere in ``[0, W-1] x [0, H-1]`` never reads outside
the array; evaluation further out is clamped (memory-safe, numerically meaningless -- callers
flag such points).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numba as nb
import numpy as np
from scipy import ndimage

PAD = 3


@dataclass(frozen=True)
class SplineImage:
    """An image with its bicubic B-spline coefficients and the interpolant's gradient at pixels.

    Attributes:
      image: the image itself, float32 (H, W).
      coeffs: B-spline coefficients, float32 (H + 2 PAD, W + 2 PAD); pixel (r, c) is
        ``coeffs[r + PAD, c + PAD]``.
      grad_x, grad_y: derivative of the interpolant at the pixel centres, float32 (H, W).
    """

    image: np.ndarray
    coeffs: np.ndarray
    grad_x: np.ndarray
    grad_y: np.ndarray
    bad: np.ndarray | None = None  # bool (H, W): NaN / infinite pixels (filled for the spline)
    saturated: np.ndarray | None = None  # bool (H, W): pixels at the integer type's maximum

    @property
    def shape(self) -> tuple[int, int]:
        return self.image.shape  # type: ignore[return-value]


def as_gray_float32(image: np.ndarray, name: str = "image") -> np.ndarray:
    """Validate a single-channel image and return it as contiguous float32.

    Raises:
      ValueError: for colour (H, W, 3) images, empty images or non-2D arrays.
    """
    a = _check_gray(image, name)
    return np.ascontiguousarray(a, dtype=np.float32)


def _check_gray(image, name: str) -> np.ndarray:
    a = np.asarray(image)
    if a.ndim == 3:
        raise ValueError(
            f"{name} has shape {a.shape}: colour/multi-channel images are not supported, "
            "pass a single-channel (H, W) greyscale image (e.g. cv2.cvtColor(..., COLOR_BGR2GRAY))"
        )
    if a.ndim != 2:
        raise ValueError(f"{name} must be a 2-D (H, W) greyscale image, got shape {a.shape}")
    if a.shape[0] < 8 or a.shape[1] < 8:
        raise ValueError(f"{name} is too small ({a.shape}); DIC needs at least 8 x 8 pixels")
    if not np.issubdtype(a.dtype, np.number) or np.issubdtype(a.dtype, np.complexfloating):
        raise ValueError(f"{name} must be a real numeric image, got dtype {a.dtype}")
    return a


GREY_SPAN = 255.0
"""Every image is scaled so that its robust grey-level span (0.1 to 99.9 percentile) is this
wide: thresholds in grey levels (``min_std``) then mean the same on 8-, 12-, 16-bit and float
images, relative to each image's own range."""


@dataclass(frozen=True)
class NormalisedImage:
    """`normalise_image`'s result: ``image`` float32 scaled to `GREY_SPAN`, with NaN pixels
    filled; ``bad`` (non-finite) and ``saturated`` bool masks, or None where there are none."""

    image: np.ndarray
    bad: np.ndarray | None
    saturated: np.ndarray | None
    offset: float
    scale: float


def normalise_image(image, name: str = "image") -> NormalisedImage:
    """Any-depth single-channel image -> float32 on a common grey scale.

    Integer images (8/12/16/32-bit) and float images alike are mapped by ``(x - lo) * scale``
    with ``lo``, ``lo + GREY_SPAN / scale`` the 0.1 and 99.9 percentiles of the finite pixels
    (an affine map: ZNCC and the ZNSSD optimum do not change, only the thresholds get their
    meaning).  NaN / infinite pixels are reported in ``bad`` and filled with the median (the
    spline prefilter is a global filter: one NaN would spread over the whole image); pixels at
    an integer type's maximum are reported in ``saturated``.

    Raises:
      ValueError: not a real single-channel image, no finite pixel, or a constant image.
    """
    a = _check_gray(image, name)
    bad = None
    sat = None
    if np.issubdtype(a.dtype, np.floating):
        fin = np.isfinite(a)
        if not fin.all():
            bad = ~fin
            if not fin.any():
                raise ValueError(f"{name} has no finite pixel (all NaN or infinite)")
        vals = a[fin] if bad is not None else a.ravel()
    else:
        top = np.iinfo(a.dtype).max
        s = a == top
        if s.any():
            sat = s
        vals = a.ravel()
    sample = vals[:: max(1, len(vals) // 250_000)].astype(np.float64)
    lo, hi = np.percentile(sample, [0.1, 99.9])
    if not hi > lo:
        lo, hi = float(sample.min()), float(sample.max())
        if not hi > lo:
            lo, hi = float(np.min(vals)), float(np.max(vals))
    if not hi > lo:
        raise ValueError(
            f"{name} is constant (every usable pixel is {lo:g}): there is no texture to correlate"
        )
    scale = GREY_SPAN / (hi - lo)
    out = (a.astype(np.float64) - lo) * scale
    if bad is not None:
        out[bad] = float(np.median(out[~bad]))
    return NormalisedImage(np.ascontiguousarray(out, dtype=np.float32), bad, sat, float(lo),
                           float(scale))  # fmt: skip


def spline_image(image: np.ndarray, *, prefilter_sigma: float = 0.0,
                 normalise: bool = True) -> SplineImage:  # fmt: skip
    """Prefilter ``image`` once: B-spline coefficients and the gradient at the pixel centres.

    The image is first put on the common grey scale by `normalise_image` (``normalise=False``:
    used as it is, and it must then be finite).  ``prefilter_sigma`` > 0 low-passes the image
    with a Gaussian of that width (pixels), which trades a little resolution for much less
    interpolation bias and noise (Pan 2013).
    """
    bad = sat = None
    if normalise:
        n = normalise_image(image)
        img, bad, sat = n.image, n.bad, n.saturated
    else:
        img = as_gray_float32(image)
    if prefilter_sigma > 0:
        k = 2 * int(math.ceil(3.0 * prefilter_sigma)) + 1
        img = cv2.GaussianBlur(img, (k, k), prefilter_sigma, borderType=cv2.BORDER_REFLECT_101)
    padded = cv2.copyMakeBorder(img, PAD, PAD, PAD, PAD, cv2.BORDER_REFLECT_101)
    coeffs = ndimage.spline_filter(padded, order=3, mode="mirror", output=np.float32)
    coeffs = np.ascontiguousarray(coeffs)
    # At a node the cubic B-spline's weights are (1, 4, 1)/6 and its derivative's (-1, 0, 1)/2.
    smooth = np.array([1.0, 4.0, 1.0], np.float32) / 6.0
    deriv = np.array([-0.5, 0.0, 0.5], np.float32)
    gx = cv2.sepFilter2D(coeffs, cv2.CV_32F, deriv, smooth, borderType=cv2.BORDER_REFLECT_101)
    gy = cv2.sepFilter2D(coeffs, cv2.CV_32F, smooth, deriv, borderType=cv2.BORDER_REFLECT_101)
    h, w = img.shape
    gx = np.ascontiguousarray(gx[PAD : PAD + h, PAD : PAD + w])
    gy = np.ascontiguousarray(gy[PAD : PAD + h, PAD : PAD + w])
    return SplineImage(img, coeffs, gx, gy, bad, sat)


@nb.njit(cache=True, fastmath=False, inline="always")  # strict IEEE: see dic/_kernels.py
def _weights(t):
    """Cubic B-spline weights of the four nodes around a point at fraction ``t`` in [0, 1)."""
    t2 = t * t
    t3 = t2 * t
    w0 = (1.0 - t) * (1.0 - t) * (1.0 - t) * (1.0 / 6.0)
    w3 = t3 * (1.0 / 6.0)
    w1 = 0.5 * t3 - t2 + 2.0 / 3.0
    w2 = 1.0 - w0 - w1 - w3
    return w0, w1, w2, w3


@nb.njit(cache=True, fastmath=False, inline="always")  # strict IEEE: see dic/_kernels.py
def _dweights(t):
    """Derivatives of `_weights` with respect to ``t``."""
    t2 = t * t
    d0 = -0.5 * (1.0 - t) * (1.0 - t)
    d3 = 0.5 * t2
    d1 = 1.5 * t2 - 2.0 * t
    d2 = -d0 - d1 - d3
    return d0, d1, d2, d3


@nb.njit(cache=True, fastmath=False, inline="always")  # strict IEEE: see dic/_kernels.py
def interp(c, x, y):
    """Value of the interpolant with padded coefficients ``c`` at (x, y)."""
    hc = c.shape[0]
    wc = c.shape[1]
    fx = np.floor(x)
    fy = np.floor(y)
    ix = min(max(int(fx) + PAD - 1, 0), wc - 4)
    iy = min(max(int(fy) + PAD - 1, 0), hc - 4)
    wx0, wx1, wx2, wx3 = _weights(x - fx)
    wy0, wy1, wy2, wy3 = _weights(y - fy)
    r0 = wx0 * c[iy, ix] + wx1 * c[iy, ix + 1] + wx2 * c[iy, ix + 2] + wx3 * c[iy, ix + 3]
    r1 = (
        wx0 * c[iy + 1, ix]
        + wx1 * c[iy + 1, ix + 1]
        + wx2 * c[iy + 1, ix + 2]
        + wx3 * c[iy + 1, ix + 3]
    )
    r2 = (
        wx0 * c[iy + 2, ix]
        + wx1 * c[iy + 2, ix + 1]
        + wx2 * c[iy + 2, ix + 2]
        + wx3 * c[iy + 2, ix + 3]
    )
    r3 = (
        wx0 * c[iy + 3, ix]
        + wx1 * c[iy + 3, ix + 1]
        + wx2 * c[iy + 3, ix + 2]
        + wx3 * c[iy + 3, ix + 3]
    )
    return wy0 * r0 + wy1 * r1 + wy2 * r2 + wy3 * r3


@nb.njit(cache=True, fastmath=False, inline="always")  # strict IEEE: see dic/_kernels.py
def interp_grad(c, x, y):
    """Value and gradient (d/dx, d/dy) of the interpolant at (x, y)."""
    hc = c.shape[0]
    wc = c.shape[1]
    fx = np.floor(x)
    fy = np.floor(y)
    ix = min(max(int(fx) + PAD - 1, 0), wc - 4)
    iy = min(max(int(fy) + PAD - 1, 0), hc - 4)
    wx = _weights(x - fx)
    wy = _weights(y - fy)
    dx = _dweights(x - fx)
    dy = _dweights(y - fy)
    v = 0.0
    gx = 0.0
    gy = 0.0
    for j in range(4):
        rv = 0.0
        rd = 0.0
        for i in range(4):
            cij = c[iy + j, ix + i]
            rv += wx[i] * cij
            rd += dx[i] * cij
        v += wy[j] * rv
        gx += wy[j] * rd
        gy += dy[j] * rv
    return v, gx, gy


@nb.njit(cache=True, parallel=True)
def _interp_many(c, xs, ys, out):
    for k in nb.prange(xs.shape[0]):
        out[k] = interp(c, xs[k], ys[k])


def sample(spline: SplineImage, xy: np.ndarray) -> np.ndarray:
    """Interpolated values at the (N, 2) x/y positions ``xy`` (float64 result)."""
    xy = np.asarray(xy, dtype=np.float64).reshape(-1, 2)
    out = np.empty(len(xy), np.float64)
    _interp_many(spline.coeffs, np.ascontiguousarray(xy[:, 0]), np.ascontiguousarray(xy[:, 1]), out)
    return out
