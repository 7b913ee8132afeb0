"""Visiting a planned view: move there, settle, read the state and capture a stereo pair.

What a real cell does wrong here is recovered where it can be: a reflex during the move (the
robot brakes in reflex mode) is cleared once and the move redone; a capture that times out,
returns a stale frame (its time stamp not after the last accepted frame's) or has one view
covered (one image has far more of one grey level than the other) is taken again, at most
`MAX_CAPTURES` times.
What cannot be recovered stops the stage with one message that says what to do (`TaskFailed`:
exit 1, the run resumable): a camera that is gone, a fault that persists.
"""

from __future__ import annotations

import sys
import weakref
from collections.abc import Callable

import numpy as np

from peghole_cli.control.motion import move_joints
from peghole_cli.control.realtime import no_gc_pauses
from peghole_cli.errors import TaskFailed
from peghole_cli.interfaces import (
    CameraDisconnected,
    CameraException,
    ControlException,
    JointVelocities,
    Robot,
    RobotState,
    StereoCamera,
    StereoFrame,
)

MAX_CAPTURES = 6
"""Captures tried for one view before the stage stops (a timeout, a stale or covered frame)."""
MAX_MOVES = 2
"""Tries of the move to a view: a reflex on the way is cleared once."""
COVERED_GAP = 0.15
"""A view is covered when the share of its pixels at one grey level exceeds the other view's by
this much (`covered_view`)."""

# The time stamp of the last frame each camera delivered that was accepted.
_last_ns: weakref.WeakKeyDictionary[StereoCamera, int] = weakref.WeakKeyDictionary()


def _warn(message: str) -> None:
    print(f"warning: {message}", file=sys.stderr, flush=True)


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


def covered_view(frame: StereoFrame) -> str:
    """Why one view of ``frame`` looks covered, or "" when neither does.

    Both imagers see the same scene (50 mm apart at a 300 mm stand-off: a strip of about 8 % of
    the width differs), so their grey-level histograms agree; something in front of one lens
    puts a share of that view at one grey level that the other view does not have."""
    n = frame.left.size
    h_left = np.bincount(frame.left.ravel(), minlength=256) / n
    h_right = np.bincount(frame.right.ravel(), minlength=256) / frame.right.size
    gap = h_left - h_right
    level = int(np.argmax(np.abs(gap)))
    if abs(gap[level]) <= COVERED_GAP:
        return ""
    side, other = ("left", h_right) if gap[level] > 0 else ("right", h_left)
    mine = h_left if side == "left" else h_right
    return (f"the {side} view is covered ({mine[level]:.0%} of it at grey level {level}, the "
            f"other view {other[level]:.0%})")


def capture_fresh(camera: StereoCamera, warn: Callable[[str], None] = _warn) -> StereoFrame:
    """A stereo pair that arrived, is newer than the last one accepted and has both views clear;
    re-captured up to `MAX_CAPTURES` times.  Raises `TaskFailed` when none is."""
    problems: list[str] = []
    for _ in range(MAX_CAPTURES):
        try:
            frame = camera.capture()
        except CameraDisconnected as exc:
            raise TaskFailed(f"the camera is disconnected ({exc}): reconnect it and resume"
                             ) from None
        except CameraException as exc:
            problems.append(f"no frame ({exc})")
            warn(f"capture: {problems[-1]}; capturing again")
            continue
        last = _last_ns.get(camera)
        if last is not None and frame.time_ns <= last:
            problems.append(f"a stale frame (stamped {frame.time_ns} ns, not after the last "
                            f"frame's {last} ns)")
            warn(f"capture: {problems[-1]}; capturing again")
            continue
        cover = covered_view(frame)
        if cover:
            problems.append(cover)
            warn(f"capture: {cover}; capturing again")
            continue
        _last_ns[camera] = int(frame.time_ns)
        return frame
    raise TaskFailed(f"no usable stereo pair in {MAX_CAPTURES} captures: {'; '.join(problems)}. "
                     "Check the camera and its view, then resume")


def _move_and_settle(robot: Robot, q: np.ndarray, speed_scale: float, settle_s: float,
                     warn: Callable[[str], None]) -> None:
    for attempt in range(1, MAX_MOVES + 1):
        try:
            move_joints(robot, q, speed_scale=speed_scale)
            hold(robot, settle_s)
            return
        except ControlException as exc:
            if attempt == MAX_MOVES:
                raise
            warn(f"the move to a view stopped ({exc.reason}: {exc.message}); recovering the "
                 "robot and moving again")
            robot.automatic_error_recovery()


def capture_at(robot: Robot, camera: StereoCamera, q: np.ndarray, *, speed_scale: float,
               settle_s: float, warn: Callable[[str], None] = _warn
               ) -> tuple[RobotState, StereoFrame]:
    """Move to ``q``, wait ``settle_s`` still, and return the state and the pair captured there."""
    _move_and_settle(robot, q, speed_scale, settle_s, warn)
    state = robot.read_once()
    return state, capture_fresh(camera, warn)
