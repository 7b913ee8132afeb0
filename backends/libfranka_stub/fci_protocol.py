"""libfranka 0.9.2's wire protocol with the Panda (FCI research interface, version 5).

Written from the layouts in libfranka-common's ``include/research_interface/robot/`` headers
(``rbk_types.h``, ``service_types.h``, ``error.h``) at the commit libfranka 0.9.2 pins: every
struct is ``#pragma pack(1)``, little-endian on x86-64.  TCP port 1337 carries the commands
(``CommandHeader`` + request payload; the response echoes the header with ``size`` = the whole
message); UDP carries ``RobotState`` from the robot and ``RobotCommand`` to it at 1 kHz.  A
state's ``message_id`` is the robot's time in milliseconds; a command carries the id of the state
it answers.
"""

from __future__ import annotations

import enum

import numpy as np

VERSION = 5
COMMAND_PORT = 1337
STATE_PORT = 1338  # the robot's UDP port; libfranka replies to wherever the states come from

F8 = "<f8"


def _arr(name: str, n: int, kind: str = F8):
    return (name, kind, (n,))


ROBOT_STATE = np.dtype([
    ("message_id", "<u8"),
    _arr("O_T_EE", 16), _arr("O_T_EE_d", 16), _arr("F_T_EE", 16), _arr("EE_T_K", 16),
    _arr("F_T_NE", 16), _arr("NE_T_EE", 16),
    ("m_ee", F8), _arr("I_ee", 9), _arr("F_x_Cee", 3),
    ("m_load", F8), _arr("I_load", 9), _arr("F_x_Cload", 3),
    _arr("elbow", 2), _arr("elbow_d", 2),
    _arr("tau_J", 7), _arr("tau_J_d", 7), _arr("dtau_J", 7),
    _arr("q", 7), _arr("q_d", 7), _arr("dq", 7), _arr("dq_d", 7), _arr("ddq_d", 7),
    _arr("joint_contact", 7), _arr("cartesian_contact", 6),
    _arr("joint_collision", 7), _arr("cartesian_collision", 6),
    _arr("tau_ext_hat_filtered", 7), _arr("O_F_ext_hat_K", 6), _arr("K_F_ext_hat_K", 6),
    _arr("O_dP_EE_d", 6), _arr("O_ddP_O", 3),
    _arr("elbow_c", 2), _arr("delbow_c", 2), _arr("ddelbow_c", 2),
    _arr("O_T_EE_c", 16), _arr("O_dP_EE_c", 6), _arr("O_ddP_EE_c", 6),
    _arr("theta", 7), _arr("dtheta", 7),
    ("motion_generator_mode", "u1"), ("controller_mode", "u1"),
    _arr("errors", 41, "u1"), _arr("reflex_reason", 41, "u1"),
    ("robot_mode", "u1"),
    ("control_command_success_rate", F8),
])

ROBOT_COMMAND = np.dtype([
    ("message_id", "<u8"),
    # MotionGeneratorCommand
    _arr("q_c", 7), _arr("dq_c", 7), _arr("O_T_EE_c", 16), _arr("O_dP_EE_c", 6),
    _arr("elbow_c", 2), ("valid_elbow", "u1"), ("motion_generation_finished", "u1"),
    # ControllerCommand
    _arr("tau_J_d", 7),
])

HEADER = np.dtype([("command", "<u4"), ("command_id", "<u4"), ("size", "<u4")])


class Command(enum.IntEnum):
    CONNECT = 0
    MOVE = 1
    STOP_MOVE = 2
    GET_CARTESIAN_LIMIT = 3
    SET_COLLISION_BEHAVIOR = 4
    SET_JOINT_IMPEDANCE = 5
    SET_CARTESIAN_IMPEDANCE = 6
    SET_GUIDING_MODE = 7
    SET_EE_TO_K = 8
    SET_NE_TO_EE = 9
    SET_LOAD = 10
    SET_FILTERS = 11
    AUTOMATIC_ERROR_RECOVERY = 12
    LOAD_MODEL_LIBRARY = 13


# Request payload sizes (bytes after the header); the empty requests (StopMove,
# AutomaticErrorRecovery) are a bare header.
REQUEST_SIZE = {
    Command.CONNECT: 4,                     # version u16, udp_port u16
    Command.MOVE: 4 + 4 + 2 * 3 * 8,        # controller mode u32, generator mode u32, 2 deviations
    Command.STOP_MOVE: 0,
    Command.GET_CARTESIAN_LIMIT: 4,
    Command.SET_COLLISION_BEHAVIOR: (4 * 7 + 4 * 6) * 8,
    Command.SET_JOINT_IMPEDANCE: 7 * 8,
    Command.SET_CARTESIAN_IMPEDANCE: 6 * 8,
    Command.SET_GUIDING_MODE: 7,
    Command.SET_EE_TO_K: 16 * 8,
    Command.SET_NE_TO_EE: 16 * 8,
    Command.SET_LOAD: 13 * 8,
    Command.SET_FILTERS: 5 * 8,
    Command.AUTOMATIC_ERROR_RECOVERY: 0,
    Command.LOAD_MODEL_LIBRARY: 2,
}


