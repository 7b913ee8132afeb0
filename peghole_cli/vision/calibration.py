"""Stereo and hand-eye calibration from views of a planar checkerboard (paper §III-B).

Zhang's method per imager (``cv2.calibrateCamera``), the left→right extrinsics with the intrinsics
held (``cv2.stereoCalibrate``), then the camera mount ``A_c^p`` of eq. (4) -- the left optical
frame in the flange frame -- by ``cv2.calibrateHandEye`` (every method, the most self-consistent
kept) refined by nonlinear least squares on the reprojection error of both imagers.

Frames in names: ``T_a_b`` maps coordinates in b to a; ``board`` is the target frame of
`peghole_cli.scene.target` (origin at the first inner corner, x along the columns, z out of the
printed face); ``cam`` is the left (master) optical frame, OpenCV convention.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from peghole_cli import geometry
from peghole_cli.camera import brown_conrady
from peghole_cli.errors import UserError

HAND_EYE_METHODS = {
    "TSAI": cv2.CALIB_HAND_EYE_TSAI,
    "PARK": cv2.CALIB_HAND_EYE_PARK,
    "HORAUD": cv2.CALIB_HAND_EYE_HORAUD,
    "ANDREFF": cv2.CALIB_HAND_EYE_ANDREFF,
    "DANIILIDIS": cv2.CALIB_HAND_EYE_DANIILIDIS,
}

DISTORTION_FLAGS = {
    "none": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2p1p2": cv2.CALIB_FIX_K3,
    "k1k2p1p2k3": 0,
}

_SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-5)
_CALIB_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 200, 1e-12)


class CalibrationError(UserError):
    """The calibration cannot be computed from what the camera saw (e.g. too few usable views)."""


# ============================================================================ small geometry


def pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """`geometry.pose` for a translation in any shape OpenCV returns ((3,), (3, 1))."""
    return geometry.pose(R, np.ravel(t))


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid 4x4 transform."""
    R, t = T[:3, :3], T[:3, 3]
    return pose(R.T, -R.T @ t)


def transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    """Apply a 4x4 transform to (N, 3) points."""
    return p @ T[:3, :3].T + T[:3, 3]


def rotation_angle_rad(R: np.ndarray) -> float:
    return float(np.arccos(np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)))


def pose_from_vec(x: np.ndarray) -> np.ndarray:
    """6-vector [rotation vector; translation] → 4x4."""
    return pose(Rotation.from_rotvec(x[:3]).as_matrix(), x[3:6])


def vec_from_pose(T: np.ndarray) -> np.ndarray:
    return np.concatenate([Rotation.from_matrix(T[:3, :3]).as_rotvec(), T[:3, 3]])


def rigid_fit(p_src: np.ndarray, p_dst: np.ndarray) -> np.ndarray:
    """Least-squares rigid T with ``p_dst ≈ T p_src`` (Kabsch), (N, 3) each."""
    c_s, c_d = p_src.mean(0), p_dst.mean(0)
    U, _, Vt = np.linalg.svd((p_src - c_s).T @ (p_dst - c_d))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    R = Vt.T @ D @ U.T
    return pose(R, c_d - R @ c_s)


# ============================================================================ corner detection


def _board_square_parity(cols: int, rows: int) -> tuple[np.ndarray, np.ndarray]:
    """Centres of all squares (corner units) and whether each is dark (a + b even)."""
    a, b = np.meshgrid(np.arange(cols + 1), np.arange(rows + 1))
    centres = np.column_stack([a.ravel() - 0.5, b.ravel() - 0.5])
    return centres, (a.ravel() + b.ravel()) % 2 == 0


def _sample(img: np.ndarray, uv: np.ndarray) -> np.ndarray:
    h, w = img.shape
    u = np.clip(np.rint(uv[:, 0]).astype(int), 0, w - 1)
    v = np.clip(np.rint(uv[:, 1]).astype(int), 0, h - 1)
    return img[v, u].astype(float)


