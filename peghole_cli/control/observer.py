"""Generalized-momentum observer of the contact torques and the wrench at the peg tip
(paper §III-D, eqs. (9)-(12); De Luca & Mattone 2005).

Which torque is ``tau`` in eq. (10)?  The Panda's joint torque sensors sit on the LINK side of each
gear, so the measured ``tau_J`` is the torque the drive actually transmits to the link: motor
torque minus the motor/gear friction.  The link dynamics are therefore

    M(q) ddq + C(q, dq) dq + g(q) = tau_J + tau_e,

i.e. eq. (3) with ``tau - F dq`` replaced by ``tau_J``.  The observer is fed ``tau = tau_J`` and no
friction term, and then ``d tau_e_hat/dt = K_o (tau_e - tau_e_hat)`` (eq. (11)) holds without
any friction model at all, which is why torque-sensed robots are used this way.  A backend that
reported MOTOR torques instead would need the model's Gaz friction subtracted (the ``-F dq`` term
of eq. (10), ``insert.observer_subtract_friction``).  The MuJoCo backend reports ``tau_J`` as the
link-side sensor does (actuator torque minus joint friction), so the default is right for it and
for the real Panda.

Eq. (10) as printed has ``+`` before the integral; the momentum balance
``d nu/dt = tau + tau_e + C^T dq - g`` (from ``dM/dt = C + C^T``) needs ``-``, which is what is
implemented.  ``C^T dq`` needs the Coriolis MATRIX (libfranka's ``coriolis()`` is ``C dq``, not
usable here); `PandaModel.coriolis_matrix` gives it (and `chain.chain_dynamics` the vector).

The equations are `_kernels.generalized_momentum` (9), `_kernels.observer_step` (10) and
`_kernels.wrench_estimate` (12); `_period.insertion_period` runs them each period, and
`MomentumObserver` is their numpy form for tests and tools.
"""

from __future__ import annotations

import numpy as np

from peghole_cli.control import _kernels as K

WRENCH_DAMPING = 1e-3
"""Damping of ``J^{+T}`` in eq. (12), negligible next to the Jacobian's singular values."""


def generalized_momentum(M: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Eq. (9): ``nu = M(q) dq``."""
    return K.generalized_momentum(np.ascontiguousarray(M, dtype=float), np.asarray(dq, float))


def wrench_estimate(J: np.ndarray, tau_e_hat: np.ndarray,
                    damping: float = WRENCH_DAMPING) -> np.ndarray:
    """Eq. (12): ``h_hat = J^{+T}(q) tau_e_hat``, the wrench [f; mu] on the peg tip, base frame.

    ``J`` is the 6x7 peg-tip Jacobian [linear; angular]; the moment is about O_p.
    """
    return K.wrench_estimate(np.ascontiguousarray(J, dtype=float),
                             np.asarray(tau_e_hat, dtype=float), damping * damping)


class MomentumObserver:
    """Eq. (10) in discrete time (period ``dt``), started at `reset` (rest or not).

    Args:
      K_o: (7,) diagonal observer gains [1/s] (Table I: 10, 10, 10, 10, 15, 15, 15).
    """

    def __init__(self, K_o: np.ndarray):
        self.K_o = validated_gains(K_o)
        self.nu0 = np.zeros(7)
        self.integral = np.zeros(7)
        self.tau_e_hat = np.zeros(7)

    def reset(self, M: np.ndarray, dq: np.ndarray) -> None:
        """Start at t0: remember nu(t0) (so dq(t0) need not be zero) and clear the estimate."""
        self.nu0 = generalized_momentum(M, dq)
        self.integral[:] = 0.0
        self.tau_e_hat[:] = 0.0

    def update(self, tau: np.ndarray, M: np.ndarray, Ctdq: np.ndarray, g: np.ndarray,
               dq: np.ndarray, dt_s: float) -> np.ndarray:
        """One period of eq. (10) given ``C(q, dq)^T dq``; returns tau_e_hat (7,)."""
        self.tau_e_hat = K.observer_step(self.K_o, np.ascontiguousarray(M, dtype=float),
                                         np.asarray(Ctdq, dtype=float), np.asarray(g, float),
                                         np.asarray(dq, dtype=float), np.asarray(tau, float),
                                         self.nu0, self.integral, self.tau_e_hat, float(dt_s))
        return self.tau_e_hat


def validated_gains(K_o) -> np.ndarray:
    """K_o as a (7,) array of positive gains, or ValueError."""
    K_o = np.asarray(K_o, dtype=float).copy()
    if K_o.shape != (7,) or np.any(K_o <= 0.0):
        raise ValueError("K_o must be 7 positive gains")
    return K_o
