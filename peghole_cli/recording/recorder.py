"""A Backend wrapper that writes everything crossing the backend boundary to a recording.

Per control period: the `RobotState` handed to the controller and the command it returned, in
binary blocks of up to 1000 periods on ``/robot/control``; at a motion's end, the motion hooks
get every 10th period (the Foxglove channels of `recording.foxglove`).  Per capture: both images
(PNG in foxglove.CompressedImage).
Once: the device calibration and, in simulation, the ground truth (again whenever the
calibration target moves).  Time stamps are robot/sim time, never the wall clock.
"""

from __future__ import annotations

import numpy as np

from peghole_cli.interfaces import (
    BackendBase,
    ControlCallback,
    ControlException,
    JointVelocities,
    RobotState,
    StereoCalibration,
    StereoFrame,
)
from peghole_cli.recording import codec
from peghole_cli.recording.foxglove import DECIMATION as SAMPLE_EVERY
from peghole_cli.recording.mcap_io import RecordingWriter


class _Clock:
    """Robot time of the last message that crossed the boundary."""

    def __init__(self) -> None:
        self.time_ns = 0


class RecordingRobot:
    def __init__(self, inner, writer: RecordingWriter, clock: _Clock):
        self._inner = inner
        self._w = writer
        self._clock = clock
        self.state_hooks: list = []
        """Callables ``hook(state)`` run on every state (e.g. the live viewer); must be cheap."""
        self.motion_hooks: list = []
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

    def _motion_end(self, samples: list, last: list, callback) -> None:
        if last and (not samples or samples[-1][0] != last[0][0]):
            samples.append(last[0])
        for hook in self.motion_hooks:
            hook(samples, callback)

    def control_joint_velocities(self, callback: ControlCallback) -> RobotState:
        block: list = []
        samples: list = []
        last: list = []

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

    def __getattr__(self, name: str):  # backend-specific extras (sim helpers) pass through
        return getattr(self._inner, name)


class RecordingCamera:
    def __init__(self, inner, writer: RecordingWriter, clock: _Clock, robot):
        self._inner = inner
        self._w = writer
        self._clock = clock
        self._robot = robot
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

    def __getattr__(self, name: str):
        return getattr(self._inner, name)


class RecordingBackend(BackendBase):
    """Wraps ``inner`` so that its traffic is written to ``writer``."""

    def __init__(self, inner, writer: RecordingWriter):
        self.inner = inner
        self.name = inner.name
        self.writer = writer
        self.clock = _Clock()
        self._robot = RecordingRobot(inner.robot, writer, self.clock)
        self._camera = RecordingCamera(inner.camera, writer, self.clock, self._robot)
        self._write_ground_truth()

    @property
    def robot(self):
        return self._robot

    @property
    def camera(self):
        return self._camera

    def _write_ground_truth(self) -> None:
        gt = self.inner.ground_truth()
        if gt is not None:
            t = self.clock.time_ns
            self.writer.write("/ground_truth", codec.encode_ground_truth(gt), t)

    def ground_truth(self):
        return self.inner.ground_truth()

    def place_calibration_target(self, present: bool) -> None:
        self.inner.place_calibration_target(present)
        t = self.clock.time_ns
        self.writer.write("/robot/event", {"time_ns": t, "event": "calibration_target",
                                           "reason": "present" if present else "absent",
                                           "message": ""}, t)
        self._write_ground_truth()

    def close(self) -> None:
        self.inner.close()

    def __getattr__(self, name: str):
        return getattr(self.inner, name)