def canonical_order(grid: np.ndarray, img: np.ndarray) -> np.ndarray | None:
    """Reorder a (rows, cols, 2) corner grid into the board's own order.

    OpenCV's order is ambiguous up to the board's symmetries (and can come out mirrored). The
    printed face is seen from the front, so x (columns) × y (rows) must point away from the
    camera: a negative 2-D cross product in the image (y down). Of the two orders left, the one
    whose square (0, 0) -- diagonally outside corner 0 -- is dark wins; both are judged over all
    squares. Returns None when the colours do not decide (a 180°-symmetric board).
    """
    rows, cols = grid.shape[:2]
    cands = [grid, grid[::-1], grid[:, ::-1], grid[::-1, ::-1]]
    if rows == cols:
        cands += [np.swapaxes(g, 0, 1) for g in cands]
    centres, dark = _board_square_parity(cols, rows)
    ij = np.stack(np.meshgrid(np.arange(cols), np.arange(rows)), axis=-1).reshape(-1, 2)
    ij = ij.astype(np.float64)
    # Sample a few points inside each square (avoid its edges) to be robust to noise.
    offsets = np.array([[0.0, 0.0], [0.2, 0.2], [-0.2, 0.2], [0.2, -0.2], [-0.2, -0.2]])
    best, best_score, second = None, np.inf, np.inf
    for g in cands:
        ex, ey = g[0, 1] - g[0, 0], g[1, 0] - g[0, 0]
        if ex[0] * ey[1] - ex[1] * ey[0] >= 0.0:
            continue
        H, _ = cv2.findHomography(ij, g.reshape(-1, 2).astype(np.float64))
        if H is None:
            continue
        vals = []
        for o in offsets:
            uv = cv2.perspectiveTransform((centres + o)[None].astype(np.float64), H)[0]
            vals.append(_sample(img, uv))
        v = np.mean(vals, axis=0)
        score = v[dark].mean() - v[~dark].mean()  # negative: dark squares where they should be
        if score < best_score:
            best, best_score, second = g, score, best_score
        else:
            second = min(second, score)
    if best is None or not best_score < 0.0 or abs(second - best_score) < 1e-6:
        return None
    return np.ascontiguousarray(best.reshape(-1, 2))


def detect_corners(img: np.ndarray, cols: int, rows: int, subpix_half_px: int = 11
                   ) -> np.ndarray | None:
    """Inner corners of a ``cols`` x ``rows`` checkerboard, (rows*cols, 2) float64, board order.

    ``cv2.findChessboardCorners`` (fast; ``findChessboardCornersSB`` if it fails), then
    ``cornerSubPix`` on a float copy blurred in proportion to the square size: the blur removes
    the 8-bit quantisation and texture aliasing that bias the gradient-based refinement
    (measured on rendered views: 0.063 → 0.025 px RMS against the true projections). None when
    the board is not found in full.
    """
    img = np.ascontiguousarray(img)
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    ok, c = cv2.findChessboardCorners(img, (cols, rows), flags=flags)
    if not ok:
        ok, c = cv2.findChessboardCornersSB(img, (cols, rows), flags=cv2.CALIB_CB_NORMALIZE_IMAGE)
        if not ok:
            return None
    # The window and the blur must stay well inside the neighbouring squares.
    spacing = float(np.median(np.linalg.norm(np.diff(c.reshape(rows, cols, 2), axis=1), axis=-1)))
    half = int(max(2, min(subpix_half_px, np.floor(0.45 * spacing))))
    sigma = float(np.clip(0.08 * spacing, 0.5, 3.0))
    smooth = cv2.GaussianBlur(img.astype(np.float32), (0, 0), sigma)
    c = cv2.cornerSubPix(smooth, c.astype(np.float32), (half, half), (-1, -1), _SUBPIX_CRITERIA)
    return canonical_order(c.reshape(rows, cols, 2).astype(np.float64), img)


# ============================================================================ stereo (Zhang)


@dataclass(frozen=True)
class CameraFit:
    """One imager: intrinsics, per-view board poses, reprojection errors."""

    K: np.ndarray
    dist: np.ndarray
    T_cam_board: tuple[np.ndarray, ...]
    rms_px: float
    mean_px: float
    per_view_rms_px: np.ndarray


@dataclass(frozen=True)
class StereoFit:
    left: CameraFit
    right: CameraFit
    T_right_left: np.ndarray
    """p_right = T_right_left p_left (OpenCV's R, T of stereoCalibrate)."""
    rms_px: float
    image_size: tuple[int, int]


def _errors(obj: np.ndarray, img_pts: list[np.ndarray], K, dist, T_cam_board) -> np.ndarray:
    return np.concatenate([np.linalg.norm(brown_conrady(transform(T, obj), K, dist) - uv, axis=1)
                           for uv, T in zip(img_pts, T_cam_board, strict=False)])


