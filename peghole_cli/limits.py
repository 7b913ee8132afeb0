"""libfranka 0.9.2 joint motion limits and the check the robot applies: part of the robot contract.

The real Panda aborts a joint-velocity motion whose *commanded* signal exceeds the limits
(velocity, acceleration and jerk obtained by finite differences at 1 kHz) with a reflex such as
``joint_motion_generator_acceleration_discontinuity``.  Every backend runs each command through
`JointLimitChecker`; controllers pass their output through `peghole_cli.control.limits.limit_rate`
(libfranka's ``franka::limitRate``) so that they never trip it.  This module sits beside
`peghole_cli.interfaces` so that backends, scene and control all import it downwards.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from importlib import resources

import numpy as np
import yaml

from peghole_cli.interfaces import CONTROL_PERIOD_S, ControlException


@dataclass(frozen=True)
class JointLimits:
    velocity_rad_s: np.ndarray
    acceleration_rad_s2: np.ndarray
    jerk_rad_s3: np.ndarray
    position_min_rad: np.ndarray | None = None
    position_max_rad: np.ndarray | None = None


@lru_cache(maxsize=1)
def reference_data() -> dict:
    """The identified Panda parameters and libfranka limits (assets/panda_gaz2019.yaml)."""
    text = resources.files("peghole_cli.assets").joinpath("panda_gaz2019.yaml").read_text()
    return yaml.safe_load(text)


def panda_limits() -> JointLimits:
    lim = reference_data()["limits"]
    return JointLimits(
        velocity_rad_s=np.array(lim["joint_velocity_rad_s"], dtype=float),
        acceleration_rad_s2=np.array(lim["joint_acceleration_rad_s2"], dtype=float),
        jerk_rad_s3=np.array(lim["joint_jerk_rad_s3"], dtype=float),
        position_min_rad=np.array(lim["joint_position_min_rad"], dtype=float),
        position_max_rad=np.array(lim["joint_position_max_rad"], dtype=float),
    )


class JointLimitChecker:
    """Raises `ControlException` for a joint-velocity command the Panda would reject.

    Acceleration and jerk are the finite differences of successive commands at 1 kHz, starting
    from the last command of the previous motion (zero at rest), as on the robot.
    """

    def __init__(self, limits: JointLimits | None = None, dt_s: float = CONTROL_PERIOD_S,
                 tolerance: float = 1e-6):
        self.limits = limits or panda_limits()
        self.dt_s = dt_s
        self.tol = 1.0 + tolerance
        self.reset(np.zeros(7))

    def reset(self, dq_last: np.ndarray) -> None:
        self._dq_last = np.asarray(dq_last, dtype=float).copy()
        self._ddq_last = np.zeros(7)

    def check(self, dq_cmd: np.ndarray) -> None:
        dq = np.asarray(dq_cmd, dtype=float)
        if dq.shape != (7,) or not np.all(np.isfinite(dq)):
            raise ControlException(
                "invalid_command", f"joint velocity command must be 7 finite values, got {dq!r}"
            )
        lim = self.limits
        ddq = (dq - self._dq_last) / self.dt_s
        dddq = (ddq - self._ddq_last) / self.dt_s
        for name, value, bound in (
            ("joint_velocity_limits_violation", dq, lim.velocity_rad_s),
            ("joint_motion_generator_acceleration_discontinuity", ddq, lim.acceleration_rad_s2),
            ("joint_motion_generator_jerk_discontinuity", dddq, lim.jerk_rad_s3),
        ):
            over = np.abs(value) > bound * self.tol
            if over.any():
                j = int(np.argmax(np.abs(value) / bound))
                raise ControlException(
                    name, f"joint {j + 1}: |{value[j]:.4g}| exceeds the limit {bound[j]:.4g}"
                )
        self._dq_last = dq.copy()
        self._ddq_last = ddq
