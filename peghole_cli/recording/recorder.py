"""A Backend wrapper that writes everything crossing the backend boundary to a recording.

Per control period: the `RobotState` handed to the controller and the command it returned, in
binary blocks of up to 1000 periods on ``/robot/control``; at a motion's end, the motion hooks
get every 10th period (the Foxglove channels of `recording.foxglove`).  Per capture: both images
(PNG in foxglove.CompressedImage).
Once: the device calibration and, in simulation, the ground truth (again whenever the
calibration target moves).  In simulation, every contact wrench the backend's `SimulatorTruth`
hands out (``/ground_truth/contact``, `recording.truth`), written at each motion's end.  Time
stamps are robot/sim time, never the wall clock.

Only the calls of the contracts in `peghole_cli.interfaces` cross the wrapper: a backend's own
extras are not reachable through it (whatever the pipeline reads must be recorded, so it has to
be part of a contract).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from peghole_cli.interfaces import (
    Backend,
    BackendBase,
    ControlCallback,
    ControlException,
    GroundTruth,
    JointVelocities,
    Robot,
    RobotState,
    SimulatorTruth,
    StereoCalibration,
    StereoCamera,
    StereoFrame,
)
from peghole_cli.recording import codec, truth
from peghole_cli.recording.foxglove import DECIMATION as SAMPLE_EVERY
from peghole_cli.recording.mcap_io import RecordingWriter


class _Clock:
    """Robot time of the last message that crossed the boundary."""

    def __init__(self) -> None:
        self.time_ns = 0


class RecordingTruth:
    """A `SimulatorTruth` that keeps every value it hands out until `flush` writes them."""

    def __init__(self, inner: SimulatorTruth, writer: RecordingWriter, clock: _Clock):
        self._inner = inner
        self._w = writer
        self._clock = clock
        self._values: dict[str, list[np.ndarray]] = {k: [] for k in truth.KINDS}
        self.flush(force=True)  # marks the recording: this backend has simulator truth

    def peg_contact_wrench(self) -> np.ndarray:
        h = np.asarray(self._inner.peg_contact_wrench(), dtype=float)
        self._values["peg"].append(h.copy())
        return h

    def tool_contact_wrench(self) -> np.ndarray:
        h = np.asarray(self._inner.tool_contact_wrench(), dtype=float)
        self._values["tool"].append(h.copy())
        return h

    def flush(self, force: bool = False) -> None:
        """Write what was asked since the last flush (after a motion: not inside the 1 kHz loop)."""
        if force or any(self._values.values()):
            t = self._clock.time_ns
            self._w.write(truth.TOPIC, truth.encode(self._values), t)
            for rows in self._values.values():
                rows.clear()


class RecordingRobot:
    def __init__(self, inner: Robot, writer: RecordingWriter, clock: _Clock):
        self._inner = inner
        self._w = writer
        self._clock = clock
        self.state_hooks: list[Callable[[RobotState], None]] = []
        """Callables ``hook(state)`` run on every state (e.g. the live viewer); must be cheap."""
        self.end_hooks: list[Callable[[], None]] = []
        """Callables run when a motion's periods are written (e.g. the simulator truth's flush)."""
        self.motion_hooks: list[Callable[[list, Any], None]] = []
        """Callables ``hook(samples, callback)`` run when a motion ends (also by an exception),
        with ``(k, state, command)`` of every `SAMPLE_EVERY`-th period k and of the last one
        (the Foxglove channels, `recording.foxglove`)."""

    def _state(self, s: RobotState, source: str) -> None:
        self._clock.time_ns = int(s.time_ns)
        self._w.write("/robot/state", codec.encode_state(s, source), s.time_ns)
        for hook in self.state_hooks:
            hook(s)

    def _event(self, event: str, reason: str = "", message: str = "") -> None:
        t = self._clock.time_ns
        self._w.write("/robot/event", {"time_ns": t, "event": event, "reason": reason,
                                       "message": message}, t)

    def read_once(self) -> RobotState:
        s = self._inner.read_once()
        self._state(s, "read_once")
        return s

    def _flush(self, periods: list) -> None:
        """Write the motion's periods as blocks of `codec.BLOCK_PERIODS`.

        Only after the motion: encoding and compressing a block inside the 1 kHz callback took
        45-75 ms, which a real robot (libfranka) aborts as a communication violation.
        """
        for i in range(0, len(periods), codec.BLOCK_PERIODS):
            block = periods[i: i + codec.BLOCK_PERIODS]
            t0 = int(block[0][0].time_ns)
            self._w.write_raw("/robot/control", codec.encode_control_block(block), t0)
        periods.clear()
        for hook in self.end_hooks:
            hook()

    def _motion_end(self, samples: list, last: list, callback: ControlCallback) -> None:
        if last and (not samples or samples[-1][0] != last[0][0]):
            samples.append(last[0])
        for hook in self.motion_hooks:
            hook(samples, callback)

    def control_joint_velocities(self, callback: ControlCallback) -> RobotState:
        block: list[tuple[RobotState, JointVelocities | None]] = []
        samples: list[tuple[int, RobotState, JointVelocities]] = []
        last: list[tuple[int, RobotState, JointVelocities]] = []

        def recorded(state: RobotState, period_s: float) -> JointVelocities:
            self._clock.time_ns = int(state.time_ns)
            for hook in self.state_hooks:
                hook(state)
            block.append((state, None))
            cmd = callback(state, period_s)
            block[-1] = (state, cmd)
            k = last[0][0] + 1 if last else 0
            last[:] = [(k, state, cmd)]
            if k % SAMPLE_EVERY == 0:
                samples.append(last[0])
            return cmd

        self._event("motion_start")
        try:
            final = self._inner.control_joint_velocities(recorded)
        except ControlException as exc:
            self._flush(block)
            self._motion_end(samples, last, callback)
            self._event("control_exception", exc.reason, exc.message)
            raise
        except BaseException:
            self._flush(block)
            raise
        self._flush(block)
        self._motion_end(samples, last, callback)
        self._state(final, "final")
        self._event("motion_end")
        return final

    def stop(self) -> None:
        self._inner.stop()
        self._event("stop")

    def automatic_error_recovery(self) -> None:
        self._inner.automatic_error_recovery()
        self._event("error_recovery")


class RecordingCamera:
    def __init__(self, inner: StereoCamera, writer: RecordingWriter, clock: _Clock):
        self._inner = inner
        self._w = writer
        self._clock = clock
        self._calibration_written = False

    def device_calibration(self) -> StereoCalibration:
        cal = self._inner.device_calibration()
        if not self._calibration_written:
            self._calibration_written = True
            t = self._clock.time_ns
            self._w.write("/camera/device_calibration", codec.encode_stereo_calibration(cal), t)
            K_r = cal.right.K
            P_right = np.hstack([K_r, (K_r @ cal.right_from_left.t_to_from_m)[:, None]])
            self._w.write("/camera/left/calibration",
                          codec.foxglove_calibration(cal.left, t, "camera_left"), t)
            self._w.write("/camera/right/calibration",
                          codec.foxglove_calibration(cal.right, t, "camera_right", P_right), t)
        return cal

    def capture(self) -> StereoFrame:
        frame = self._inner.capture()
        t = int(frame.time_ns)
        self._clock.time_ns = max(self._clock.time_ns, t)
        for name, msg in codec.encode_frame(frame).items():
            self._w.write(name, msg, t)
        return frame


class RecordingBackend(BackendBase):
    """Wraps ``inner`` so that its traffic is written to ``writer``.

    The inner backend stays private: what a stage reads must cross a contract, so that it is
    recorded (and a replay can serve it).
    """

    def __init__(self, inner: Backend, writer: RecordingWriter):
        self._inner = inner
        self.name = inner.name
        self.writer = writer
        self.clock = _Clock()
        self._robot = RecordingRobot(inner.robot, writer, self.clock)
        self._camera = RecordingCamera(inner.camera, writer, self.clock)
        self._write_ground_truth()
        inner_truth = inner.sim_truth()
        self._truth = (None if inner_truth is None
                       else RecordingTruth(inner_truth, writer, self.clock))
        if self._truth is not None:
            self._robot.end_hooks.append(self._truth.flush)

    @property
    def robot(self) -> RecordingRobot:
        return self._robot

    @property
    def camera(self) -> RecordingCamera:
        return self._camera

    def sim_truth(self) -> RecordingTruth | None:
        """The inner backend's simulator truth, each value it gives recorded (None on hardware)."""
        return self._truth

    def _write_ground_truth(self) -> None:
        gt = self._inner.ground_truth()
        if gt is not None:
            t = self.clock.time_ns
            self.writer.write("/ground_truth", codec.encode_ground_truth(gt), t)

    def ground_truth(self) -> GroundTruth | None:
        return self._inner.ground_truth()

    def place_calibration_target(self, present: bool) -> None:
        self._inner.place_calibration_target(present)
        t = self.clock.time_ns
        self.writer.write("/robot/event", {"time_ns": t, "event": "calibration_target",
                                           "reason": "present" if present else "absent",
                                           "message": ""}, t)
        self._write_ground_truth()

    def close(self) -> None:
        try:
            if self._truth is not None:
                self._truth.flush()
        finally:
            self._inner.close()
