"""The replay backend serves a recording and catches any change in what the controller does."""

import numpy as np
import pytest

from backends.replay.backend import ReplayBackend, ReplayDivergence
from peghole_cli.config import load_config
from peghole_cli.interfaces import JointVelocities
from peghole_cli.recording.mcap_io import RecordingWriter, iter_messages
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


def test_the_first_divergence_stays_the_answer(recording):
    """A cleanup call after a divergence (calibrate's `place_calibration_target(False)`) must
    not replace it: every later call re-raises the first one."""
    path, _ = recording
    b = replay_backend(path)
    b.robot.read_once()
    b.camera.device_calibration()
    b.camera.capture()
    with pytest.raises(ReplayDivergence) as first:
        b.robot.control_joint_velocities(controller(1.0001))
    for later in (b.robot.read_once, b.camera.capture, lambda: b.place_calibration_target(False)):
        with pytest.raises(ReplayDivergence) as again:
            later()
        assert again.value is first.value
    assert b.diverged is first.value and first.value.topic == "/robot/control"


def test_cleanup_keeps_the_block_failure():
    from peghole_cli.errors import cleanup

    def undo():
        raise RuntimeError("second")

    with pytest.raises(ValueError, match="first") as exc:
        with cleanup(undo):
            raise ValueError("first")
    assert "cleanup also failed" in exc.value.__notes__[0]
    done = []
    with cleanup(lambda: done.append(1)):
        pass
    assert done == [1]


def ramp_controller(last_nonzero: float, periods=20):
    """Ramps to zero and finishes on an exact zero, like `SoftStop`; ``last_nonzero`` is the
    command of the period before the zero (what last-bit noise may turn into 0)."""
    def cb(state, period):
        k = state.time_ns // 1_000_000
        if k < periods:
            return JointVelocities(np.full(7, 1e-3))
        if k == periods:
            v = np.zeros(7)
            v[6] = last_nonzero
            return JointVelocities(v, motion_finished=not np.any(v))
        return JointVelocities.finished(np.zeros(7))

    return cb


def ramp_session(backend, last_nonzero):
    return backend.robot.control_joint_velocities(ramp_controller(last_nonzero))


@pytest.fixture
def ramp_recording(tmp_path):
    path = tmp_path / "ramp.mcap"
    with RecordingWriter(path) as w:
        ramp_session(RecordingBackend(FakeBackend(), w), 1e-20)  # recorded: one more period
    return path


def tolerant_backend(path):
    from peghole_cli.recording.compare import Tolerance

    return ReplayBackend(load_config(None, ["backend.kind=replay", f"backend.recording={path}"]),
                         tolerance=Tolerance.tolerant("test"))


def test_a_finish_flag_flipped_at_zero_follows_the_recording(ramp_recording):
    # On another platform the ramp hit exactly zero one period earlier: the recording decides.
    b = tolerant_backend(ramp_recording)
    final = ramp_session(b, 0.0)
    assert b.robot.finish_flips == 1 and b.remaining() == [] and final.time_ns > 0
    assert "followed the recording" in b.tolerance.describe()
    # Bit-exact (the recording's own platform) it is a divergence.
    with pytest.raises(ReplayDivergence, match="command differs"):
        ramp_session(replay_backend(ramp_recording), 0.0)


def test_a_finish_flag_flipped_away_from_zero_is_a_divergence(ramp_recording):
    # A motion that ends while it still commands 1e-4 rad/s is a change of behaviour anywhere.
    with pytest.raises(ReplayDivergence):
        ramp_session(tolerant_backend(ramp_recording), 1e-4)


def test_tolerance_is_relative_and_absolute():
    from peghole_cli.recording.compare import COMMAND_ATOL, Tolerance

    tol = Tolerance.tolerant("test")
    rec = np.array([1.0, 1e-3, 0.0])
    assert tol.commands_match(rec, rec * (1 + 1e-12))[0]
    assert tol.commands_match(rec, rec + COMMAND_ATOL / 2)[0]
    assert not tol.commands_match(rec, rec * (1 + 1e-4))[0]  # a 0.01 % change of a gain
    assert not tol.commands_match(rec, rec + 1e-5)[0]
    assert not Tolerance().commands_match(rec, rec * (1 + 1e-16) + 1e-300)[0]


