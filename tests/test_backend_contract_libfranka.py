"""The backend contract on the libfranka_stub backend: the unmodified libfranka 0.9.2 of
panda-python, in real time, against the FCI emulator on a loopback address.

Where a real robot differs from a simulator the contract is restated here for the robot's
semantics: robot time is the robot's clock (it runs between motions too, and a period the client
missed shows up as a 2 ms duration), and a frame is stamped with its own time.
"""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("panda_py", reason="pip install 'peghole[panda]'")
pytest.importorskip("pyrealsense2", reason="pip install 'peghole[panda]'")

from backends.libfranka_stub.backend import LibfrankaStubBackend  # noqa: E402
from peghole_cli.interfaces import (  # noqa: E402
    CONTROL_PERIOD_NS,
    CommandException,
    ControlException,
    JointVelocities,
    RobotMode,
)
from tests.backend_contract import BackendContract, contract_config, run_for  # noqa: E402

# A test machine is no real-time PC (CI shares its cores): a period may wait up to 3 ms for a
# late answer, as in configs/panda-emulated.yaml; 20 periods lost in a row still abort.
EMULATED = {"kind": "libfranka_stub", "driver": "fci_emulator", "camera": "emulated",
            "robot_ip": "auto", "realtime": "ignore", "auto_recover": True,
            "emulator_grace_ms": 3.0}


def emulated_config(seed: int = 0, **backend):
    cfg = contract_config(seed, kind="libfranka_stub")
    data = cfg.model_dump(mode="json")
    data["backend"] = {**EMULATED, **backend}
    return type(cfg).model_validate(data)


class TestLibfrankaEmulated(BackendContract):
    @pytest.fixture(scope="class")
    @classmethod
    def make_backend(cls):
        made = []

        def make(seed: int = 0):
            made.append(LibfrankaStubBackend(emulated_config(seed)))
            return made[-1]

        yield make
        for b in made:
            b.close()

    def test_time_advances_exactly_1ms_per_period(self, backend):
        """libfranka: the first duration is 0, then each is a whole number of 1 ms periods (a
        state the client missed makes one 2 ms), and the states' times advance by them.  The
        first state is read just before the motion starts (the adapter computes the first
        command then, see panda.py), so the second state is at least one period later."""
        seen, final = run_for(backend.robot, 25)
        times = np.array([s.time_ns for s, _ in seen])
        periods = np.array([p for _, p in seen])
        assert periods[0] == 0.0
        steps = np.round(periods[1:] / 1e-3)
        assert np.all(steps >= 1) and np.allclose(periods[1:], steps * 1e-3)
        assert times[1] - times[0] >= steps[0] * CONTROL_PERIOD_NS
        np.testing.assert_array_equal(np.diff(times)[1:],
                                      (steps[1:] * CONTROL_PERIOD_NS).astype(int))
        assert final.time_ns > times[-1]
        assert backend.robot.read_once().time_ns >= final.time_ns

    def test_time_stands_still_outside_motions(self, backend):
        """Restated for a robot: its clock runs between motions, and a frame carries the time
        librealsense stamped it with (the emulator's render time), not a counter of ours."""
        t0 = backend.robot.read_once().time_ns
        frame = backend.camera.capture()
        t1 = backend.robot.read_once().time_ns
        assert t0 <= frame.time_ns <= t1
        assert t1 > t0

    def test_command_over_the_limits_raises(self, backend):
        def jump(state, period_s):
            return JointVelocities(np.full(7, 0.5))  # 500 rad/s^2 from rest

        q0 = backend.robot.read_once().q
        with pytest.raises(ControlException) as info:
            backend.robot.control_joint_velocities(jump)
        # libfranka's name for an acceleration over the limit of a velocity generator
        assert info.value.reason == "joint_motion_generator_velocity_discontinuity"
        assert "not sent to the robot" in info.value.message
        assert len(info.value.log) >= 1
        np.testing.assert_allclose(backend.robot.read_once().q, q0, atol=1e-6)
        with pytest.raises(CommandException):
            run_for(backend.robot, 1)
        backend.robot.automatic_error_recovery()
        _, final = run_for(backend.robot, 5)
        assert final.robot_mode != RobotMode.REFLEX


# these two start emulators with faults of their own, before the module's shared one exists
def test_recovery_needs_the_operator_or_the_flag():
    b = LibfrankaStubBackend(emulated_config(0, auto_recover=False,
                                             emulator_reflex="cartesian_reflex",
                                             emulator_reflex_motion=1, emulator_reflex_at_s=0.02))
    try:
        with pytest.raises(ControlException) as info:
            run_for(b.robot, 200)
        assert info.value.reason == "cartesian_reflex"
        assert "motion aborted by reflex" in info.value.message
        assert info.value.log
        assert info.value.log[-1].robot_mode in (RobotMode.MOVE, RobotMode.REFLEX)
        with pytest.raises(CommandException):
            run_for(b.robot, 1)
        with pytest.raises(CommandException, match="operator's confirmation"):
            b.robot.automatic_error_recovery()  # no terminal in a test: refused
        b.robot._prompt = lambda what: what == "cartesian_reflex"
        b.robot.automatic_error_recovery()
        _, final = run_for(b.robot, 5)
        assert final.robot_mode == RobotMode.IDLE
    finally:
        b.close()


