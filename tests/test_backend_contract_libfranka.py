"""The backend contract on the libfranka adapter, driven by its emulated FCI (no robot here).

What this checks is the adapter: libfranka-state conversion (column-major O_T_EE, modes), the
1 kHz callback semantics, the limit check before a command reaches the robot, reflex mode.
The hardware drivers themselves are not verified on a robot.
"""

import numpy as np
import pytest

from backends.libfranka_stub.backend import FrankaRobot, LibfrankaStubBackend, convert_state
from peghole_cli.interfaces import CommandException, ControlException, JointVelocities, RobotMode
from tests.backend_contract import BackendContract, contract_config


class TestLibfrankaEmulated(BackendContract):
    @pytest.fixture(scope="class")
    @classmethod
    def make_backend(cls):
        made = []

        def make(seed: int = 0):
            made.append(LibfrankaStubBackend(contract_config(seed, kind="libfranka_stub")))
            return made[-1]

        yield make
        for b in made:
            b.close()


def test_column_major_pose_and_mode_names():
    T = np.arange(16, dtype=float).reshape(4, 4)

    class Raw:
        q = dq = tau_J = dq_d = [0.0] * 7
        O_T_EE = T.T.ravel().tolist()
        robot_mode = "RobotMode.kReflex"

    s = convert_state(Raw(), 5)
    assert np.array_equal(s.O_T_EE, T) and s.robot_mode is RobotMode.REFLEX and s.time_ns == 5


def test_a_rejected_command_never_reaches_the_robot_and_leaves_reflex_mode():
    b = LibfrankaStubBackend(contract_config(0, kind="libfranka_stub"))
    robot: FrankaRobot = b.robot
    q0 = robot.read_once().q
    with pytest.raises(ControlException) as exc:
        robot.control_joint_velocities(lambda s, dt: JointVelocities(np.full(7, 0.5)))
    assert exc.value.log, "the last states come with the exception, as libfranka's log"
    assert np.array_equal(robot.read_once().q, q0)
    with pytest.raises(CommandException):
        robot.control_joint_velocities(lambda s, dt: JointVelocities.finished(np.zeros(7)))
    robot.automatic_error_recovery()
    robot.control_joint_velocities(lambda s, dt: JointVelocities.finished(np.zeros(7)))


def test_missing_hardware_bindings_name_what_to_install():
    from peghole_cli.errors import BackendUnavailable

    cfg = contract_config(0, kind="libfranka_stub")
    cfg.backend.driver = "pylibfranka"
    with pytest.raises(BackendUnavailable, match="pylibfranka"):
        LibfrankaStubBackend(cfg)
