"""The one camera model: pinhole + Brown-Conrady distortion, and the calibrated stereo pair.

A `Camera` is what the calibrate stage estimates for one imager and what
`interfaces.CameraIntrinsics` (``rs2_intrinsics``) carries: ``K`` and OpenCV's five distortion
coefficients (k1 k2 p1 p2 k3).  A `StereoRig` is two of them with ``p_right = R p_left + t``.

Conventions: optical frames are OpenCV's (x right, y down, z forward), pixels x right / y down
with pixel centres at integer coordinates, lengths in metres.  "Undistorted pixels" are the
pixels an ideal pinhole camera with the same ``K`` would see.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from peghole_cli.interfaces import CameraIntrinsics, StereoCalibration


def brown_conrady(p_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """`Camera.project` in numpy for (..., 3) camera points (pinhole + OpenCV's k1 k2 p1 p2 k3):
    the form the calibration's least squares differentiate; equal to cv2.projectPoints to
    rounding (tests/test_calibrate_math.py)."""
    k1, k2, p1, p2, k3 = (list(np.ravel(dist)) + [0.0] * 5)[:5]
    x = p_cam[..., 0] / p_cam[..., 2]
    y = p_cam[..., 1] / p_cam[..., 2]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return np.stack([K[0, 0] * xd + K[0, 1] * yd + K[0, 2], K[1, 1] * yd + K[1, 2]], axis=-1)


@dataclass(frozen=True)
class Camera:
    """One imager: 3x3 ``K`` and (5,) distortion ``dist`` (OpenCV's Brown-Conrady order)."""

    K: np.ndarray
    dist: np.ndarray

    @staticmethod
    def from_intrinsics(c: CameraIntrinsics) -> Camera:
        return Camera(c.K, c.dist)

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        """(N, 2) distorted pixels of (N, 3) points of the camera's own optical frame."""
        q = np.asarray(p_cam, np.float64).reshape(-1, 1, 3)
        uv, _ = cv2.projectPoints(q, np.zeros(3), np.zeros(3), self.K, self.dist)
        return uv.reshape(-1, 2)

    def project_pinhole(self, p_cam: np.ndarray) -> np.ndarray:
        """(N, 2) undistorted pixels of (N, 3) camera-frame points (no lens distortion)."""
        p = np.asarray(p_cam, float).reshape(-1, 3)
        return p[:, :2] / p[:, 2:3] @ self.K[:2, :2].T + self.K[:2, 2]

    def normalised(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) undistorted normalised coordinates (x/z, y/z) of (N, 2) distorted pixels."""
        q = np.asarray(uv, np.float64).reshape(-1, 1, 2)
        return cv2.undistortPoints(q, self.K, self.dist).reshape(-1, 2)

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """(N, 2) undistorted pixels of (N, 2) distorted pixels."""
        return self.normalised(uv) @ self.K[:2, :2].T + self.K[:2, 2]

    def rays(self, uv: np.ndarray) -> np.ndarray:
        """(N, 3) unit viewing directions (camera frame) of (N, 2) distorted pixels."""
        xn = self.normalised(uv)
        d = np.column_stack([xn, np.ones(len(xn))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def pinhole_rays(self, uv_u: np.ndarray) -> np.ndarray:
        """(N, 3) unit viewing directions of (N, 2) UNDISTORTED pixels."""
        uv_u = np.asarray(uv_u, float).reshape(-1, 2)
        xn = (uv_u - self.K[:2, 2]) @ np.linalg.inv(self.K[:2, :2]).T
        d = np.column_stack([xn, np.ones(len(xn))])
        return d / np.linalg.norm(d, axis=1, keepdims=True)

    def without_distortion(self) -> Camera:
        return Camera(self.K, np.zeros(5))


@dataclass(frozen=True)
class StereoRig:
    """The calibrated IR pair: ``p_right = R @ p_left + t`` [m]; the left imager is the master."""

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

    @property
    def left(self) -> Camera:
        return Camera(self.K_left, self.dist_left)

    @property
    def right(self) -> Camera:
        return Camera(self.K_right, self.dist_right)

    def camera(self, side: str) -> Camera:
        """The ``"left"`` or ``"right"`` imager."""
        return self.left if side == "left" else self.right

    def pose_in_left(self, side: str) -> tuple[np.ndarray, np.ndarray]:
        """(R_left_cam, centre in the left frame) of the ``side`` imager: its axes as columns
        and its optical centre, in the left (master) optical frame."""
        if side == "left":
            return np.eye(3), np.zeros(3)
        R_l_r = self.R.T
        return R_l_r, -R_l_r @ self.t

    @property
    def T_right_left(self) -> np.ndarray:
        """4x4 from the left optical frame into the right one."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.R, self.t
        return T

    def project(self, p_left: np.ndarray, side: str = "left") -> np.ndarray:
        """(N, 2) distorted pixels, in the ``side`` image, of (N, 3) left-frame points."""
        xyz = np.asarray(p_left, np.float64).reshape(-1, 3)
        if side == "left":
            R, t, cam = np.eye(3), np.zeros(3), self.left
        else:
            R, t, cam = self.R, self.t, self.right
        uv, _ = cv2.projectPoints(xyz, cv2.Rodrigues(R)[0], t, cam.K, cam.dist)
        return uv.reshape(-1, 2)

    def rays_in_left(self, uv: np.ndarray, side: str) -> tuple[np.ndarray, np.ndarray]:
        """Origins (N, 3) and unit directions (N, 3), in the LEFT frame, of ``side``'s pixels."""
        R, c = self.pose_in_left(side)
        d = self.camera(side).rays(uv) @ R.T
        return np.broadcast_to(c, d.shape).copy(), d

    def without_distortion(self) -> StereoRig:
        """The same rig for undistorted pixels."""
        return StereoRig(self.K_left, np.zeros(5), self.K_right, np.zeros(5), self.R, self.t,
                         self.size)
