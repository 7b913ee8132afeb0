"""The recording wrapper writes every state, command and frame that crosses a backend."""

import numpy as np
import pytest

from peghole_cli.interfaces import (
    BackendBase,
    CameraIntrinsics,
    ControlException,
    Extrinsics,
    JointVelocities,
    RobotState,
    StereoCalibration,
    StereoFrame,
)
from peghole_cli.limits import JointLimitChecker
from peghole_cli.recording import codec
from peghole_cli.recording.mcap_io import RecordingWriter, iter_messages
from peghole_cli.recording.recorder import RecordingBackend


class KinematicRobot:
    """Integrates commanded velocities exactly; enough to exercise the wrapper."""

    def __init__(self):
        self.t = 0
        self.q = np.zeros(7)
        self.dq = np.zeros(7)
        self.check = JointLimitChecker()

    def _state(self):
        return RobotState(self.t, self.q.copy(), self.dq.copy(), np.zeros(7), self.dq.copy(),
                          np.eye(4))

    def read_once(self):
        return self._state()

    def control_joint_velocities(self, callback):
        period = 0.0
        self.check.reset(self.dq)
        while True:
            cmd = callback(self._state(), period)
            self.check.check(cmd.dq)
            self.dq = cmd.dq.copy()
            self.q += self.dq * 1e-3
            self.t += 1_000_000
            period = 1e-3
            if cmd.motion_finished:
                return self._state()

    def stop(self):
        pass

    def automatic_error_recovery(self):
        pass


class Camera:
    def __init__(self, robot):
        self.robot = robot

    def device_calibration(self):
        c = CameraIntrinsics(16, 8, 10.0, 10.0, 8.0, 4.0)
        return StereoCalibration(c, c, Extrinsics(np.eye(3), np.array([-0.05, 0, 0])))

    def capture(self):
        img = np.full((8, 16), self.robot.t // 1_000_000 % 256, dtype=np.uint8)
        return StereoFrame(img, img[::-1].copy(), self.robot.t)


class FakeBackend(BackendBase):
    name = "fake"

    def __init__(self):
        self._robot = KinematicRobot()
        self._camera = Camera(self._robot)

    @property
    def robot(self):
        return self._robot

    @property
    def camera(self):
        return self._camera


def ramp(n):
    def cb(state, period):
        k = state.time_ns // 1_000_000
        dq = np.full(7, 1e-4 * min(k, n - k))
        return JointVelocities(dq, motion_finished=k >= n)

    return cb


def test_every_period_and_frame_is_recorded(tmp_path):
    path = tmp_path / "rec.mcap"
    with RecordingWriter(path) as w:
        b = RecordingBackend(FakeBackend(), w)
        b.camera.device_calibration()
        b.robot.read_once()
        b.robot.control_joint_velocities(ramp(50))
        frame = b.camera.capture()
    msgs = list(iter_messages(path))
    states = [codec.decode_state(m.json()) for m in msgs if m.topic == "/robot/state"]
    periods = [p for m in msgs if m.topic == "/robot/control" for p in m.control_block()]
    assert [m.json()["source"] for m in msgs if m.topic == "/robot/state"] == ["read_once", "final"]
    assert len(periods) == 51
    assert [s.time_ns for s, _ in periods] == [k * 1_000_000 for k in range(51)]
    assert periods[-1][1].motion_finished and not any(c.motion_finished for _, c in periods[:-1])
    assert states[-1].time_ns == 51 * 1_000_000
    left = [m for m in msgs if m.topic == "/camera/left/image"]
    assert len(left) == 1 and left[0].log_time_ns == frame.time_ns
    assert np.array_equal(codec.decode_image(left[0].json()), frame.left)
    events = [m.json()["event"] for m in msgs if m.topic == "/robot/event"]
    assert events == ["motion_start", "motion_end"]


def test_control_exception_is_recorded_and_reraised(tmp_path):
    path = tmp_path / "rec.mcap"

    def jump(state, period):
        return JointVelocities(np.full(7, 1.0))

    with RecordingWriter(path) as w:
        b = RecordingBackend(FakeBackend(), w)
        with pytest.raises(ControlException):
            b.robot.control_joint_velocities(jump)
    ev = [m.json() for m in iter_messages(path) if m.topic == "/robot/event"]
    assert ev[-1]["event"] == "control_exception"
    assert "discontinuity" in ev[-1]["reason"]
