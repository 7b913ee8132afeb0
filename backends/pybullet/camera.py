"""The simulated D435 IR pair rendered by pybullet's TinyRenderer (CPU, no OpenGL context).

Images are 8-bit grey (Y8), as in the MuJoCo backend: luminance of the RGB render times the
exposure, plus seeded Gaussian noise.  The projection matrix is built from fx, fy and the
principal point of the device calibration (OpenCV pixel centres), so that a point projects to the
same pixel as ``K`` says.  The device reports the NOMINAL calibration; the true mount (the scene's
``T_flange_camera``) may differ (Perturbation).
"""

from __future__ import annotations

import numpy as np
import pybullet as p

from peghole_cli.config import CameraConfig
from peghole_cli.interfaces import CameraIntrinsics, StereoCalibration, StereoFrame
from peghole_cli.scene.sensor import LUMA, to_y8
from peghole_cli.scene.tool import T_left_right, nominal_calibration

R_CV_GL = np.diag([1.0, -1.0, -1.0])
"""OpenCV optical frame (z forward, y down) → OpenGL camera frame (-z forward, y up)."""
Z_NEAR_M, Z_FAR_M = 0.005, 20.0
LIGHT = {"lightDirection": (0.0, 0.0, 1.0), "lightColor": (1.0, 1.0, 1.0),
         "lightAmbientCoeff": 0.55, "lightDiffuseCoeff": 0.40, "lightSpecularCoeff": 0.0,
         "shadow": 0}
"""Room light from above, soft, no shadows (the IR emitter is off), as the MuJoCo scene's."""


def gl_projection(intr: CameraIntrinsics, near: float = Z_NEAR_M, far: float = Z_FAR_M) -> list[float]:
    """OpenGL projection (column-major, as pybullet takes it) of a pinhole in OpenCV pixel
    coordinates (u = fx X/Z + ppx, v = fy Y/Z + ppy, pixel centres at integers).

    TinyRenderer samples pixel (i, j) (j counted from the bottom, the image then flipped) at
    screen point (i, j) of the viewport, not at (i + 0.5, j + 0.5), so u maps to
    x_ndc = 2 u / W - 1 and v to y_ndc = 1 - 2 (v + 1) / H.  Checked against the MuJoCo render
    of the same scene: the images agree to 0.02 px (phase correlation).
    """
    W, H = intr.width, intr.height
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * intr.fx / W
    P[0, 2] = 1.0 - 2.0 * intr.ppx / W
    P[1, 1] = 2.0 * intr.fy / H
    P[1, 2] = 2.0 * (intr.ppy + 1.0) / H - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P.T.ravel().tolist()


def gl_view(T_base_cam: np.ndarray) -> list[float]:
    """View matrix (column-major) of an OpenCV optical frame given in the world (base) frame."""
    T = T_base_cam.copy()
    T[:3, :3] = T[:3, :3] @ R_CV_GL
    return np.linalg.inv(T).T.ravel().tolist()


class PybulletStereoCamera:
    """`peghole_cli.interfaces.StereoCamera` rendering the backend's pybullet client."""

    def __init__(self, client: int, cam: CameraConfig, T_flange_left: np.ndarray, flange_pose,
                 rng: np.random.Generator, clock):
        self.c, self.cfg = client, cam
        self.T_flange_left = T_flange_left
        self.T_flange_right = T_flange_left @ T_left_right(cam)
        self.flange_pose = flange_pose
        self.rng = rng
        self.clock = clock
        self._proj = gl_projection(nominal_calibration(cam).left)

    def device_calibration(self) -> StereoCalibration:
        return nominal_calibration(self.cfg)

    def render_radiance(self, T_base_cam: np.ndarray) -> np.ndarray:
        """Float32 grey image in [0, 255] before exposure and noise."""
        W, H = self.cfg.width_px, self.cfg.height_px
        _, _, rgba, _, _ = p.getCameraImage(W, H, gl_view(T_base_cam), self._proj,
                                            renderer=p.ER_TINY_RENDERER,
                                            flags=p.ER_NO_SEGMENTATION_MASK,
                                            physicsClientId=self.c, **LIGHT)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[:, :, :3]
        return rgb.astype(np.float32) @ LUMA

    def _to_y8(self, radiance: np.ndarray) -> np.ndarray:
        return to_y8(radiance, self.cfg, self.rng)

    def capture(self) -> StereoFrame:
        T_base_flange = self.flange_pose()
        left, right = (self._to_y8(self.render_radiance(T_base_flange @ T))
                       for T in (self.T_flange_left, self.T_flange_right))
        return StereoFrame(left=left, right=right, time_ns=self.clock())

    def close(self) -> None:
        pass
