"""Task-priority closed-loop inverse kinematics of the approach phase (paper §III-C, eqs. (6)-(8)).

Primary task: align the peg axis a_p with the hole axis a_h (a scalar task, eq. (6)); secondary
task: the tip position p_p tracks p_pd(t), projected onto the null space of the primary task's
Jacobian (Null-Space Behavioral control, eq. (8)).  Pseudo-inverses are damped only near
singularities (variable damping), so that away from them eq. (8) is exact.  A tertiary task
(beyond the paper) turns the fingers (`_kernels.finger_task_velocity`).

The equations are `_kernels.alignment_error`, `alignment_jacobian` and
`task_priority_velocity`; `_period.approach_period` runs them, these are their numpy forms.
"""

from __future__ import annotations

import numpy as np

from peghole_cli.control import _kernels as K

ALIGN_DAMPING = 1e-4
"""Damping of J1^+; J1 vanishes with the alignment error (|J1| ~ sqrt(sigma1)), so it fades in
only once sigma1 is ~1e-8, well below any tolerance of interest."""
POSITION_DAMPING = 0.05
POSITION_THRESHOLD = 0.05
"""Damping of J2^+, faded in below this smallest singular value [m/rad]."""


def alignment_error(a_h: np.ndarray, a_p: np.ndarray) -> float:
    """Eq. (6): ``sigma1 = (a_h - a_p)^T (a_h - a_p)``, 0 when the peg axis is the hole axis."""
    return float(K.alignment_error(np.asarray(a_h, dtype=float), np.asarray(a_p, dtype=float)))


def alignment_jacobian(a_h: np.ndarray, a_p: np.ndarray, J_O: np.ndarray) -> np.ndarray:
    """Eq. (7): ``J1 = 2 (a_h - a_p)^T S(a_p) J_O(q)``, (1, n), so that ``d sigma1/dt = J1 dq``."""
    return K.alignment_jacobian(np.asarray(a_h, dtype=float), np.asarray(a_p, dtype=float),
                                np.ascontiguousarray(J_O, dtype=float))[None, :]


def task_priority_velocity(sigma1: float, J1: np.ndarray, J_P: np.ndarray, p_d: np.ndarray,
                           dp_d: np.ndarray, p_p: np.ndarray, k: float,
                           K_p: np.ndarray) -> np.ndarray:
    """Eq. (8): ``dq = J1^+ (-k sigma1) + (I - J1^+ J1) J2^+ (dp_d + K (p_d - p_p))``.

    Args:
      sigma1, J1: primary task value (eq. 6) and Jacobian (eq. 7, shape (1, n)).
      J_P: J2, the positional part of the peg-tip Jacobian (3, n).
      p_d, dp_d: desired tip position and velocity; p_p: current tip position.
      k: scalar gain; K_p: (3,) diagonal of the position gain K.
    """
    f = np.asarray
    return K.task_priority_velocity(float(sigma1), f(J1, dtype=float).ravel(),
                                    np.ascontiguousarray(J_P, dtype=float), f(p_d, dtype=float),
                                    f(dp_d, dtype=float), f(p_p, dtype=float), float(k),
                                    f(K_p, dtype=float), ALIGN_DAMPING, POSITION_DAMPING,
                                    POSITION_THRESHOLD)
