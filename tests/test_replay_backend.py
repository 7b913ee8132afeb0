"""The replay backend serves a recording and catches any change in what the controller does."""

import numpy as np
import pytest

from backends.replay.backend import ReplayBackend, ReplayDivergence
from peghole_cli.config import load_config
from peghole_cli.interfaces import JointVelocities
from peghole_cli.recording.mcap_io import RecordingWriter
from peghole_cli.recording.recorder import RecordingBackend
from tests.test_recorder import FakeBackend


def controller(gain, periods=80):
    """A P controller towards q = 0.01 that finishes after ``periods`` periods."""
    def cb(state, period):
        dq = gain * (0.01 - state.q) * 1e-2
        k = state.time_ns // 1_000_000
        return JointVelocities(dq, motion_finished=k >= periods)

    return cb


def session(backend, gain):
    backend.robot.read_once()
    backend.camera.device_calibration()
    first = backend.camera.capture()
    final = backend.robot.control_joint_velocities(controller(gain))
    second = backend.camera.capture()
    return first, final, second


@pytest.fixture
def recording(tmp_path):
    path = tmp_path / "rec.mcap"
    with RecordingWriter(path) as w:
        live = session(RecordingBackend(FakeBackend(), w), gain=1.0)
    return path, live


def replay_backend(path, atol=0.0):
    return ReplayBackend(load_config(None, ["backend.kind=replay", f"backend.recording={path}",
                                            f"backend.atol={atol}"]))


def test_identical_run_replays_bit_exactly(recording):
    path, live = recording
    b = replay_backend(path)
    first, final, second = session(b, gain=1.0)
    assert np.array_equal(first.left, live[0].left) and np.array_equal(second.right, live[2].right)
    assert np.array_equal(final.q, live[1].q) and final.time_ns == live[1].time_ns
    assert b.robot.commands_checked == 81
    assert b.remaining() == []


def test_changed_gain_is_reported_with_time_and_values(recording):
    path, _ = recording
    b = replay_backend(path)
    with pytest.raises(ReplayDivergence) as exc:
        session(b, gain=1.0001)
    d = exc.value
    assert d.topic == "/robot/control"
    assert d.time_ns == 0  # the very first command already differs
    assert not np.array_equal(d.recorded, d.replayed)
    assert "recorded:" in str(d) and "replayed:" in str(d)


def test_tolerance_accepts_tiny_differences(recording):
    path, _ = recording
    session(replay_backend(path, atol=1e-6), gain=1.0 + 1e-9)


def test_different_call_order_is_a_divergence(recording):
    path, _ = recording
    b = replay_backend(path)
    b.robot.read_once()
    with pytest.raises(ReplayDivergence, match="camera.left.image.*control_joint_velocities"):
        b.robot.control_joint_velocities(controller(1.0))  # recorded: a capture comes first


def test_doing_more_than_recorded_is_a_divergence(recording):
    path, _ = recording
    b = replay_backend(path)
    session(b, gain=1.0)
    with pytest.raises(ReplayDivergence, match="more than was recorded"):
        b.camera.capture()


def test_motions_longer_than_a_block_replay_and_diverge_in_the_right_period(tmp_path):
    path = tmp_path / "long.mcap"
    with RecordingWriter(path) as w:
        RecordingBackend(FakeBackend(), w).robot.control_joint_velocities(controller(1.0, 2500))
    b = replay_backend(path)
    b.robot.control_joint_velocities(controller(1.0, 2500))
    assert b.robot.commands_checked == 2501 and b.remaining() == []

    def late_change(state, period):  # the same controller, but a gain change at t = 1.7 s
        k = state.time_ns // 1_000_000
        return controller(1.0 if k < 1700 else 1.5, 2500)(state, period)

    with pytest.raises(ReplayDivergence) as exc:
        replay_backend(path).robot.control_joint_velocities(late_change)
    assert exc.value.time_ns == 1_700_000_000
