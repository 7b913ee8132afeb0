"""The replay backend: serves a recording's states and frames in order and checks every command.

The pipeline runs against it exactly as against a live backend.  Each call must match the next
recorded boundary event: ``read_once`` a recorded ``read_once`` state, ``capture`` a recorded
frame pair, ``control_joint_velocities`` a recorded motion, period by period, where the command
the controller produces now is compared with the recorded one (bit-exact by default, ``atol``
across platforms).  The first mismatch raises `ReplayDivergence` naming the robot time, the stage,
the topic and both values.  The simulator truth (`sim_truth`) serves the recorded contact
wrenches in the order they were asked for; a recording without them (hardware, or made before
the channel existed) has none.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from backends.replay.config import ReplayBackendConfig
from peghole_cli.errors import RecordingError
from peghole_cli.interfaces import (
    BackendBase,
    ControlException,
    GroundTruth,
    JointVelocities,
    RobotState,
    StereoCalibration,
    StereoFrame,
)
from peghole_cli.recording import codec, truth
from peghole_cli.recording.compare import Tolerance
from peghole_cli.recording.mcap_io import RecordedMessage, iter_messages
from peghole_cli.recording.replay import ReplayDivergence
from peghole_cli.recording.replay import short as _short

__all__ = ["ReplayBackend", "ReplayDivergence", "ReplayTruth"]

# Topics that are calls across the backend boundary, in the order they happened.
_BOUNDARY = {"/robot/state", "/robot/control", "/robot/event", "/camera/left/image",
             "/camera/right/image"}


@dataclass(frozen=True)
class _Period:
    """One recorded control period, unpacked from a /robot/control block."""

    state: RobotState
    command: JointVelocities | None  # None where the recorded controller raised
    topic: str = "/robot/period"

    @property
    def log_time_ns(self) -> int:
        return int(self.state.time_ns)


@dataclass
class _Cursor:
    messages: list[RecordedMessage]
    i: int = 0
    stage: str = ""
    ground_truth: dict | None = None
    pending: list = field(default_factory=list)
    last_ns: int = 0
    diverged: ReplayDivergence | None = None

    def fail(self, div: ReplayDivergence) -> ReplayDivergence:
        """The first divergence is the answer; a later one is only a consequence of it."""
        if self.diverged is None:
            self.diverged = div
        return self.diverged

    def check(self) -> None:
        if self.diverged is not None:
            raise self.diverged

    def next(self, expected: str):
        """The next boundary message (or control period); stage events and ground truth update
        the context."""
        if self.pending:
            item = self.pending.pop()
            self.last_ns = item.log_time_ns
            return item
        while self.i < len(self.messages):
            m = self.messages[self.i]
            self.i += 1
            if m.topic == "/pipeline/stage":
                e = m.json()
                if e.get("event") == "start":
                    self.stage = e.get("stage", "")
                continue
            if m.topic == "/ground_truth":
                self.ground_truth = m.json()
                continue
            if m.topic == "/robot/control":
                self.pending = [_Period(st, cmd) for st, cmd in reversed(m.control_block())]
                return self.next(expected)
            if m.topic in _BOUNDARY:
                self._absorb_ground_truth()
                self.last_ns = m.log_time_ns
                return m
        raise self.fail(ReplayDivergence(
            self.last_time(), self.stage, expected, "end of recording", expected,
            "the pipeline asked for more than was recorded"))

    def _absorb_ground_truth(self) -> None:
        # The recorder writes ground truth right after the call that changed it (e.g. placing
        # the calibration target): make it current as soon as that call is replayed.
        while self.i < len(self.messages) and self.messages[self.i].topic == "/ground_truth":
            self.ground_truth = self.messages[self.i].json()
            self.i += 1

    def last_time(self) -> int:
        return self.last_ns


class ReplayRobot:
    def __init__(self, cursor: _Cursor, tolerance: Tolerance):
        self._c = cursor
        self.tolerance = tolerance
        self.commands_checked = 0
        self.finish_flips = 0
        self._last: RobotState | None = None

    def _diverge(self, *args, **kwargs) -> ReplayDivergence:
        return self._c.fail(ReplayDivergence(*args, **kwargs))

    def _expect(self, topic: str, what: str) -> RecordedMessage:
        self._c.check()
        m = self._c.next(topic)
        if m.topic != topic:
            raise self._diverge(m.log_time_ns, self._c.stage, m.topic, m.topic, what,
                                f"the recording has {m.topic} next, the pipeline did {what}")
        return m

    def _expect_event(self, event: str, what: str) -> dict:
        m = self._expect("/robot/event", what)
        e = m.json()
        if e["event"] != event:
            raise self._diverge(m.log_time_ns, self._c.stage, m.topic, e["event"], event,
                                f"recorded robot event {e['event']!r}, the pipeline did {what}")
        return e

    def read_once(self) -> RobotState:
        m = self._expect("/robot/state", "read_once()")
        msg = m.json()
        if msg.get("source") != "read_once":
            raise self._diverge(m.log_time_ns, self._c.stage, m.topic, "a control period",
                                "read_once()")
        self._last = codec.decode_state(msg)
        return self._last

    def _next_period(self) -> _Period:
        item = self._c.next("/robot/period")
        if item.topic == "/robot/event":
            e = item.json()
            if e["event"] == "control_exception":
                raise ControlException(e["reason"], e["message"] + " (replayed)")
            raise self._diverge(item.log_time_ns, self._c.stage, item.topic, e["event"],
                                "a control period")
        if item.topic != "/robot/period":
            raise self._diverge(item.log_time_ns, self._c.stage, item.topic, item.topic,
                                "a control period")
        return item

    def control_joint_velocities(self, callback) -> RobotState:
        self._expect_event("motion_start", "control_joint_velocities()")
        period = 0.0
        while True:
            item = self._next_period()
            state, rec = item.state, item.command
            cmd = callback(state, period)
            period = 1e-3
            if rec is None:
                raise self._diverge(item.log_time_ns, self._c.stage, "/robot/control",
                                    "the recorded controller raised here", cmd)
            self._compare(item.log_time_ns, rec, cmd)
            self.commands_checked += 1
            self._last = state
            if rec.motion_finished:
                break
        # After the finishing command: the final state, then motion_end (or a reflex).
        self._c.check()
        m = self._c.next("/robot/state")
        if m.topic == "/robot/event" and m.json()["event"] == "control_exception":
            e = m.json()
            raise ControlException(e["reason"], e["message"] + " (replayed)")
        if m.topic != "/robot/state" or m.json().get("source") != "final":
            raise self._diverge(m.log_time_ns, self._c.stage, m.topic, m.topic, "final state")
        final = codec.decode_state(m.json())
        self._expect_event("motion_end", "end of motion")
        self._last = final
        return final

    def _compare(self, t: int, rec, cmd) -> None:
        tol = self.tolerance
        dq = np.asarray(cmd.dq, dtype=float)
        same, dev = tol.commands_match(rec.dq, dq)
        tol.see("rad/s", dev, f"/robot/control in {self._c.stage}")
        if not same:
            raise self._diverge(t, self._c.stage, "/robot/control", rec.dq, dq,
                                "joint velocity command differs"
                                + ("" if tol.exact else f" (|delta| {dev:.3g} rad/s beyond "
                                                        "tolerance)"))
        finished = bool(cmd.motion_finished)
        if finished == rec.motion_finished:
            return
        # The recording's own decision drives the replay: the motion goes on (the controller is
        # called again, as the recorded robot called it) or ends where it did when recorded.
        # The flip is last-bit noise only where both commands are at zero within tolerance:
        # there the ramp-down decides to finish on an exact zero.
        if tol.exact or not (tol.near_zero(rec.dq) and tol.near_zero(dq)):
            raise self._diverge(t, self._c.stage, "/robot/control",
                                f"motion_finished={rec.motion_finished}, dq={_short(rec.dq)}",
                                f"motion_finished={finished}, dq={_short(dq)}",
                                "the motion ends at another period")
        self.finish_flips += 1
        tol.flips.append(f"t={t / 1e9:.3f} s ({self._c.stage})")

    def stop(self) -> None:
        self._expect_event("stop", "stop()")

    def automatic_error_recovery(self) -> None:
        self._expect_event("error_recovery", "automatic_error_recovery()")


class ReplayCamera:
    def __init__(self, cursor: _Cursor, calibration: StereoCalibration | None):
        self._c = cursor
        self._cal = calibration

    def device_calibration(self) -> StereoCalibration:
        self._c.check()
        if self._cal is None:
            raise self._c.fail(ReplayDivergence(
                self._c.last_time(), self._c.stage, "/camera/device_calibration",
                "none recorded", "device_calibration()"))
        return self._cal

    def capture(self) -> StereoFrame:
        self._c.check()
        images = []
        for side in ("left", "right"):
            m = self._c.next(f"/camera/{side}/image")
            if m.topic != f"/camera/{side}/image":
                raise self._c.fail(ReplayDivergence(m.log_time_ns, self._c.stage, m.topic,
                                                    m.topic, "capture()"))
            images.append((m.log_time_ns, codec.decode_image(m.json())))
        return StereoFrame(images[0][1], images[1][1], images[0][0])


class ReplayTruth:
    """The recorded `SimulatorTruth` values, served in the order they were recorded."""

    def __init__(self, cursor: _Cursor, values: dict[str, np.ndarray]):
        self._c = cursor
        self._values = values
        self._next = dict.fromkeys(values, 0)

    def _serve(self, kind: str) -> np.ndarray:
        self._c.check()
        i = self._next[kind]
        rows = self._values[kind]
        if i >= len(rows):
            raise self._c.fail(ReplayDivergence(
                self._c.last_time(), self._c.stage, truth.TOPIC, f"{len(rows)} {kind} wrenches",
                f"{kind}_contact_wrench() #{i + 1}", "the pipeline asked for more simulator truth "
                "than was recorded"))
        self._next[kind] = i + 1
        return rows[i].copy()

    def unserved(self) -> int:
        """Recorded values the replay has not asked for (a run that did less than recorded)."""
        return sum(len(rows) - self._next[k] for k, rows in self._values.items())

    def peg_contact_wrench(self) -> np.ndarray:
        return self._serve("peg")

    def tool_contact_wrench(self) -> np.ndarray:
        return self._serve("tool")


def _recorded_truth(cursor: _Cursor, messages: list[RecordedMessage]) -> ReplayTruth | None:
    blocks = [truth.decode(m.json()) for m in messages if m.topic == truth.TOPIC]
    if not blocks:
        return None
    return ReplayTruth(cursor, {k: np.concatenate([b[k] for b in blocks]) for k in truth.KINDS})


class ReplayBackend(BackendBase):
    name = "replay"
    config_model = ReplayBackendConfig

    def __init__(self, config, tolerance: Tolerance | None = None):
        bc = ReplayBackendConfig.of(config)
        if not bc.recording:
            raise RecordingError("backend.recording: the replay backend needs a recording path")
        path = Path(bc.recording)
        self.path = path
        self.messages = list(iter_messages(path))
        cal = None
        for m in self.messages:
            if m.topic == "/camera/device_calibration":
                cal = codec.decode_stereo_calibration(m.json())
                break
        if tolerance is None:
            tolerance = (Tolerance() if not bc.atol
                         else Tolerance.tolerant("--atol", atol=bc.atol))
        self.tolerance = tolerance
        self.cursor = _Cursor(self.messages)
        self._robot = ReplayRobot(self.cursor, tolerance)
        self._camera = ReplayCamera(self.cursor, cal)
        self._truth = _recorded_truth(self.cursor, self.messages)

    @property
    def robot(self) -> ReplayRobot:
        return self._robot

    @property
    def camera(self) -> ReplayCamera:
        return self._camera

    @property
    def diverged(self) -> ReplayDivergence | None:
        return self.cursor.diverged

    def ground_truth(self) -> GroundTruth | None:
        gt = self.cursor.ground_truth
        if gt is None:  # before the cursor reached it: the first one recorded
            gt = next((m.json() for m in self.messages if m.topic == "/ground_truth"), None)
        return None if gt is None else codec.decode_ground_truth(gt)

    def sim_truth(self) -> ReplayTruth | None:
        return self._truth

    def place_calibration_target(self, present: bool) -> None:
        e = self._robot._expect_event("calibration_target", f"place_calibration_target({present})")
        want = "present" if present else "absent"
        if e["reason"] != want:
            raise self.cursor.fail(ReplayDivergence(self.cursor.last_time(), self.cursor.stage,
                                                    "/robot/event", e["reason"], want))

    def remaining(self) -> list[str]:
        """Boundary messages the replay has not consumed (a run that did less than recorded)."""
        left = ([p.topic for p in self.cursor.pending]
                + [m.topic for m in self.messages[self.cursor.i:] if m.topic in _BOUNDARY])
        if self._truth is not None and self._truth.unserved():
            left.append(truth.TOPIC)
        return left
