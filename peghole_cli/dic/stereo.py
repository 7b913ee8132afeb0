"""Stereo DIC reconstruction of one IR pair: grid on the left (master) image, coarse disparity
on rectified half-resolution images (OpenCV SGBM), IC-GN in the original images, triangulation
(paper §III-B).  Everything is in the left (master) camera's optical frame, metres.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from peghole_cli.dic.bspline import as_gray_float32
from peghole_cli.dic.correlate import correlate, grid_points
from peghole_cli.dic.ply import read_ply, write_ply
from peghole_cli.interfaces import StereoCalibration


@dataclass(frozen=True)
class StereoRig:
    """Plain-array stereo calibration: ``p_right = R @ p_left + t`` (metres)."""

    K_left: np.ndarray
    dist_left: np.ndarray
    K_right: np.ndarray
    dist_right: np.ndarray
    R: np.ndarray
    t: np.ndarray
    size: tuple[int, int]  # (width, height)

    @staticmethod
    def from_calibration(calib: StereoCalibration) -> StereoRig:
        return StereoRig(
            calib.left.K, calib.left.dist, calib.right.K, calib.right.dist,
            np.asarray(calib.right_from_left.R_to_from, float),
            np.asarray(calib.right_from_left.t_to_from_m, float).reshape(3),
            (calib.left.width, calib.left.height),
        )  # fmt: skip

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.t))


def as_rig(calib) -> StereoRig:
    if isinstance(calib, StereoRig):
        return calib
    if isinstance(calib, StereoCalibration):
        return StereoRig.from_calibration(calib)
    raise TypeError(f"expected StereoCalibration or StereoRig, got {type(calib).__name__}")


@dataclass(frozen=True)
class PointCloud:
    """One view's DIC points (all grid points; invalid ones have NaN xyz).

    Attributes:
      xyz: (N, 3) points in the left camera frame [m].
      grid_ij: (N, 2) int (row, column) index of each point in the grid.
      uv_left, uv_right: (N, 2) x/y pixel positions in the left and right images.
      zncc: (N,) ZNCC of the left-right match.
      valid: (N,) bool.
      step: grid pitch in pixels.
    """

    xyz: np.ndarray
    grid_ij: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    zncc: np.ndarray
    valid: np.ndarray
    step: int = 5

    def __len__(self) -> int:
        return len(self.valid)

    def transformed(self, T: np.ndarray) -> PointCloud:
        """The cloud with xyz mapped by the 4x4 ``T`` (e.g. into view 0's frame)."""
        xyz = self.xyz @ T[:3, :3].T + T[:3, 3]
        return PointCloud(xyz, self.grid_ij, self.uv_left, self.uv_right, self.zncc,
                          self.valid, self.step)  # fmt: skip


def write_cloud_ply(path, cloud: PointCloud, *, valid_only: bool = True, binary=True):
    """PLY with x y z [m], grid i j, zncc and the left pixel u v of each point."""
    k = cloud.valid if valid_only else np.ones(len(cloud), bool)
    return write_ply(
        path,
        {
            "x": cloud.xyz[k, 0].astype(np.float64),
            "y": cloud.xyz[k, 1].astype(np.float64),
            "z": cloud.xyz[k, 2].astype(np.float64),
            "grid_i": cloud.grid_ij[k, 0].astype(np.int32),
            "grid_j": cloud.grid_ij[k, 1].astype(np.int32),
            "zncc": cloud.zncc[k].astype(np.float32),
            "u": cloud.uv_left[k, 0].astype(np.float32),
            "v": cloud.uv_left[k, 1].astype(np.float32),
        },
        binary=binary,
    )


def read_cloud_ply(path, step: int = 5) -> PointCloud:
    v, _ = read_ply(path)
    xyz = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    n = len(xyz)
    uv = np.column_stack([v["u"], v["v"]]).astype(np.float64)
    return PointCloud(
        xyz, np.column_stack([v["grid_i"], v["grid_j"]]).astype(np.int64), uv,
        np.full((n, 2), np.nan), v["zncc"].astype(np.float64), np.isfinite(xyz).all(1), step,
    )  # fmt: skip


def triangulate(uv_left, uv_right, calib) -> np.ndarray:
    """3-D points (left camera frame, metres) from matched pixels, by the midpoint of the
    two back-projected rays (undistorted normalised coordinates).  NaN in, NaN out."""
    rig = as_rig(calib)
    uv_left = np.asarray(uv_left, np.float64).reshape(-1, 2)
    uv_right = np.asarray(uv_right, np.float64).reshape(-1, 2)
    if uv_left.shape != uv_right.shape:
        raise ValueError(f"uv_left {uv_left.shape} and uv_right {uv_right.shape} differ")
    out = np.full((len(uv_left), 3), np.nan)
    ok = np.isfinite(uv_left).all(1) & np.isfinite(uv_right).all(1)
    if not ok.any():
        return out
    nl = cv2.undistortPoints(uv_left[ok].reshape(-1, 1, 2), rig.K_left, rig.dist_left)
    nr = cv2.undistortPoints(uv_right[ok].reshape(-1, 1, 2), rig.K_right, rig.dist_right)
    dl = np.concatenate([nl.reshape(-1, 2), np.ones((ok.sum(), 1))], axis=1)
    dr_r = np.concatenate([nr.reshape(-1, 2), np.ones((ok.sum(), 1))], axis=1)
    Rt = rig.R.T
    dr = dr_r @ Rt.T  # right rays in the left frame
    c = -Rt @ rig.t  # right camera centre in the left frame
    # closest points o + s dl and c + r dr
    a = np.einsum("ij,ij->i", dl, dl)
    b = np.einsum("ij,ij->i", dl, dr)
    e = np.einsum("ij,ij->i", dr, dr)
    d1 = dl @ c
    d2 = dr @ c
    den = a * e - b * b
    s = (d1 * e - b * d2) / den
    r = (b * d1 - a * d2) / den
    out[ok] = 0.5 * (s[:, None] * dl + (c + r[:, None] * dr))
    return out


def project(xyz_left, calib, camera: str = "left") -> np.ndarray:
    """Pixels of left-frame points in the left or right image."""
    rig = as_rig(calib)
    xyz = np.asarray(xyz_left, np.float64).reshape(-1, 3)
    if camera == "left":
        R, t, K, d = np.eye(3), np.zeros(3), rig.K_left, rig.dist_left
    else:
        R, t, K, d = rig.R, rig.t, rig.K_right, rig.dist_right
    uv, _ = cv2.projectPoints(xyz, cv2.Rodrigues(R)[0], t, K, d)
    return uv.reshape(-1, 2)


def coarse_disparity_guess(left, right, uv_left, calib, *, depth_range_m=(0.15, 1.2), scale=0.5):
    """Integer-accuracy right-image positions of ``uv_left`` from SGBM on rectified,
    down-scaled images; NaN where SGBM has no disparity."""
    rig = as_rig(calib)
    w, h = rig.size
    sw, sh = int(round(w * scale)), int(round(h * scale))
    R1, R2, P1, P2, *_ = cv2.stereoRectify(
        rig.K_left, rig.dist_left, rig.K_right, rig.dist_right, (w, h), rig.R,
        rig.t.reshape(3, 1), flags=cv2.CALIB_ZERO_DISPARITY, alpha=0, newImageSize=(sw, sh),
    )  # fmt: skip
    f_rect = P1[0, 0]
    base = abs(P2[0, 3] / P2[0, 0])
    d_lo = f_rect * base / depth_range_m[1]
    d_hi = f_rect * base / depth_range_m[0]
    min_d = int(np.floor(d_lo)) - 2
    num_d = int(np.ceil((d_hi - min_d) / 16.0)) * 16
    sigma = 0.5 / scale
    ims = []
    for img, K, d, R, P in ((left, rig.K_left, rig.dist_left, R1, P1),
                            (right, rig.K_right, rig.dist_right, R2, P2)):  # fmt: skip
        mx, my = cv2.initUndistortRectifyMap(K, d, R, P, (sw, sh), cv2.CV_32FC1)
        blurred = cv2.GaussianBlur(img, (0, 0), sigma)
        ims.append(cv2.remap(blurred, mx, my, cv2.INTER_LINEAR).astype(np.uint8))
    bs = 5
    sgbm = cv2.StereoSGBM_create(
        minDisparity=min_d, numDisparities=num_d, blockSize=bs, P1=8 * bs * bs,
        P2=32 * bs * bs, uniquenessRatio=5, disp12MaxDiff=2,
        mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY,
    )  # fmt: skip
    disp = sgbm.compute(ims[0], ims[1]).astype(np.float32) / 16.0
    disp[disp < min_d] = np.nan
    rect = cv2.undistortPoints(
        np.asarray(uv_left, np.float64).reshape(-1, 1, 2), rig.K_left, rig.dist_left, R=R1, P=P1
    ).reshape(-1, 2)
    ix = np.clip(np.rint(rect[:, 0]).astype(int), 0, sw - 1)
    iy = np.clip(np.rint(rect[:, 1]).astype(int), 0, sh - 1)
    dd = disp[iy, ix]
    rr = np.column_stack([rect[:, 0] - dd, rect[:, 1]])
    # rectified right pixel -> normalised rectified ray -> right camera -> right pixel
    ray = np.column_stack([(rr[:, 0] - P2[0, 2]) / P2[0, 0], (rr[:, 1] - P2[1, 2]) / P2[1, 1],
                           np.ones(len(rr))])  # fmt: skip
    ray_r = ray @ R2  # R2^T applied to row vectors
    out = np.full((len(rr), 2), np.nan)
    ok = np.isfinite(ray_r).all(1)
    if ok.any():
        uv, _ = cv2.projectPoints(ray_r[ok], np.zeros(3), np.zeros(3), rig.K_right, rig.dist_right)
        out[ok] = uv.reshape(-1, 2)
    return out


def _fill_along_rows(pts, guess):
    """Fill SGBM holes by interpolating the guessed displacement along each grid row, so that
    IC-GN starts near the answer instead of searching blindly."""
    disp = guess - pts
    out = disp.copy()
    for y in np.unique(pts[:, 1]):
        row = np.flatnonzero(pts[:, 1] == y)
        ok = np.isfinite(disp[row, 0]) & np.isfinite(disp[row, 1])
        if ok.sum() == 0 or ok.all():
            continue
        x = pts[row, 0]
        xo = x[ok]
        for c in range(2):
            do = disp[row[ok], c]
            filled = np.interp(x, xo, do)
            # beyond the ends (SGBM leaves a band of numDisparities columns empty on the
            # left) extrapolate the trend of the nearest valid points linearly
            for end, sel in ((xo[0], x < xo[0]), (xo[-1], x > xo[-1])):
                if sel.any() and ok.sum() >= 4:
                    near = np.argsort(np.abs(xo - end))[: min(12, ok.sum())]
                    a, b = np.polyfit(xo[near], do[near], 1)
                    filled[sel] = a * x[sel] + b
            out[row[~ok], c] = filled[~ok]
    return pts + out


def reconstruct_pair(
    left,
    right,
    calib,
    *,
    step: int = 5,
    subset: int = 21,
    shape: str = "quadratic",
    roi=None,
    mask=None,
    depth_range_m=(0.15, 1.2),
    zncc_min: float = 0.9,
    num_threads: int | None = None,
    **correlate_kw,
) -> PointCloud:
    """Reconstruct one stereo pair: a ``step``-pitch grid on the left image matched in the
    right one and triangulated.

    Args:
      left, right: (H, W) single-channel IR images.
      calib: `StereoCalibration` (or `StereoRig`).
      shape: subset shape function; "quadratic" by default because an affine subset on a
        curved sheet is biased along the normal (about 0.1 mm on an 80 mm radius at 300 mm).
      roi: optional (x0, y0, x1, y1) pixel box of the grid on the left image.
      mask: optional bool (H, W) left-image mask, True where the surface is usable (holes,
        background False); masked subsets are invalid.
      depth_range_m: (near, far) bounds of the SGBM disparity search.
      correlate_kw: passed to `correlate` (e.g. ``prefilter_sigma``, ``max_iter``).
    """
    rig = as_rig(calib)
    L = as_gray_float32(left, "left")
    R = as_gray_float32(right, "right")
    if L.shape != R.shape:
        raise ValueError(f"left {L.shape} and right {R.shape} images differ in size")
    if (L.shape[1], L.shape[0]) != tuple(rig.size):
        raise ValueError(
            f"images are {L.shape[1]}x{L.shape[0]} but the calibration is for "
            f"{rig.size[0]}x{rig.size[1]}"
        )
    pts = grid_points(L.shape, step=step, subset=subset, roi=roi)
    if len(pts) == 0:
        raise ValueError("the ROI holds no grid point whose subset fits in the image")
    u8 = [np.clip(im, 0, 255).astype(np.uint8) for im in (L, R)]
    guess = coarse_disparity_guess(u8[0], u8[1], pts, rig, depth_range_m=depth_range_m)
    guess = _fill_along_rows(pts, guess)
    res = correlate(
        L, R, pts, subset=subset, shape=shape, initial=guess - pts, mask=mask,
        zncc_min=zncc_min, num_threads=num_threads, **correlate_kw,
    )  # fmt: skip
    xyz = triangulate(pts, res.points, rig)
    xyz[~res.valid] = np.nan
    valid = res.valid & np.isfinite(xyz).all(1) & (xyz[:, 2] > 0)
    x0, y0 = pts[:, 0].min(), pts[:, 1].min()
    grid_ij = np.column_stack([np.rint((pts[:, 1] - y0) / step), np.rint((pts[:, 0] - x0) / step)])
    return PointCloud(
        xyz, grid_ij.astype(np.int64), pts, res.points, res.zncc, valid, step
    )
