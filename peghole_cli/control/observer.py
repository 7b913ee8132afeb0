"""Generalized-momentum observer of the contact torques and the wrench at the peg tip
(paper §III-D, eqs. (9)-(12); De Luca & Mattone 2005).

Which torque is ``tau`` in eq. (10)?  The Panda's joint torque sensors sit on the LINK side of each
gear, so the measured ``tau_J`` is the torque the drive actually transmits to the link: motor
torque minus the motor/gear friction.  The link dynamics are therefore

    M(q) ddq + C(q, dq) dq + g(q) = tau_J + tau_e,

i.e. eq. (3) with ``tau - F dq`` replaced by ``tau_J``.  The observer is fed ``tau = tau_J`` and no
friction term (``friction=None``), and then ``d tau_e_hat/dt = K_o (tau_e - tau_e_hat)`` (eq. (11))
holds without any friction model at all, which is why torque-sensed robots are used this way.  A
backend that reported MOTOR torques instead would need ``friction=model.friction`` (the ``-F dq``
term of eq. (10)).  The MuJoCo backend reports ``tau_J`` as the link-side sensor does (actuator
torque minus joint friction), so the default is right for it and for the real Panda.

Eq. (10) as printed has ``+`` before the integral; the momentum balance
``d nu/dt = tau + tau_e + C^T dq - g`` (from ``dM/dt = C + C^T``) needs ``-``, which is what is
implemented.  ``C^T dq`` needs the Coriolis MATRIX (libfranka's ``coriolis()`` is ``C dq``, not
usable here); `PandaModel.coriolis_matrix` gives it.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from peghole_cli.control import _kernels as K

WRENCH_DAMPING = 1e-3


def generalized_momentum(M: np.ndarray, dq: np.ndarray) -> np.ndarray:
    """Eq. (9): ``nu = M(q) dq``."""
    return M @ dq


def wrench_estimate(J: np.ndarray, tau_e_hat: np.ndarray, damping: float = WRENCH_DAMPING) -> np.ndarray:
    """Eq. (12): ``h_hat = J^{+T}(q) tau_e_hat``, the wrench [f; mu] on the peg tip, base frame.

    ``J`` is the 6x7 peg-tip Jacobian [linear; angular]; the moment is about O_p.
    """
    return K.pinv_transpose_apply(np.ascontiguousarray(J), np.asarray(tau_e_hat, dtype=float),
                                  damping * damping)


class MomentumObserver:
    """Eq. (10) in discrete time (period ``dt``), starting at rest-or-not at ``reset``.

    Each period: ``I += dt (beta + tau_e_hat_prev)`` with ``beta = tau + C^T dq - g (- F dq)``,
    then ``tau_e_hat = K_o (nu - nu(t0) - I)``.  For ``K_o dt << 1`` this is eq. (11) sampled:
    a first-order lag of time constant ``1/K_o`` per joint.

    Args:
      K_o: (7,) diagonal observer gains [1/s] (Table I: 10, 10, 10, 10, 15, 15, 15).
      friction: optional ``dq -> tau_f``; only for backends whose torque is the motor torque.
    """

    def __init__(self, K_o: np.ndarray, friction: Callable[[np.ndarray], np.ndarray] | None = None):
        self.K_o = np.asarray(K_o, dtype=float).copy()
        if self.K_o.shape != (7,) or np.any(self.K_o <= 0.0):
            raise ValueError("K_o must be 7 positive gains")
        self.friction = friction
        self.nu0 = np.zeros(7)
        self.integral = np.zeros(7)
        self.tau_e_hat = np.zeros(7)
        self.started = False

    def reset(self, M: np.ndarray, dq: np.ndarray) -> None:
        """Start at t0: remember nu(t0) (so dq(t0) need not be zero) and clear the estimate."""
        self.nu0 = generalized_momentum(M, dq)
        self.integral[:] = 0.0
        self.tau_e_hat[:] = 0.0
        self.started = True

    def update(self, tau: np.ndarray, M: np.ndarray, C: np.ndarray, g: np.ndarray,
               dq: np.ndarray, dt_s: float) -> np.ndarray:
        """One period of eq. (10); returns tau_e_hat (7,). The first call only resets."""
        if not self.started:
            self.reset(M, dq)
            return self.tau_e_hat
        if self.friction is not None:
            tau = tau - self.friction(dq)
        self.tau_e_hat = K.observer_step(self.K_o, M, C, g, np.asarray(dq, dtype=float),
                                         np.asarray(tau, dtype=float), self.nu0, self.integral,
                                         self.tau_e_hat, float(dt_s))
        return self.tau_e_hat
