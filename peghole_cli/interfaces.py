"""What a backend is: the one place that defines the robot, camera and backend contracts.

The shapes follow libfranka 0.9 and librealsense2 so that a real Panda + D435 backend is a thin
wrapper.  The backend owns the 1 kHz loop: `Robot.control_joint_velocities` calls the controller's
callback once per millisecond until it returns a command with ``motion_finished=True`` -- exactly
as ``franka::Robot::control`` does.

All quantities are SI (m, rad, s, N, N m); arrays are float64 numpy arrays.  Frames are named in
the variable names: ``O_T_EE`` is the flange pose in the base frame (libfranka's name), ``T_a_b``
maps coordinates in frame b to frame a.
"""

from __future__ import annotations

import enum
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol, Self, runtime_checkable

import numpy as np

N_JOINTS = 7
CONTROL_PERIOD_S = 1e-3
CONTROL_PERIOD_NS = 1_000_000


class RobotMode(enum.StrEnum):
    """libfranka's ``franka::RobotMode``."""

    OTHER = "other"
    IDLE = "idle"
    MOVE = "move"
    GUIDING = "guiding"
    REFLEX = "reflex"
    USER_STOPPED = "user_stopped"
    AUTOMATIC_ERROR_RECOVERY = "automatic_error_recovery"


@dataclass(frozen=True)
class RobotState:
    """A subset of ``franka::RobotState`` (libfranka 0.9 field names).

    Attributes:
      time_ns: robot time of this state (the real robot's ``time``; simulated time in sim).
      q: measured joint positions [rad], (7,).
      dq: measured joint velocities [rad/s], (7,).
      tau_J: measured link-side joint torques [N m], (7,), as the joint torque sensors report
        them (they include gravity, friction seen by the sensor and contact).
      dq_d: last commanded joint velocities [rad/s], (7,).
      O_T_EE: flange pose in the base frame, 4x4 homogeneous matrix.
      robot_mode: the robot's mode.
    """

    time_ns: int
    q: np.ndarray
    dq: np.ndarray
    tau_J: np.ndarray
    dq_d: np.ndarray
    O_T_EE: np.ndarray
    robot_mode: RobotMode = RobotMode.IDLE


@dataclass(frozen=True)
class JointVelocities:
    """``franka::JointVelocities``: the command a callback returns each period."""

    dq: np.ndarray
    motion_finished: bool = False

    @staticmethod
    def finished(dq: np.ndarray) -> JointVelocities:
        return JointVelocities(np.asarray(dq, dtype=float), motion_finished=True)


ControlCallback = Callable[[RobotState, float], JointVelocities]
"""``callback(state, period_s) -> JointVelocities``, called once per control period."""


# --------------------------------------------------------------------------- exceptions


class FrankaException(Exception):
    """Base of the libfranka-shaped errors (``franka::Exception``)."""


class ControlException(FrankaException):
    """``franka::ControlException``: the motion was aborted by a reflex or a limit violation.

    Attributes:
      reason: machine-readable reflex reason, e.g. ``joint_velocity_limits_violation``,
        ``joint_motion_generator_acceleration_discontinuity``, ``cartesian_reflex``.
      log: the last robot states before the error (oldest first), as libfranka's ``log``.
    """

    def __init__(self, reason: str, message: str, log: tuple[RobotState, ...] = ()):
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.message = message
        self.log = log


class CommandException(FrankaException):
    """``franka::CommandException``: a command was refused (e.g. the robot is in reflex mode)."""


class NetworkException(FrankaException):
    """``franka::NetworkException``: the connection to the robot or camera was lost."""


class CameraException(Exception):
    """A stereo frame could not be acquired."""


class CameraTimeout(CameraException):
    """No frame arrived in time (librealsense: "Frame didn't arrive within 5000"); the next
    capture may succeed, so a caller may retry."""


class CameraDisconnected(CameraException):
    """The camera is gone (unplugged, USB reset): no later capture succeeds without a new
    connection."""


# --------------------------------------------------------------------------- robot


@runtime_checkable
class Robot(Protocol):
    """A Panda as libfranka exposes it, reduced to what peghole uses."""

    def read_once(self) -> RobotState:
        """Return the current state without moving."""
        ...

    def control_joint_velocities(self, callback: ControlCallback) -> RobotState:
        """Run a joint-velocity motion at 1 kHz until the callback says ``motion_finished``.

        The backend calls ``callback(state, period_s)`` once per period, passes the command
        through the libfranka 0.9.2 limit check (a violation raises `ControlException`, as the
        real robot aborts), and applies it.  The first call has ``period_s == 0``, as libfranka.
        Returns the final state.
        """
        ...

    def stop(self) -> None:
        """Stop any running motion."""
        ...

    def automatic_error_recovery(self) -> None:
        """Leave reflex mode after a `ControlException`."""
        ...


# --------------------------------------------------------------------------- camera