class MotionGeneratorMode(enum.IntEnum):  # in RobotState
    IDLE = 0
    JOINT_POSITION = 1
    JOINT_VELOCITY = 2
    CARTESIAN_POSITION = 3
    CARTESIAN_VELOCITY = 4


class ControllerMode(enum.IntEnum):  # in RobotState
    JOINT_IMPEDANCE = 0
    CARTESIAN_IMPEDANCE = 1
    EXTERNAL_CONTROLLER = 2
    OTHER = 3


class MoveControllerMode(enum.IntEnum):  # in the Move request
    JOINT_IMPEDANCE = 0
    CARTESIAN_IMPEDANCE = 1
    EXTERNAL_CONTROLLER = 2


class MoveGeneratorMode(enum.IntEnum):  # in the Move request
    JOINT_POSITION = 0
    JOINT_VELOCITY = 1
    CARTESIAN_POSITION = 2
    CARTESIAN_VELOCITY = 3


class RobotMode(enum.IntEnum):
    OTHER = 0
    IDLE = 1
    MOVE = 2
    GUIDING = 3
    REFLEX = 4
    USER_STOPPED = 5
    AUTOMATIC_ERROR_RECOVERY = 6


class MoveStatus(enum.IntEnum):
    SUCCESS = 0
    MOTION_STARTED = 1
    PREEMPTED = 2
    COMMAND_NOT_POSSIBLE_REJECTED = 3
    START_AT_SINGULAR_POSE_REJECTED = 4
    INVALID_ARGUMENT_REJECTED = 5
    REFLEX_ABORTED = 6
    EMERGENCY_ABORTED = 7
    INPUT_ERROR_ABORTED = 8
    ABORTED = 9


class ConnectStatus(enum.IntEnum):
    SUCCESS = 0
    INCOMPATIBLE_LIBRARY_VERSION = 1


# Status 0 is kSuccess for every command; 1 is kCommandNotPossibleRejected for all but
# Connect/Move/LoadModelLibrary, 2 kInvalidArgumentRejected for the getters/setters.
SUCCESS = 0
COMMAND_NOT_POSSIBLE_REJECTED = 1
INVALID_ARGUMENT_REJECTED = 2

# research_interface::robot::Error, in enum order (the index is the bit in errors/reflex_reason),
# spelled as libfranka's getErrorName / franka::Errors print them.
ERROR_NAMES = (
    "joint_position_limits_violation",
    "cartesian_position_limits_violation",
    "self_collision_avoidance_violation",
    "joint_velocity_violation",
    "cartesian_velocity_violation",
    "force_control_safety_violation",
    "joint_reflex",
    "cartesian_reflex",
    "max_goal_pose_deviation_violation",
    "max_path_pose_deviation_violation",
    "cartesian_velocity_profile_safety_violation",
    "joint_position_motion_generator_start_pose_invalid",
    "joint_motion_generator_position_limits_violation",
    "joint_motion_generator_velocity_limits_violation",
    "joint_motion_generator_velocity_discontinuity",
    "joint_motion_generator_acceleration_discontinuity",
    "cartesian_position_motion_generator_start_pose_invalid",
    "cartesian_motion_generator_elbow_limit_violation",
    "cartesian_motion_generator_velocity_limits_violation",
    "cartesian_motion_generator_velocity_discontinuity",
    "cartesian_motion_generator_acceleration_discontinuity",
    "cartesian_motion_generator_elbow_sign_inconsistent",
    "cartesian_motion_generator_start_elbow_invalid",
    "force_controller_desired_force_tolerance_violation",
    "start_elbow_sign_inconsistent",
    "communication_constraints_violation",
    "power_limit_violation",
    "cartesian_motion_generator_joint_position_limits_violation",
    "cartesian_motion_generator_joint_velocity_limits_violation",
    "cartesian_motion_generator_joint_velocity_discontinuity",
    "cartesian_motion_generator_joint_acceleration_discontinuity",
    "cartesian_position_motion_generator_invalid_frame_flag",
    "controller_torque_discontinuity",
    "joint_p2p_insufficient_torque_for_planning",
    "tau_J_range_violation",
    "instability_detected",
    "joint_move_in_wrong_direction",
    "cartesian_spline_motion_generator_violation",
    "joint_via_motion_generator_planning_joint_limit_violation",
    "base_acceleration_initialization_timeout",
    "base_acceleration_invalid_reading",
)
assert len(ERROR_NAMES) == 41
ERROR_INDEX = {n: i for i, n in enumerate(ERROR_NAMES)}


def header(command: int, command_id: int, payload_size: int) -> bytes:
    h = np.zeros((), HEADER)
    h["command"], h["command_id"], h["size"] = command, command_id, HEADER.itemsize + payload_size
    return h.tobytes()


def parse_header(data: bytes) -> tuple[int, int, int]:
    h = np.frombuffer(data, HEADER, count=1)[0]
    return int(h["command"]), int(h["command_id"]), int(h["size"])


__all__ = [n for n in dir() if not n.startswith("_")]
