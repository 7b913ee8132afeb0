"""libfranka's rate limiter (``franka::limitRate``) for joint-velocity commands.

The equation is `_kernels.limit_rate`; this module gives it its limits (the libfranka 0.9.2
limits of `peghole_cli.limits`, scaled by a margin) and a stateful numpy form.  The limits
themselves and the robot's check live in `peghole_cli.limits` (the robot contract).
"""

from __future__ import annotations

import numpy as np

from peghole_cli.control import _kernels as K
from peghole_cli.interfaces import CONTROL_PERIOD_S
from peghole_cli.limits import JointLimits, panda_limits

MARGIN = 0.95
"""Every limit scaled by this: the command stays clear of the robot's own check."""


def rate_limits(limits: JointLimits | None = None,
                margin: float = MARGIN) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(jerk, acceleration, velocity) limits (7,) each, scaled by ``margin``."""
    lim = limits or panda_limits()
    return (margin * lim.jerk_rad_s3, margin * lim.acceleration_rad_s2,
            margin * lim.velocity_rad_s)


def limit_rate(dq_cmd: np.ndarray, dq_last: np.ndarray, ddq_last: np.ndarray,
               limits: JointLimits | None = None, dt_s: float = CONTROL_PERIOD_S,
               margin: float = MARGIN) -> np.ndarray:
    """`_kernels.limit_rate` with the given limits (scaled by ``margin``)."""
    J, A, V = rate_limits(limits, margin)
    return K.limit_rate(np.asarray(dq_cmd, dtype=float), np.asarray(dq_last, dtype=float),
                        np.asarray(ddq_last, dtype=float), J, A, V, float(dt_s))


class RateLimiter:
    """Stateful `limit_rate` for a controller: remembers the last command and acceleration."""

    def __init__(self, limits: JointLimits | None = None, dt_s: float = CONTROL_PERIOD_S,
                 margin: float = MARGIN):
        self.limits = limits or panda_limits()
        self.dt_s = dt_s
        self.J, self.A, self.V = rate_limits(self.limits, margin)
        self.reset(np.zeros(7))

    def reset(self, dq_last: np.ndarray) -> None:
        self.dq_last = np.asarray(dq_last, dtype=float).copy()
        self.ddq_last = np.zeros(7)

    def __call__(self, dq_cmd: np.ndarray) -> np.ndarray:
        return K.limit_rate_step(np.asarray(dq_cmd, dtype=float), self.dq_last, self.ddq_last,
                                 self.J, self.A, self.V, self.dt_s)