@dataclass(frozen=True)
class CameraIntrinsics:
    """``rs2_intrinsics``: pinhole + Brown-Conrady distortion (OpenCV's 5-coefficient order)."""

    width: int
    height: int
    fx: float
    fy: float
    ppx: float
    ppy: float
    coeffs: tuple[float, float, float, float, float] = (0.0, 0.0, 0.0, 0.0, 0.0)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.ppx], [0.0, self.fy, self.ppy], [0.0, 0.0, 1.0]])

    @property
    def dist(self) -> np.ndarray:
        return np.asarray(self.coeffs, dtype=float)


@dataclass(frozen=True)
class Extrinsics:
    """``rs2_extrinsics`` from one imager to another: ``p_to = R_to_from @ p_from + t_to_from``."""

    R_to_from: np.ndarray
    t_to_from_m: np.ndarray

    @property
    def T(self) -> np.ndarray:
        T = np.eye(4)
        T[:3, :3] = self.R_to_from
        T[:3, 3] = self.t_to_from_m
        return T


@dataclass(frozen=True)
class StereoCalibration:
    """Factory (nominal) calibration of the IR pair. The left imager is the master."""

    left: CameraIntrinsics
    right: CameraIntrinsics
    right_from_left: Extrinsics

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.right_from_left.t_to_from_m))


@dataclass(frozen=True)
class StereoFrame:
    """One synchronised IR pair: uint8 H x W images (Y8), robot/sim time stamp."""

    left: np.ndarray
    right: np.ndarray
    time_ns: int


@runtime_checkable
class StereoCamera(Protocol):
    def device_calibration(self) -> StereoCalibration:
        """Nominal intrinsics and left->right extrinsics as the device reports them."""
        ...

    def capture(self) -> StereoFrame:
        """Acquire one stereo pair (blocking)."""
        ...


# --------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class HoleTruth:
    """One hole: Σh (origin at the hole centre on the top surface, z = a_h, the outward axis)."""

    T_base_hole: np.ndarray
    diameter_m: float


@dataclass(frozen=True)
class GroundTruth:
    """What only a simulator knows. For metrics and tests; the pipeline never reads it."""

    T_base_workpiece: np.ndarray
    holes: tuple[HoleTruth, ...]
    T_flange_camera: np.ndarray
    """True pose of the left (master) IR imager's optical frame in the flange frame (x right,
    y down, z forward, OpenCV convention)."""
    T_flange_pegtip: np.ndarray
    """True peg tip frame Σp in the flange frame (z = a_p, pointing out of the peg)."""
    T_base_target: np.ndarray | None = None
    """Pose of the calibration target when it is placed, else None."""
    extras: dict = field(default_factory=dict)


@runtime_checkable
class SimulatorTruth(Protocol):
    """Simulation-only measurements for metrics and tests; never read by a controller.

    A simulated backend returns one from `Backend.sim_truth`; the recorder records every value
    it hands out and the replay backend serves them again in the same order.  Both wrenches are
    ``[f (N); tau (N m)]`` at the peg tip in the base frame, from the contacts of the last
    physics step.
    """

    def peg_contact_wrench(self) -> np.ndarray:
        """(6,) the wrench the workpiece (the whole environment) exerts on the peg."""
        ...

    def tool_contact_wrench(self) -> np.ndarray:
        """(6,) the wrench of ALL world contacts on the arm and tool (peg, fingers, camera):
        what the joint torques, hence the momentum observer, see."""
        ...


# --------------------------------------------------------------------------- backend


@runtime_checkable
class Backend(Protocol):
    """Owns one robot and one camera. A context manager; ``close()`` releases everything.

    Simulated backends never advance time except inside ``control_joint_velocities``.
    """

    name: str

    @property
    def robot(self) -> Robot: ...

    @property
    def camera(self) -> StereoCamera: ...

    def ground_truth(self) -> GroundTruth | None:
        """Simulator ground truth, ``None`` on hardware."""
        ...

    def sim_truth(self) -> SimulatorTruth | None:
        """The simulator's contact measurements (metrics and tests only), ``None`` on hardware."""
        ...

    def place_calibration_target(self, present: bool) -> None:
        """Put the planar calibration target in the workspace (``True``) or take it away.

        In simulation the target appears at its configured place; on hardware the operator is
        asked to do it.
        """
        ...

    def close(self) -> None: ...

    def __enter__(self) -> Backend: ...

    def __exit__(self, *exc: object) -> None: ...


class BackendBase:
    """Convenience base with the context-manager plumbing."""

    name = "base"

    def ground_truth(self) -> GroundTruth | None:
        return None

    def sim_truth(self) -> SimulatorTruth | None:
        return None

    def place_calibration_target(self, present: bool) -> None:
        raise NotImplementedError(f"backend {self.name!r} cannot place a calibration target")

    def close(self) -> None:
        pass

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