class TruthBackend(FakeBackend):
    """`FakeBackend` with simulator truth: wrenches that change with robot time (no two alike,
    last bits set, so a lossy encoding or a reordering is seen)."""

    def sim_truth(self):
        return self

    def peg_contact_wrench(self):
        t = self._robot.t * 1e-9
        return np.array([np.sin(t), np.cos(t) / 3, t / 7, 0.0, -t / 11, 1e-300 * t])

    def tool_contact_wrench(self):
        return 2.0 * self.peg_contact_wrench() + np.pi


def truth_session(backend, periods=1500):
    """A motion whose controller reads the truth each period (as the insert stage's probe)."""
    truth = backend.sim_truth()
    seen = []

    def cb(state, period):
        seen.append((truth.peg_contact_wrench(), truth.tool_contact_wrench()))
        return controller(1.0, periods)(state, period)

    backend.robot.control_joint_velocities(cb)
    seen.append((truth.peg_contact_wrench(), None))  # after the motion (a metric at the end)
    return seen


def test_simulator_truth_is_recorded_and_served_bit_exactly_in_order(tmp_path):
    path = tmp_path / "truth.mcap"
    with RecordingWriter(path) as w:
        rb = RecordingBackend(TruthBackend(), w)
        live = truth_session(rb)
        rb.close()
    msgs = [m for m in iter_messages(path) if m.topic == "/ground_truth/contact"]
    assert len(msgs) == 3  # the marker, the motion's values, the value after it (at close)
    b = replay_backend(path)
    replayed = truth_session(b)
    assert len(replayed) == len(live) == 1502
    for (p0, t0), (p1, t1) in zip(live, replayed, strict=True):
        assert np.array_equal(p0, p1) and (t0 is None or np.array_equal(t0, t1))
    assert b.remaining() == []
    with pytest.raises(ReplayDivergence, match="more simulator truth than was recorded"):
        b.sim_truth().tool_contact_wrench()  # the recording has one tool wrench less


def test_truth_left_unasked_is_reported_as_remaining(tmp_path):
    path = tmp_path / "truth.mcap"
    with RecordingWriter(path) as w:
        rb = RecordingBackend(TruthBackend(), w)
        truth_session(rb, periods=50)
        rb.close()
    b = replay_backend(path)
    b.robot.control_joint_velocities(controller(1.0, 50))  # the same motion, no truth asked
    assert b.remaining() == ["/ground_truth/contact"]


def test_a_backend_without_truth_records_none_and_replays_none(recording):
    path, _ = recording
    assert not [m for m in iter_messages(path) if m.topic == "/ground_truth/contact"]
    assert replay_backend(path).sim_truth() is None


def test_the_committed_recording_carries_the_simulator_truth():
    """Regenerated with the channel: its replay serves truth (recordings without it give None,
    see the test above)."""
    from pathlib import Path

    path = Path(__file__).parent.parent / "recordings" / "small.mcap"
    assert path.is_file(), "recordings/small.mcap is committed"
    assert any(True for _ in iter_messages(path, topics=["/ground_truth/contact"]))
    assert replay_backend(path).sim_truth() is not None


def test_the_recorder_passes_only_the_contracts_through(tmp_path):
    """Nothing of a backend's own reaches the pipeline unrecorded through the wrapper."""
    with RecordingWriter(tmp_path / "r.mcap") as w:
        rb = RecordingBackend(TruthBackend(), w)
        for wrapper, extra in ((rb, "peg_contact_wrench"), (rb.robot, "check"),
                               (rb.camera, "robot")):
            with pytest.raises(AttributeError):
                getattr(wrapper, extra)
        assert rb.sim_truth() is rb.sim_truth() and rb.sim_truth() is not rb._inner
