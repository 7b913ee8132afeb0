"""Nominal geometry of what the flange carries: Panda hand, peg, camera mount.

These are the NOMINAL values the controller uses (``T_flange_pegtip`` = ``A_p^e`` of eqs. (1)-(2),
``T_flange_camera`` = the nominal camera mount ``A_c^p`` of eq. (4)); a simulated plant may perturb
them (`Perturbation`), and its ground truth reports the true ones.
"""

from __future__ import annotations

import numpy as np

from peghole_cli.config import CameraConfig, PegConfig
from peghole_cli.geometry import pose, rpy_matrix
from peghole_cli.interfaces import CameraIntrinsics, Extrinsics, StereoCalibration

HAND_YAW_RAD = -np.pi / 4
"""The hand frame is turned by -45° about the flange z axis (URDF ``panda_hand_joint``)."""
FINGER_BASE_Z_M = 0.0584
FINGER_LENGTH_M = 0.0538
FINGER_END_Z_M = FINGER_BASE_Z_M + FINGER_LENGTH_M
"""Distance flange → finger ends along the flange z axis [m] (pybullet_data finger mesh)."""


def finger_half_opening_m(peg: PegConfig) -> float:
    """The fingers close on the peg: each inner face at the peg radius from the axis."""
    return 0.5 * peg.diameter_m


def peg_top_z_m(peg: PegConfig) -> float:
    """Flange-z of the peg's top face (the held part starts there) [m]."""
    return FINGER_END_Z_M - peg.grasp_depth_m


def nominal_T_flange_pegtip(peg: PegConfig) -> np.ndarray:
    """Σp in the flange frame: origin at the centre of the tip face, z = a_p along flange z.

    The peg axis is the flange z axis; its cylindrical part δ sticks out of the finger ends.
    The x axis is the hand's x axis (perpendicular to the finger motion).
    """
    R = rpy_matrix((0.0, 0.0, HAND_YAW_RAD))
    return pose(R, np.array([0.0, 0.0, FINGER_END_Z_M + peg.length_m]))


def nominal_T_flange_camera(camera: CameraConfig) -> np.ndarray:
    """Left IR imager's optical frame (OpenCV: x right, y down, z forward) in the flange frame."""
    R = rpy_matrix(np.deg2rad(camera.mount_rpy_deg))
    return pose(R, np.array(camera.mount_xyz_m, dtype=float))


def T_left_right(camera: CameraConfig) -> np.ndarray:
    """Right imager's optical frame in the left one: ``baseline_m`` along the left x axis."""
    return pose(np.eye(3), np.array([camera.baseline_m, 0.0, 0.0]))


def nominal_calibration(camera: CameraConfig) -> StereoCalibration:
    """The device (factory) calibration a simulated or emulated D435 reports: pinhole, no
    distortion, principal point at the image centre (OpenCV pixel centres), the nominal baseline."""
    intr = CameraIntrinsics(camera.width_px, camera.height_px, camera.fx_px, camera.fy_px,
                            (camera.width_px - 1) / 2.0, (camera.height_px - 1) / 2.0)
    T_right_left = np.linalg.inv(T_left_right(camera))
    return StereoCalibration(intr, intr, Extrinsics(T_right_left[:3, :3], T_right_left[:3, 3]))
