"""Task-priority closed-loop inverse kinematics of the approach phase (paper §III-C, eqs. (6)-(8)).

Primary task: align the peg axis a_p with the hole axis a_h (a scalar task, eq. (6)); secondary
task: the tip position p_p tracks p_pd(t), projected onto the null space of the primary task's
Jacobian (Null-Space Behavioral control, eq. (8)).  Pseudo-inverses are damped only near
singularities (variable damping), so that away from them eq. (8) is exact.
"""

from __future__ import annotations

import numpy as np

from peghole_cli.control.linalg import damped_pinv, skew

ALIGN_DAMPING = 1e-4
"""Damping of J1^+; J1 vanishes with the alignment error (|J1| ~ sqrt(sigma1)), so it fades in
only once sigma1 is ~1e-8, well below any tolerance of interest."""
POSITION_DAMPING = 0.05
POSITION_THRESHOLD = 0.05
"""Damping of J2^+, faded in below this smallest singular value [m/rad]."""


def alignment_error(a_h: np.ndarray, a_p: np.ndarray) -> float:
    """Eq. (6): ``sigma1 = (a_h - a_p)^T (a_h - a_p)``, 0 when the peg axis is the hole axis."""
    e = a_h - a_p
    return float(e @ e)


def alignment_jacobian(a_h: np.ndarray, a_p: np.ndarray, J_O: np.ndarray) -> np.ndarray:
    """Eq. (7): ``J1 = 2 (a_h - a_p)^T S(a_p) J_O(q)``, (1, n), so that ``d sigma1/dt = J1 dq``.

    ``da_p/dt = w x a_p = -S(a_p) w`` and ``d sigma1/dt = -2 (a_h - a_p)^T da_p/dt``.
    """
    return (2.0 * (a_h - a_p) @ skew(a_p) @ J_O)[None, :]


def task_priority_velocity(sigma1: float, J1: np.ndarray, J_P: np.ndarray, p_d: np.ndarray,
                           dp_d: np.ndarray, p_p: np.ndarray, k: float,
                           K: np.ndarray) -> np.ndarray:
    """Eq. (8): ``dq = J1^+ (-k sigma1) + (I - J1^+ J1) J2^+ (dp_d + K (p_d - p_p))``.

    Args:
      sigma1, J1: primary task value (eq. 6) and Jacobian (eq. 7, shape (1, n)).
      J_P: J2, the positional part of the peg-tip Jacobian (3, n).
      p_d, dp_d: desired tip position and velocity; p_p: current tip position.
      k: scalar gain; K: (3,) diagonal of the position gain.
    """
    n = J1.shape[1]
    J1_pinv = damped_pinv(J1, ALIGN_DAMPING, ALIGN_DAMPING)
    J2_pinv = damped_pinv(J_P, POSITION_DAMPING, POSITION_THRESHOLD)
    N1 = np.eye(n) - J1_pinv @ J1
    return J1_pinv[:, 0] * (-k * sigma1) + N1 @ (J2_pinv @ (dp_d + K * (p_d - p_p)))


def finger_alignment_error(y_p: np.ndarray, x_h: np.ndarray) -> float:
    """Tertiary task (beyond the paper): ``sigma3 = y_p . x_h``, zero when the gripper's finger
    direction y_p is perpendicular to the hole frame's x axis (the surface's curved direction,
    when the localisation provides it), so that the fingers land along the straight direction."""
    return float(y_p @ x_h)


def finger_alignment_jacobian(y_p: np.ndarray, x_h: np.ndarray, J_O: np.ndarray) -> np.ndarray:
    """``J3 = -x_h^T S(y_p) J_O``, (1, n): ``d sigma3/dt = x_h . (w x y_p)``."""
    return (-(x_h @ skew(y_p)) @ J_O)[None, :]


def tertiary_velocity(J1: np.ndarray, J_P: np.ndarray, sigma3: float, J3: np.ndarray,
                      k3: float) -> np.ndarray:
    """``(I - J12^+ J12) J3^+ (-k3 sigma3)``: the finger task in the null space of both tasks of
    eq. (8) (J12 = [J1; J2]), so that it never disturbs the alignment or the tip position."""
    n = J1.shape[1]
    J12 = np.vstack([J1, J_P])
    N12 = np.eye(n) - np.linalg.pinv(J12, rcond=1e-6) @ J12
    JN = J3 @ N12
    return N12 @ damped_pinv(JN, ALIGN_DAMPING, ALIGN_DAMPING)[:, 0] * (-k3 * sigma3)
