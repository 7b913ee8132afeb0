"""Analytic speckle patterns and renderings with exact sub-pixel truth (tests and benchmarks).

The pattern is a Boolean model of dark discs on a white background.  Its intensity is an
analytic function of the (continuous) pattern coordinates: the signed distance to the union
of discs goes through an erf edge of width ``edge_sigma`` (a Gaussian-blurred edge, i.e. an
optical PSF), so that a deformed image is obtained by mapping every pixel centre through the
inverse deformation and evaluating the pattern there -- no image is ever interpolated.

`render_view` does the same for a stereo rig looking at a plane or a cylinder: each pixel ray
is intersected with the surface, the hit point is mapped to the surface's texture coordinates
(millimetres) and the pattern is evaluated there, supersampled for anti-aliasing.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as nb
import numpy as np

from peghole_cli.interfaces import CameraIntrinsics, Extrinsics, StereoCalibration


@dataclass(frozen=True)
class SpecklePattern:
    """Discs (centres, radii) hashed into square cells for fast evaluation.

    Attributes:
      centers: (K, 2) disc centres in pattern units, sorted by cell.
      radii: (K,) disc radii.
      cell_start: (ny * nx + 1,) start index into ``centers`` of each cell.
      origin: (2,) pattern coordinate of the grid's corner; cell: cell size; nx, ny: grid size.
      edge_sigma: width of the erf edge; black, white: grey levels.
    """

    centers: np.ndarray
    radii: np.ndarray
    cell_start: np.ndarray
    origin: np.ndarray
    cell: float
    nx: int
    ny: int
    edge_sigma: float
    black: float
    white: float


def make_pattern(
    extent: tuple[float, float, float, float],
    *,
    radius: float = 2.0,
    fill: float = 0.5,
    edge_sigma: float = 0.6,
    black: float = 30.0,
    white: float = 220.0,
    seed: int = 0,
) -> SpecklePattern:
    """A random speckle over ``extent = (x0, y0, x1, y1)`` (pattern units).

    ``radius`` is the mean disc radius (radii uniform in ±25 %), ``fill`` the expected
    fraction of the area covered by discs.
    """
    rng = np.random.default_rng(seed)
    x0, y0, x1, y1 = extent
    rmax = 1.25 * radius
    margin = rmax + 5.0 * edge_sigma
    x0, y0, x1, y1 = x0 - margin, y0 - margin, x1 + margin, y1 + margin
    mean_r2 = radius**2 * (1.0 + 0.25**2 / 3.0)
    density = -math.log(1.0 - fill) / (math.pi * mean_r2)
    n = rng.poisson(density * (x1 - x0) * (y1 - y0))
    centers = np.column_stack([rng.uniform(x0, x1, n), rng.uniform(y0, y1, n)])
    radii = radius * rng.uniform(0.75, 1.25, n)
    cell = margin
    nx = int(math.ceil((x1 - x0) / cell)) + 1
    ny = int(math.ceil((y1 - y0) / cell)) + 1
    ci = np.minimum(((centers[:, 0] - x0) / cell).astype(np.int64), nx - 1)
    cj = np.minimum(((centers[:, 1] - y0) / cell).astype(np.int64), ny - 1)
    key = cj * nx + ci
    order = np.argsort(key, kind="stable")
    counts = np.bincount(key, minlength=nx * ny)
    start = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    return SpecklePattern(
        np.ascontiguousarray(centers[order]),
        np.ascontiguousarray(radii[order]),
        start,
        np.array([x0, y0]),
        float(cell),
        nx,
        ny,
        float(edge_sigma),
        float(black),
        float(white),
    )


@nb.njit(cache=True, parallel=True, fastmath=False)
def _eval_pattern(xs, ys, centers, radii, start, ox, oy, cell, nx, ny, sigma, black, white, out):
    inv = 1.0 / (math.sqrt(2.0) * sigma)
    reach = cell
    for k in nb.prange(xs.shape[0]):
        x = xs[k]
        y = ys[k]
        if not (math.isfinite(x) and math.isfinite(y)):
            out[k] = white
            continue
        ci = int(math.floor((x - ox) / cell))
        cj = int(math.floor((y - oy) / cell))
        sd = reach
        for j in range(max(cj - 1, 0), min(cj + 2, ny)):
            for i in range(max(ci - 1, 0), min(ci + 2, nx)):
                c = j * nx + i
                for d in range(start[c], start[c + 1]):
                    dx = x - centers[d, 0]
                    dy = y - centers[d, 1]
                    s = math.sqrt(dx * dx + dy * dy) - radii[d]
                    if s < sd:
                        sd = s
        cover = 0.5 * math.erfc(sd * inv)
        out[k] = white - (white - black) * cover


def evaluate(pattern: SpecklePattern, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Pattern intensity at pattern coordinates (x, y) (any equal shapes; NaN -> white)."""
    xs = np.ascontiguousarray(np.asarray(x, np.float64).ravel())
    ys = np.ascontiguousarray(np.asarray(y, np.float64).ravel())
    out = np.empty(xs.shape[0], np.float64)
    p = pattern
    _eval_pattern(
        xs, ys, p.centers, p.radii, p.cell_start, p.origin[0], p.origin[1], p.cell, p.nx, p.ny,
        p.edge_sigma, p.black, p.white, out,
    )  # fmt: skip
    return out.reshape(np.shape(x))


