"""Frames and rotations: the one home of the small geometric primitives every layer uses.

Conventions: 4x4 homogeneous transforms ``T_a_b`` map points of frame b into frame a; rotation
matrices have the frame's axes as columns; angles in radians.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def skew(v: np.ndarray) -> np.ndarray:
    """S(v): ``S(v) w = v x w`` (Siciliano et al., pp. 106-107)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def pose(R: np.ndarray, p: np.ndarray) -> np.ndarray:
    """4x4 homogeneous transform from a rotation matrix and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


def rot_x(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rpy_matrix(rpy_rad) -> np.ndarray:
    """URDF roll-pitch-yaw (fixed axes X, Y, Z): R = Rz(yaw) Ry(pitch) Rx(roll)."""
    return Rotation.from_euler("xyz", rpy_rad).as_matrix()


def perpendicular(z: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to the unit vector ``z``, chosen deterministically.

    The base x axis made orthogonal to ``z``; the base y axis instead when ``z`` is within
    about 25 degrees of x (|z_x| >= 0.9), where the projection would be short and ill-conditioned.
    """
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ z) * z
    return x / np.linalg.norm(x)


def frame_from_axis(p: np.ndarray, a: np.ndarray) -> np.ndarray:
    """A 4x4 frame with origin ``p`` and z along ``a``; x = `perpendicular` (z), y = z x x."""
    z = np.asarray(a, dtype=float) / np.linalg.norm(a)
    x = perpendicular(z)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, p
    return T

