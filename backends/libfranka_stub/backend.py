"""The hardware backend: a real Panda through libfranka, a real D435 through librealsense2.

The backend is a thin adapter: libfranka already owns the 1 kHz loop and calls back, and its
``RobotState`` is the model of `peghole_cli.interfaces.RobotState`.  What this module adds is the
translation (column-major ``O_T_EE``, robot modes, exceptions) and the same libfranka 0.9.2 limit
check that the simulated backends apply, so that a command the simulator would reject is rejected
here *before* it reaches the robot.

Two drivers sit under the adapter (``backend.driver`` / ``backend.camera``):
- ``pylibfranka`` / ``realsense``: the hardware, through libfranka's Python bindings and
  pyrealsense2.  NOT VERIFIED ON HARDWARE: written against the documented APIs (libfranka 0.9's
  ``franka::Robot`` semantics); the Panda needs bindings built against libfranka 0.9.2.
- ``emulated``: an in-process kinematic stand-in for the FCI (commanded velocities integrated
  exactly, ``tau_J`` = gravity of the model, ``O_T_EE`` from forward kinematics) and seeded
  speckle frames, so the hardware code path runs and is tested without a robot.  It is not a
  simulator: no contact, no dynamics; use the mujoco or pybullet backends for that.
"""

from __future__ import annotations

from collections import deque

import numpy as np

from peghole_cli.control.limits import JointLimitChecker
from peghole_cli.errors import BackendUnavailable
from peghole_cli.interfaces import (
    CONTROL_PERIOD_NS,
    BackendBase,
    CommandException,
    ControlException,
    JointVelocities,
    RobotMode,
    RobotState,
)

_MODES = {
    "kOther": RobotMode.OTHER, "kIdle": RobotMode.IDLE, "kMove": RobotMode.MOVE,
    "kGuiding": RobotMode.GUIDING, "kReflex": RobotMode.REFLEX,
    "kUserStopped": RobotMode.USER_STOPPED,
    "kAutomaticErrorRecovery": RobotMode.AUTOMATIC_ERROR_RECOVERY,
}


def robot_mode(value) -> RobotMode:
    """A libfranka ``RobotMode`` (enum, its name, or its integer value) as ours."""
    if isinstance(value, RobotMode):
        return value
    name = getattr(value, "name", None) or str(value).rsplit(".", 1)[-1]
    if name in _MODES:
        return _MODES[name]
    try:
        return list(_MODES.values())[int(value)]
    except (TypeError, ValueError, IndexError):
        return RobotMode.OTHER


def convert_state(raw, time_ns: int) -> RobotState:
    """libfranka ``RobotState`` → ours; ``O_T_EE`` arrives column-major (16)."""
    return RobotState(
        time_ns=int(time_ns),
        q=np.array(raw.q, dtype=float),
        dq=np.array(raw.dq, dtype=float),
        tau_J=np.array(raw.tau_J, dtype=float),
        dq_d=np.array(raw.dq_d, dtype=float),
        O_T_EE=np.array(raw.O_T_EE, dtype=float).reshape(4, 4).T.copy(),
        robot_mode=robot_mode(raw.robot_mode),
    )


class FrankaRobot:
    """`interfaces.Robot` over a driver with libfranka's control semantics.

    A driver provides ``read_once() -> raw_state``, ``start_joint_velocity_control() -> active``
    where ``active.read_once() -> (raw_state, period_s)`` and ``active.write_once(dq, finished)``,
    ``stop()`` and ``automatic_error_recovery()``; it raises its own errors, which are mapped to
    `ControlException` / `CommandException`.
    """

    def __init__(self, driver, log_size: int = 50):
        self._driver = driver
        self._check = JointLimitChecker()
        self._log: deque[RobotState] = deque(maxlen=log_size)
        self._time_ns = 0
        self._reflex = False

    def _convert(self, raw) -> RobotState:
        s = convert_state(raw, self._time_ns)
        self._log.append(s)
        return s

    def time_ns(self) -> int:
        """Robot time: advanced by the periods of the motions run so far."""
        return self._time_ns

    def read_once(self) -> RobotState:
        return self._convert(self._driver.read_once())

    def control_joint_velocities(self, callback) -> RobotState:
        if self._reflex:
            raise CommandException("the robot is in reflex mode: call automatic_error_recovery()")
        active = self._driver.start_joint_velocity_control()
        raw, _ = active.read_once()
        state = self._convert(raw)
        self._check.reset(state.dq_d)
        period_s = 0.0
        while True:
            cmd = callback(state, period_s)
            dq = np.asarray(cmd.dq, dtype=float)
            try:
                self._check.check(dq)
            except ControlException as exc:
                self._reflex = True
                active.write_once(np.zeros(7), True)
                raise ControlException(exc.reason, exc.message, tuple(self._log)) from None
            try:
                active.write_once(dq, bool(cmd.motion_finished))
                if cmd.motion_finished:
                    raw, _ = active.read_once()
                    self._time_ns += CONTROL_PERIOD_NS
                    return self._convert(raw)
                raw, period_s = active.read_once()
            except Exception as exc:  # noqa: BLE001 - the driver's errors are libfranka's
                self._reflex = True
                raise ControlException(type(exc).__name__, str(exc), tuple(self._log)) from None
            self._time_ns += int(round(period_s * 1e9)) or CONTROL_PERIOD_NS
            state = self._convert(raw)

    def stop(self) -> None:
        self._driver.stop()

    def automatic_error_recovery(self) -> None:
        self._driver.automatic_error_recovery()
        self._reflex = False


class LibfrankaStubBackend(BackendBase):
    name = "libfranka_stub"

    def __init__(self, config):
        bc = config.backend
        if bc.driver == "pylibfranka":
            from backends.libfranka_stub.hardware import PylibfrankaDriver

            driver = PylibfrankaDriver(bc.robot_ip)
        else:
            from backends.libfranka_stub.emulated import EmulatedFci

            driver = EmulatedFci(config)
        self._robot = FrankaRobot(driver)
        clock = self._robot.time_ns
        if bc.camera == "realsense":
            from backends.libfranka_stub.hardware import RealsenseStereo

            self._camera = RealsenseStereo(config.camera, bc.camera_serial, clock)
        else:
            from backends.libfranka_stub.emulated import EmulatedStereo

            self._camera = EmulatedStereo(config, clock)
        self._driver = driver

    @property
    def robot(self) -> FrankaRobot:
        return self._robot

    @property
    def camera(self):
        return self._camera

    def place_calibration_target(self, present: bool) -> None:
        prompt = getattr(self._driver, "prompt_operator", None)
        if prompt is None:
            raise BackendUnavailable("this driver cannot place the calibration target")
        prompt("Place the calibration target at scene.target.xyz_m" if present
               else "Remove the calibration target")

    def close(self) -> None:
        for part in (self._camera, self._driver):
            close = getattr(part, "close", None)
            if close is not None:
                close()


__all__ = ["LibfrankaStubBackend", "FrankaRobot", "convert_state", "JointVelocities"]
