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


def finger_angle(y_p: np.ndarray, a_p: np.ndarray, d: np.ndarray) -> float:
    """Signed angle [rad] about the peg axis a_p from the target finger direction d to y_p.

    ``d(angle)/dt = a_p . w`` (a rotation about a_p turns y_p by the same angle), so the angle
    task's Jacobian is `finger_angle_jacobian`.  Tertiary task (beyond the paper): the gripper's
    finger direction y_p turned perpendicular to the hole frame's x axis x_h (the surface's curved
    direction, when the localisation provides it), so that the fingers land along the straight
    direction.  Unlike ``sigma3 = y_p . x_h``, whose gradient always leads to the NEAREST of its
    two zeros, the angle reaches the chosen one of the two directions ±d, half a turn apart
    (see `choose_finger_direction`).
    """
    return float(np.arctan2(np.cross(d, y_p) @ a_p, d @ y_p))


def finger_angle_jacobian(a_p: np.ndarray, J_O: np.ndarray) -> np.ndarray:
    """``J3 = a_p^T J_O``, (1, n): the rate of `finger_angle`."""
    return (a_p @ J_O)[None, :]


def choose_finger_direction(y_p: np.ndarray, a_p: np.ndarray, x_h: np.ndarray, q_last: float,
                            axis_sign: float, q_lo: float, q_hi: float,
                            prefer: float = 0.0) -> tuple[np.ndarray, float] | None:
    """Which of the two finger directions ±(a_p × x_h) to turn to, within the last joint's range.

    Both put the fingers perpendicular to x_h (the gripper is symmetric, so they are equivalent);
    turning to one needs the last joint to move by ``-axis_sign * angle`` (the last joint turns
    the flange about a_p, ``axis_sign`` = sign of a_p along that joint's axis).  Picks the smaller
    turn whose end stays inside [q_lo, q_hi]; ``prefer`` (+1/-1, the sign chosen before) keeps the
    choice unless it has become infeasible, so it never flips back and forth.  None when a_p is
    (nearly) parallel to x_h.  Returns (d, its sign).
    """
    c = np.cross(a_p, x_h)
    n = np.linalg.norm(c)
    if n < 1e-6:
        return None
    c = c / n
    options = []
    for sign in (1.0, -1.0):
        d = sign * c
        angle = finger_angle(y_p, a_p, d)
        feasible = q_lo <= q_last - axis_sign * angle <= q_hi
        options.append((not feasible, sign != prefer, abs(angle), sign, d))
    options.sort(key=lambda o: o[:3])
    return options[0][4], options[0][3]


def tertiary_velocity(J1: np.ndarray, J_P: np.ndarray, sigma3: float, J3: np.ndarray,
                      k3: float) -> np.ndarray:
    """``(I - J12^+ J12) J3^+ (-k3 sigma3)``: the finger task in the null space of both tasks of
    eq. (8) (J12 = [J1; J2]), so that it never disturbs the alignment or the tip position."""
    n = J1.shape[1]
    J12 = np.vstack([J1, J_P])
    N12 = np.eye(n) - np.linalg.pinv(J12, rcond=1e-6) @ J12
    JN = J3 @ N12
    return N12 @ damped_pinv(JN, ALIGN_DAMPING, ALIGN_DAMPING)[:, 0] * (-k3 * sigma3)
