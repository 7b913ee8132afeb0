"""Visiting a planned view: move there, settle, read the state and capture a stereo pair."""

from __future__ import annotations

import numpy as np

from peghole_cli.control.motion import move_joints
from peghole_cli.control.realtime import no_gc_pauses
from peghole_cli.interfaces import JointVelocities, Robot, RobotState, StereoCamera, StereoFrame


def hold(robot: Robot, duration_s: float) -> None:
    """Stay still for ``duration_s`` (time passes only inside a control loop)."""
    if duration_s <= 0.0:
        return
    t = {"s": 0.0}
    zero = np.zeros(7)

    def callback(state, period_s: float) -> JointVelocities:
        t["s"] += period_s
        if t["s"] >= duration_s - 1e-9:
            return JointVelocities.finished(zero)
        return JointVelocities(zero)

    with no_gc_pauses():
        robot.control_joint_velocities(callback)


def capture_at(robot: Robot, camera: StereoCamera, q: np.ndarray, *, speed_scale: float,
               settle_s: float) -> tuple[RobotState, StereoFrame]:
    """Move to ``q``, wait ``settle_s`` still, and return the state and the pair captured there."""
    move_joints(robot, q, speed_scale=speed_scale)
    hold(robot, settle_s)
    state = robot.read_once()
    return state, camera.capture()
