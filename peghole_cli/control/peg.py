"""The peg tip frame Σp, rigidly attached to the flange (paper §II, eqs. (1)-(2))."""

from __future__ import annotations

import numpy as np


def peg_tip_position(p_base_flange: np.ndarray, R_base_flange: np.ndarray,
                     p_flange_pegtip: np.ndarray) -> np.ndarray:
    """Eq. (1): ``p_p = p_e + R_e p_p^e``, the tip origin O_p in the base frame."""
    return p_base_flange + R_base_flange @ p_flange_pegtip


def peg_tip_rotation(R_base_flange: np.ndarray, R_flange_pegtip: np.ndarray) -> np.ndarray:
    """Eq. (2): ``R_p = R_e R_p^e``, the orientation of Σp (its z column is a_p)."""
    return R_base_flange @ R_flange_pegtip


def peg_tip_pose(T_base_flange: np.ndarray, T_flange_pegtip: np.ndarray) -> np.ndarray:
    """T_base_pegtip (4x4) from the flange pose (libfranka's ``O_T_EE``) by eqs. (1)-(2)."""
    T = np.eye(4)
    T[:3, :3] = peg_tip_rotation(T_base_flange[:3, :3], T_flange_pegtip[:3, :3])
    T[:3, 3] = peg_tip_position(T_base_flange[:3, 3], T_base_flange[:3, :3], T_flange_pegtip[:3, 3])
    return T


def approach_axis(T_base_pegtip: np.ndarray) -> np.ndarray:
    """a_p: the z axis of Σp in the base frame (pointing out of the peg tip)."""
    return T_base_pegtip[:3, 2].copy()