def calibrate_camera(obj: np.ndarray, img_pts: list[np.ndarray], image_size: tuple[int, int],
                     distortion: str = "k1k2p1p2") -> CameraFit:
    """Zhang's method: intrinsics, distortion and board poses from >= 3 views (paper ref. [18])."""
    objs = [obj.astype(np.float32)] * len(img_pts)
    imgs = [p.astype(np.float32).reshape(-1, 1, 2) for p in img_pts]
    rms, K, dist, rvecs, tvecs = cv2.calibrateCamera(
        objs, imgs, image_size, None, None, flags=DISTORTION_FLAGS[distortion],
        criteria=_CALIB_CRITERIA)
    T = tuple(pose(cv2.Rodrigues(r)[0], t) for r, t in zip(rvecs, tvecs, strict=False))
    dist = np.ravel(dist)[:5].astype(float)
    err = _errors(obj, img_pts, K, dist, T)
    n = obj.shape[0]
    per_view = np.sqrt(np.mean(err.reshape(len(img_pts), n) ** 2, axis=1))
    return CameraFit(K, dist, T, float(rms), float(err.mean()), per_view)


def calibrate_stereo(obj: np.ndarray, pts_left: list[np.ndarray], pts_right: list[np.ndarray],
                     image_size: tuple[int, int], distortion: str = "k1k2p1p2") -> StereoFit:
    """Zhang per imager, then the left→right extrinsics with the intrinsics held."""
    left = calibrate_camera(obj, pts_left, image_size, distortion)
    right = calibrate_camera(obj, pts_right, image_size, distortion)
    objs = [obj.astype(np.float32)] * len(pts_left)
    rms, *_, R, T, _E, _F = cv2.stereoCalibrate(
        objs, [p.astype(np.float32).reshape(-1, 1, 2) for p in pts_left],
        [p.astype(np.float32).reshape(-1, 1, 2) for p in pts_right],
        left.K, left.dist, right.K, right.dist, image_size,
        flags=cv2.CALIB_FIX_INTRINSIC, criteria=_CALIB_CRITERIA)
    return StereoFit(left, right, pose(R, T), float(rms), (image_size[0], image_size[1]))


def triangulate(fit: StereoFit, uv_left: np.ndarray, uv_right: np.ndarray) -> np.ndarray:
    """(N, 3) points in the left optical frame from matched (N, 2) pixel positions."""
    nl = cv2.undistortPoints(uv_left.reshape(-1, 1, 2), fit.left.K, fit.left.dist).reshape(-1, 2)
    nr = cv2.undistortPoints(uv_right.reshape(-1, 1, 2), fit.right.K, fit.right.dist).reshape(-1, 2)
    P1 = np.hstack([np.eye(3), np.zeros((3, 1))])
    P2 = fit.T_right_left[:3, :]
    X = cv2.triangulatePoints(P1, P2, nl.T, nr.T)
    return (X[:3] / X[3]).T


# ============================================================================ hand-eye


@dataclass(frozen=True)
class HandEyeFit:
    """Camera mount ``T_flange_cam`` (``A_c^p`` of eq. (4)) and how well it explains the views.

    Attributes:
      T_flange_cam: the mount.
      T_base_board: the board pose the mount implies (mean over views / refined jointly).
      consistency_mm: RMS scatter of the board corners mapped to the base frame through each
        view's chain ``O_T_EE · T_flange_cam · T_cam_board`` (0 for a perfect calibration).
      reprojection_px: RMS reprojection error of both imagers through the full chain.
      method: the ``cv2.calibrateHandEye`` method kept (+ "+NLLS" when refined).
      per_method_mm: consistency of every method tried.
    """

    T_flange_cam: np.ndarray
    T_base_board: np.ndarray
    consistency_mm: float
    reprojection_px: float
    method: str
    per_method_mm: dict = field(default_factory=dict)


def board_in_base(T_base_flange: list[np.ndarray], T_cam_board: list[np.ndarray],
                  T_flange_cam: np.ndarray, obj: np.ndarray) -> np.ndarray:
    """(views, N, 3) board corners in the base frame through each view's chain."""
    return np.stack([transform(F @ T_flange_cam @ C, obj)
                     for F, C in zip(T_base_flange, T_cam_board, strict=False)])


def consistency_mm(T_base_flange, T_cam_board, T_flange_cam, obj) -> tuple[float, np.ndarray]:
    """RMS scatter [mm] of the corners over views, and the board pose fitted to their mean."""
    p = board_in_base(T_base_flange, T_cam_board, T_flange_cam, obj)
    mean = p.mean(axis=0)
    rms = float(np.sqrt(np.mean(np.sum((p - mean) ** 2, axis=-1)))) * 1e3
    return rms, rigid_fit(obj, mean)


def chain_residuals(T_base_flange, T_flange_cam, T_base_board, obj, fit: StereoFit,
                    pts_left, pts_right) -> np.ndarray:
    """Reprojection residuals [px] of both imagers through ``inv(O_T_EE · X) · T_base_board``."""
    out = []
    for F, ul, ur in zip(T_base_flange, pts_left, pts_right, strict=False):
        p_cam = transform(inv(F @ T_flange_cam) @ T_base_board, obj)
        out.append((brown_conrady(p_cam, fit.left.K, fit.left.dist) - ul).ravel())
        p_right = transform(fit.T_right_left, p_cam)
        out.append((brown_conrady(p_right, fit.right.K, fit.right.dist) - ur).ravel())
    return np.concatenate(out)