def test_a_25ms_stall_aborts_with_communication_constraints_violation_then_a_dead_robot():
    from peghole_cli.interfaces import NetworkException

    b = LibfrankaStubBackend(emulated_config(0, emulator_stall_ms=25, emulator_stall_motion=1,
                                             emulator_stall_at_s=0.05, emulator_kill_motion=2,
                                             emulator_kill_at_s=0.05))
    try:
        with pytest.raises(ControlException) as info:
            run_for(b.robot, 300)
        assert info.value.reason == "communication_constraints_violation"
        b.robot.automatic_error_recovery()
        with pytest.raises(NetworkException, match="lost the connection"):
            run_for(b.robot, 300)  # the emulator dies 50 ms into this motion
    finally:
        b.close()


@pytest.fixture(scope="module")
def backend():
    b = LibfrankaStubBackend(emulated_config(0))
    yield b
    b.close()


def test_no_simulator_truth_through_the_network_robot(backend):
    """The emulator's world is in another process: the cell gives no contact wrenches (a query
    per 1 ms period over the cell port would load the loop it measures), as hardware gives none."""
    assert backend.sim_truth() is None


def test_the_client_is_libfranka_0_9_2_speaking_protocol_5(backend):
    info = backend.connection_info()
    assert info["libfranka"] == "0.9.2" and info["protocol_version"] == 5
    assert info["emulator"]["client_protocol_version"] == 5  # what the client's Connect said


def test_flange_is_O_T_EE_times_inverse_F_T_EE(backend):
    """O_T_EE is the hand's end-effector frame (103.4 mm, -45 deg); ours is the flange."""
    from peghole_cli.control.model import PandaModel

    raw = backend.robot.robot.read_once()
    O_T_EE = np.array(raw.O_T_EE).reshape(4, 4).T
    F_T_EE = np.array(raw.F_T_EE).reshape(4, 4).T
    assert F_T_EE[2, 3] == pytest.approx(0.1034)
    s = backend.robot.read_once()
    np.testing.assert_allclose(s.O_T_EE @ F_T_EE, O_T_EE, atol=1e-9)
    model = PandaModel.from_config(backend.config)
    np.testing.assert_allclose(s.O_T_EE, model.fk_flange(s.q), atol=1e-6)
    assert np.linalg.norm(O_T_EE[:3, 3] - s.O_T_EE[:3, 3]) == pytest.approx(0.1034, abs=1e-6)


def test_collision_behaviour_load_and_impedance_reach_the_robot(backend):
    bc = backend.config.backend
    raw = backend.robot.robot.read_once()
    assert raw.m_load == pytest.approx(bc.load_mass_kg)
    np.testing.assert_allclose(raw.F_x_Cload, bc.load_com_m)
    sent = {e["command"]: e["values"] for e in backend._cell.info()["settings"]}
    np.testing.assert_allclose(sent["SET_JOINT_IMPEDANCE"], bc.joint_impedance_Nm_per_rad)
    np.testing.assert_allclose(sent["SET_COLLISION_BEHAVIOR"][46:52], bc.upper_force_thresholds_N)


def test_finishing_while_moving_is_refused_by_the_robot(backend):
    """Straight through libfranka (no adapter): a finish at 0.05 rad/s is refused."""
    lf = backend.robot.lf
    n = {"k": 0}

    def cb(state, duration):
        n["k"] += 1
        v = min(n["k"], 50) * 1e-3  # 1 rad/s^2, then constant
        cmd = lf.JointVelocities([0, 0, 0, 0, 0, 0, v])
        return lf.motion_finished(cmd) if n["k"] >= 60 else cmd

    with pytest.raises(RuntimeError,
                       match="Motion finished commanded, but the robot is still moving"):
        backend.robot.robot.control_joint_velocity(cb, lf.ControllerMode.kJointImpedance, False,
                                                   1000.0)
    backend.robot.robot.automatic_error_recovery()
    # the adapter finishes the same motion by bringing the robot's dq_d to rest first
    k = {"n": 0}

    def ours(state, period_s):
        k["n"] += 1
        v = min(k["n"], 50) * 1e-3
        return JointVelocities(np.array([0, 0, 0, 0, 0, 0, -v]), motion_finished=k["n"] >= 60)

    final = backend.robot.control_joint_velocities(ours)
    assert np.abs(final.dq_d).max() < 1e-3 and final.robot_mode == RobotMode.IDLE


def test_missing_driver_names_what_to_install(monkeypatch):
    import sys

    from peghole_cli.errors import BackendUnavailable

    monkeypatch.setitem(sys.modules, "panda_py", None)
    with pytest.raises(BackendUnavailable, match=r"peghole\[panda\]"):
        LibfrankaStubBackend(emulated_config(0))
