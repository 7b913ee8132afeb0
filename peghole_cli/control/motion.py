"""The shared motion layer: smooth joint-space moves executed through the 1 kHz velocity loop.

Every set-up move of the pipeline (calibration views, scan viewpoints, moving to P1 again after a
resume) goes through here::

    from peghole_cli.control.motion import move_joints, move_cartesian
    res = move_joints(robot, q_goal)                       # duration from the libfranka limits
    res = move_cartesian(robot, model, T_base_goal, T_flange_frame=T_flange_camera)

A move is a rest-to-rest joint-space quintic q_d(t) followed with
``dq_cmd = dq_d + K (q_d - q)`` (a small feedback that removes the velocity loop's drift), passed
through `RateLimiter` so that the commanded signal always respects the libfranka 0.9.2 velocity,
acceleration and jerk limits, and ended by ramping the command to exactly zero before returning
``motion_finished``, as the real robot requires.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole_cli.control.limits import RateLimiter
from peghole_cli.control.realtime import no_gc_pauses
from peghole_cli.control.trajectory import Quintic, quintic_min_duration
from peghole_cli.interfaces import JointVelocities, Robot, RobotState
from peghole_cli.limits import JointLimits, panda_limits


class MotionError(RuntimeError):
    """A move could not be planned (e.g. no inverse-kinematics solution)."""


@dataclass(frozen=True)
class MotionResult:
    """Outcome of a move.

    Attributes:
      state: the final robot state.
      duration_s: robot time the move took (trajectory + settling + ramp-down).
      position_error_rad: max |q_goal - q| at the end.
      n_periods: control periods run.
    """

    state: RobotState
    duration_s: float
    position_error_rad: float
    n_periods: int


def joint_move_duration(q_start: np.ndarray, q_goal: np.ndarray, *, speed_scale: float = 0.5,
                        limits: JointLimits | None = None, min_duration_s: float = 0.2) -> float:
    """Duration of a quintic q_start → q_goal whose peaks stay within ``speed_scale`` x the
    limits."""
    if not 0.0 < speed_scale <= 1.0:
        raise ValueError(f"speed_scale must be in (0, 1], got {speed_scale}")
    lim = limits or panda_limits()
    delta = np.asarray(q_goal, dtype=float) - np.asarray(q_start, dtype=float)
    T = quintic_min_duration(delta, speed_scale * lim.velocity_rad_s,
                             speed_scale * lim.acceleration_rad_s2, speed_scale * lim.jerk_rad_s3)
    return max(min_duration_s, T)


class SoftStop:
    """Ramps a rate-limited command to exactly zero; ``done`` once it is there."""

    def __init__(self, limiter: RateLimiter):
        self.limiter = limiter
        self._zero = np.zeros(7)

    def __call__(self) -> JointVelocities:
        dq = self.limiter(self._zero)
        if not np.any(dq):
            return JointVelocities.finished(self._zero.copy())
        return JointVelocities(dq)


class JointTrajectoryFollower:
    """The control callback of `move_joints` (usable directly with ``control_joint_velocities``).

    Args:
      q_goal: (7,) target joint positions [rad].
      duration_s: quintic duration, or None for `joint_move_duration` from the first state.
      gain_per_s: tracking feedback K [1/s].
      tol_rad: the move ends once every joint is within this of the goal after the trajectory.
      settle_timeout_s: at most this long after the trajectory, then the move ends regardless.
    """

    def __init__(self, q_goal: np.ndarray, duration_s: float | None = None, *,
                 speed_scale: float = 0.5, gain_per_s: float = 10.0, tol_rad: float = 1e-3,
                 settle_timeout_s: float = 1.0, limits: JointLimits | None = None):
        self.q_goal = np.asarray(q_goal, dtype=float).copy()
        self.duration_s = duration_s
        self.speed_scale = speed_scale
        self.gain = gain_per_s
        self.tol = tol_rad
        self.settle_timeout_s = settle_timeout_s
        self.limiter = RateLimiter(limits)
        self.stopper = SoftStop(self.limiter)
        self.traj: Quintic | None = None
        self.t = 0.0
        self.n = 0
        self.stopping = False

    def __call__(self, state: RobotState, period_s: float) -> JointVelocities:
        self.n += 1
        if self.traj is None:
            T = self.duration_s or joint_move_duration(state.q, self.q_goal,
                                                       speed_scale=self.speed_scale,
                                                       limits=self.limiter.limits)
            self.traj = Quintic(state.q, self.q_goal, T)
            self.limiter.reset(state.dq_d)
        else:
            self.limiter.resync(state.dq_d, period_s)  # after a late or lost period
        self.t += period_s
        if self.stopping:
            return self.stopper()
        q_d, dq_d, _ = self.traj.evaluate(self.t)
        T = self.traj.duration_s
        if self.t >= T:
            err = np.abs(self.q_goal - state.q).max()
            if err < self.tol or self.t >= T + self.settle_timeout_s:
                self.stopping = True
                return self.stopper()
        return JointVelocities(self.limiter(dq_d + self.gain * (q_d - state.q)))


def move_joints(robot: Robot, q_goal: np.ndarray, duration_s: float | None = None, *,
                speed_scale: float = 0.5, gain_per_s: float = 10.0, tol_rad: float = 1e-3,
                settle_timeout_s: float = 1.0, limits: JointLimits | None = None) -> MotionResult:
    """Move to ``q_goal`` along a joint-space quintic (duration from the limits if None)."""
    q_goal = np.asarray(q_goal, dtype=float)
    if q_goal.shape != (7,) or not np.all(np.isfinite(q_goal)):
        raise MotionError(f"q_goal must be 7 finite joint positions, got {q_goal!r}")
    follower = JointTrajectoryFollower(q_goal, duration_s, speed_scale=speed_scale,
                                       gain_per_s=gain_per_s, tol_rad=tol_rad,
                                       settle_timeout_s=settle_timeout_s, limits=limits)
    with no_gc_pauses():
        final = robot.control_joint_velocities(follower)
    return MotionResult(final, follower.t, float(np.abs(q_goal - final.q).max()), follower.n)


def move_cartesian(robot: Robot, model, T_base_goal: np.ndarray,
                   T_flange_frame: np.ndarray | None = None, duration_s: float | None = None, *,
                   q_seed: np.ndarray | None = None, **kwargs) -> MotionResult:
    """Put a flange-attached frame at ``T_base_goal``: IK (`control.ik`), then `move_joints`.

    The path is straight in joint space, not in Cartesian space; use it for free-space moves.
    Raises `MotionError` when the IK does not converge.
    """
    from peghole_cli.control.ik import ik

    q0 = robot.read_once().q if q_seed is None else np.asarray(q_seed, dtype=float)
    sol = ik(model, np.asarray(T_base_goal, dtype=float), q0, T_flange_frame)
    if not sol.converged:
        raise MotionError("no IK solution for the goal pose (residual "
                          f"{sol.position_error_m * 1e3:.2f} mm,"
                          f" {np.rad2deg(sol.rotation_error_rad):.2f} deg)")
    return move_joints(robot, sol.q, duration_s, **kwargs)
