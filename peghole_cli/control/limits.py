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


def rate_limits(limits: JointLimits | None = None, margin: float = MARGIN, *,
                ride_through: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(jerk, acceleration, velocity) limits (7,) each, scaled by ``margin``.

    ``ride_through``: the acceleration also at most ``jerk x 1 ms``.  When a period is missed
    the robot repeats the last command, so the commanded acceleration drops to zero in one
    period: a jerk of ``acceleration / 1 ms``, within the jerk limit only below this bound (the
    Panda's jerk limits are half its acceleration limits per ms)."""
    lim = limits or panda_limits()
    acc = lim.acceleration_rad_s2
    if ride_through:
        acc = np.minimum(acc, lim.jerk_rad_s3 * CONTROL_PERIOD_S)
    return margin * lim.jerk_rad_s3, margin * acc, margin * lim.velocity_rad_s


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
        self.dq_prev = self.dq_last.copy()
        self.ddq_last = np.zeros(7)

    def resync(self, dq_d: np.ndarray, period_s: float) -> int:
        """Back in step with the robot after a late or lost period (`_kernels.limiter_resync`:
        0 in step, 1 late, 2 lost), from the state's ``dq_d`` and the callback's period."""
        return int(K.limiter_resync(np.asarray(dq_d, dtype=float), float(period_s), self.dt_s,
                                    self.dq_prev, self.dq_last, self.ddq_last))

    def __call__(self, dq_cmd: np.ndarray) -> np.ndarray:
        self.dq_prev[:] = self.dq_last
        return K.limit_rate_step(np.asarray(dq_cmd, dtype=float), self.dq_last, self.ddq_last,
                                 self.J, self.A, self.V, self.dt_s)