def calibrate_hand_eye(T_base_flange: list[np.ndarray], fit: StereoFit, obj: np.ndarray,
                       pts_left: list[np.ndarray], pts_right: list[np.ndarray], *,
                       methods: tuple[str, ...] = tuple(HAND_EYE_METHODS),
                       refine: bool = True) -> HandEyeFit:
    """Eye-in-hand calibration, camera → flange.

    Every ``cv2.calibrateHandEye`` method is run on the flange poses and the left imager's board
    poses; the one with the smallest corner scatter in the base frame is kept and, with
    ``refine``, polished together with the board pose by least squares on the reprojection
    error of both imagers.
    """
    C = list(fit.left.T_cam_board)
    R_g = [F[:3, :3] for F in T_base_flange]
    t_g = [F[:3, 3] for F in T_base_flange]
    R_t = [c[:3, :3] for c in C]
    t_t = [c[:3, 3] for c in C]
    results = {}
    for name in methods:
        try:
            R, t = cv2.calibrateHandEye(R_g, t_g, R_t, t_t, method=HAND_EYE_METHODS[name])
        except cv2.error:
            continue
        X = pose(R, t)
        if not np.all(np.isfinite(X)):
            continue
        results[name] = (consistency_mm(T_base_flange, C, X, obj)[0], X)
    if not results:
        raise CalibrationError("hand-eye calibration failed with every method")
    method = min(results, key=lambda k: results[k][0])
    X = results[method][1]
    B = consistency_mm(T_base_flange, C, X, obj)[1]
    if refine:
        def f(x: np.ndarray) -> np.ndarray:
            return chain_residuals(T_base_flange, pose_from_vec(x[:6]), pose_from_vec(x[6:]),
                                   obj, fit, pts_left, pts_right)

        sol = least_squares(f, np.concatenate([vec_from_pose(X), vec_from_pose(B)]),
                            method="lm", x_scale="jac", xtol=1e-12, ftol=1e-12)
        X, B = pose_from_vec(sol.x[:6]), pose_from_vec(sol.x[6:])
        method += "+NLLS"
    res = chain_residuals(T_base_flange, X, B, obj, fit, pts_left, pts_right)
    rms_px = float(np.sqrt(np.mean(res.reshape(-1, 2) ** 2) * 2.0))
    return HandEyeFit(X, B, consistency_mm(T_base_flange, C, X, obj)[0], rms_px, method,
                      {k: v[0] for k, v in results.items()})


# ============================================================================ artefacts


def calibration_dict(fit: StereoFit, hand_eye: HandEyeFit, errors: dict) -> dict:
    """The content of ``calibration.json`` (matrices as nested lists, row-major)."""
    return {
        "image_size_px": list(fit.image_size),
        "left": {"K": fit.left.K, "dist": fit.left.dist,
                 "reprojection_error_px_rms": fit.left.rms_px},
        "right": {"K": fit.right.K, "dist": fit.right.dist,
                  "reprojection_error_px_rms": fit.right.rms_px},
        "R_right_left": fit.T_right_left[:3, :3],
        "T_right_left_m": fit.T_right_left[:3, 3],
        "baseline_m": float(np.linalg.norm(fit.T_right_left[:3, 3])),
        "T_flange_camera": hand_eye.T_flange_cam,
        "hand_eye_method": hand_eye.method,
        "errors": errors,
    }


def write_yaml(path, fit: StereoFit, hand_eye: HandEyeFit) -> None:
    """The calibration in OpenCV's YAML (``cv2.FileStorage``), as OpenCV tools read it."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    try:
        fs.write("image_width", int(fit.image_size[0]))
        fs.write("image_height", int(fit.image_size[1]))
        fs.write("K_left", fit.left.K)
        fs.write("dist_left", fit.left.dist.reshape(1, -1))
        fs.write("K_right", fit.right.K)
        fs.write("dist_right", fit.right.dist.reshape(1, -1))
        fs.write("R", fit.T_right_left[:3, :3])
        fs.write("T", fit.T_right_left[:3, 3].reshape(3, 1))
        fs.write("T_flange_camera", hand_eye.T_flange_cam)
        fs.write("reprojection_error_left_px", fit.left.rms_px)
        fs.write("reprojection_error_right_px", fit.right.rms_px)
    finally:
        fs.release()
