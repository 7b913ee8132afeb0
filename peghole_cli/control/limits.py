"""libfranka's rate limiter (``franka::limitRate``) for joint-velocity commands.

The limits themselves and the robot's check live in `peghole_cli.limits` (the robot contract).
"""

from __future__ import annotations

import numpy as np

from peghole_cli.interfaces import CONTROL_PERIOD_S
from peghole_cli.limits import JointLimits, panda_limits


def limit_rate(dq_cmd: np.ndarray, dq_last: np.ndarray, ddq_last: np.ndarray,
               limits: JointLimits | None = None, dt_s: float = CONTROL_PERIOD_S,
               margin: float = 0.95) -> np.ndarray:
    """Clamp a joint-velocity command to the jerk, acceleration and velocity limits.

    The scheme of ``franka::limitRate`` for joint velocities: the jerk is clamped, then the
    acceleration to a velocity-dependent safe bound ``min(J/A (v_max - v), A)`` so that the
    velocity approaches its limit without an acceleration step.  ``margin`` scales all limits.
    """
    lim = limits or panda_limits()
    dq_cmd = np.asarray(dq_cmd, dtype=float)
    J = margin * lim.jerk_rad_s3
    A = margin * lim.acceleration_rad_s2
    V = margin * lim.velocity_rad_s
    jerk = ((dq_cmd - dq_last) / dt_s - ddq_last) / dt_s
    acc = ddq_last + np.clip(jerk, -J, J) * dt_s
    safe_max = np.minimum(J / A * (V - dq_last), A)
    safe_min = np.maximum(J / A * (-V - dq_last), -A)
    acc = np.minimum(np.maximum(acc, safe_min), safe_max)
    return dq_last + acc * dt_s


class RateLimiter:
    """Stateful `limit_rate` for a controller: remembers the last command and acceleration."""

    def __init__(self, limits: JointLimits | None = None, dt_s: float = CONTROL_PERIOD_S):
        self.limits = limits or panda_limits()
        self.dt_s = dt_s
        self.reset(np.zeros(7))

    def reset(self, dq_last: np.ndarray) -> None:
        self.dq_last = np.asarray(dq_last, dtype=float).copy()
        self.ddq_last = np.zeros(7)

    def __call__(self, dq_cmd: np.ndarray) -> np.ndarray:
        dq = limit_rate(dq_cmd, self.dq_last, self.ddq_last, self.limits, self.dt_s)
        self.ddq_last = (dq - self.dq_last) / self.dt_s
        self.dq_last = dq
        return dq