def to_uint8(image: np.ndarray, noise_sigma: float, rng: np.random.Generator) -> np.ndarray:
    """Add Gaussian noise (grey levels) and quantise to 8 bits, as a camera does."""
    noisy = image + rng.normal(0.0, noise_sigma, image.shape) if noise_sigma > 0 else image
    return np.clip(np.rint(noisy), 0, 255).astype(np.uint8)


def render_2d(
    pattern: SpecklePattern,
    shape: tuple[int, int],
    inverse_map=None,
    *,
    noise_sigma: float = 0.0,
    seed: int = 0,
) -> np.ndarray:
    """Render ``shape = (H, W)``; ``inverse_map(x, y) -> (X, Y)`` maps a pixel centre of this
    image to pattern coordinates (identity for the reference).  Returns uint8 if noise_sigma
    is given (> 0), else the exact float64 image."""
    h, w = shape
    y, x = np.mgrid[0:h, 0:w].astype(np.float64)
    if inverse_map is not None:
        x, y = inverse_map(x, y)
    img = evaluate(pattern, x, y)
    if noise_sigma > 0:
        return to_uint8(img, noise_sigma, np.random.default_rng(seed))
    return img


def invert_map(forward, x, y, iterations: int = 30):
    """Invert a smooth, near-identity forward map ``(X, Y) -> (x, y)`` by fixed-point iteration."""
    X = x.copy()
    Y = y.copy()
    for _ in range(iterations):
        fx, fy = forward(X, Y)
        X = X - (fx - x)
        Y = Y - (fy - y)
    return X, Y


# --------------------------------------------------------------------------- 3-D scenes


def d435_like_rig(width: int = 1280, height: int = 720, f_px: float = 640.0, baseline_m=0.05):
    """The nominal D435-like IR pair: identical pinholes, right imager 50 mm to the left's +x."""
    intr = CameraIntrinsics(width, height, f_px, f_px, (width - 1) / 2.0, (height - 1) / 2.0)
    ext = Extrinsics(np.eye(3), np.array([-baseline_m, 0.0, 0.0]))
    return StereoCalibration(intr, intr, ext)


@dataclass(frozen=True)
class Plane:
    """Plane through ``point`` with unit ``normal``; texture axes ``e1``, ``e2`` (metres)."""

    point: np.ndarray
    normal: np.ndarray
    e1: np.ndarray
    half_extent: tuple[float, float] = (np.inf, np.inf)

    def intersect(self, o, d):
        n = self.normal
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((self.point - o) @ n) / (d @ n)
        hit = o + t[..., None] * d
        rel = hit - self.point
        e2 = np.cross(n, self.e1)
        s1, s2 = rel @ self.e1, rel @ e2
        out = (np.abs(s1) > self.half_extent[0]) | (np.abs(s2) > self.half_extent[1])
        return np.where(out, np.nan, t), s1, s2

    def distance(self, p):
        return (np.asarray(p) - self.point) @ self.normal


@dataclass(frozen=True)
class Cylinder:
    """Cylinder of ``radius`` around the axis through ``point`` along unit ``axis``.

    Texture coordinates: arc length ``radius * angle`` from ``ref`` (unit, ⟂ axis) and the
    height along the axis.  Rays take the nearest hit (the convex side facing the camera).
    """

    point: np.ndarray
    axis: np.ndarray
    radius: float
    ref: np.ndarray
    half_extent: tuple[float, float] = (np.inf, np.inf)

    def intersect(self, o, d):
        a = self.axis
        w = o - self.point
        dp = d - (d @ a)[..., None] * a
        wp = w - (w @ a)[..., None] * a
        A = np.einsum("...i,...i", dp, dp)
        B = 2.0 * np.einsum("...i,...i", dp, wp)
        C = np.einsum("...i,...i", wp, wp) - self.radius**2
        disc = B * B - 4 * A * C
        with np.errstate(invalid="ignore"):
            t = (-B - np.sqrt(disc)) / (2 * A)
        t = np.where(disc >= 0, t, np.nan)
        hit = o + t[..., None] * d
        rel = hit - self.point
        h = rel @ a
        radial = rel - h[..., None] * a
        ref2 = np.cross(a, self.ref)
        ang = np.arctan2(radial @ ref2, radial @ self.ref)
        s1 = self.radius * ang
        out = (np.abs(s1) > self.half_extent[0]) | (np.abs(h) > self.half_extent[1])
        return np.where(out, np.nan, t), s1, h

    def distance(self, p):
        rel = np.asarray(p) - self.point
        radial = rel - (rel @ self.axis)[..., None] * self.axis
        return np.linalg.norm(radial, axis=-1) - self.radius


def render_view(
    surface,
    pattern: SpecklePattern,
    intr: CameraIntrinsics,
    T_world_cam: np.ndarray,
    *,
    supersample: int = 2,
    noise_sigma: float = 2.0,
    seed: int = 0,
    texture_scale: float = 1000.0,
    return_mask: bool = False,
):
    """Render one undistorted pinhole camera (uint8 (H, W)); background (no hit) is black.

    With ``return_mask`` also returns the bool (H, W) image of pixels fully on the surface.

    ``texture_scale`` converts the surface's texture coordinates (metres) into pattern units
    (default: millimetres).
    """
    h, w = intr.height, intr.width
    s = supersample
    offs = (np.arange(s) + 0.5) / s - 0.5
    acc = np.zeros((h, w))
    hits = np.zeros((h, w), np.int32)
    R = T_world_cam[:3, :3]
    o = T_world_cam[:3, 3]
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    for dy in offs:
        for dx in offs:
            xn = (u + dx - intr.ppx) / intr.fx
            yn = (v + dy - intr.ppy) / intr.fy
            d_cam = np.stack([xn, yn, np.ones_like(xn)], axis=-1)
            d = d_cam @ R.T
            t, s1, s2 = surface.intersect(o, d)
            val = evaluate(pattern, s1 * texture_scale, s2 * texture_scale)
            hit = np.isfinite(t) & (t > 0)
            acc += np.where(hit, val, 0.0)
            hits += hit
    img = to_uint8(acc / (s * s), noise_sigma, np.random.default_rng(seed))
    return (img, hits == s * s) if return_mask else img


def converging_rig(angle_deg: float = 25.0, distance_m: float = 0.3, *, width: int = 640,
                   height: int = 480, f_px: float = 800.0):  # fmt: skip
    """Two identical pinholes whose optical axes converge by ``angle_deg`` on a point
    ``distance_m`` in front of the rig's centre (the DIC users' stereo setup: wide
    disparities, foreshortening differing between the views).

    Returns (StereoCalibration, T_world_left) in a world frame at the rig's centre (z
    forward, x to the right): the axes meet at (0, 0, distance_m).
    """
    half = math.radians(angle_deg) / 2.0
    b = 2.0 * distance_m * math.tan(half)
    def yaw(a):
        c, s = math.cos(a), math.sin(a)
        return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])

    T_wl = np.eye(4)
    T_wl[:3, :3] = yaw(half)  # the left camera turns right, towards the centre
    T_wl[:3, 3] = [-b / 2.0, 0.0, 0.0]
    T_wr = np.eye(4)
    T_wr[:3, :3] = yaw(-half)
    T_wr[:3, 3] = [b / 2.0, 0.0, 0.0]
    T_rl = np.linalg.inv(T_wr) @ T_wl
    intr = CameraIntrinsics(width, height, f_px, f_px, (width - 1) / 2.0, (height - 1) / 2.0)
    return StereoCalibration(intr, intr, Extrinsics(T_rl[:3, :3], T_rl[:3, 3])), T_wl
