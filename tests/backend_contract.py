"""The backend contract suite (DESIGN §3), written once; every backend runs it.

A backend's test module subclasses `BackendContract` and supplies one fixture::

    class TestMyBackend(BackendContract):
        @pytest.fixture(scope="class")
        @classmethod
        def make_backend(cls):
            made = []
            def make(seed: int = 0):
                made.append(MyBackend(contract_config(seed)))
                return made[-1]
            yield make
            for b in made:
                b.close()

``make_backend(seed)`` must return a backend built from `contract_config(seed)` (small images).
Simulated backends also pass the `SimulatedBackendContract` checks (ground truth, seeds).
"""

from __future__ import annotations

import numpy as np
import pytest

from peghole_cli.config import Config
from peghole_cli.interfaces import (
    CONTROL_PERIOD_NS,
    Backend,
    CommandException,
    ControlException,
    GroundTruth,
    JointVelocities,
    Robot,
    RobotMode,
    StereoCamera,
)

SMALL_CAMERA = {"width_px": 320, "height_px": 180, "fx_px": 160.0, "fy_px": 160.0}


def contract_config(seed: int = 0, kind: str = "mujoco", **sections) -> Config:
    """The default config with small images and the given seed."""
    data = {"backend": {"kind": kind}, "scene": {"seed": seed}, "camera": dict(SMALL_CAMERA)}
    data.update(sections)
    return Config.model_validate(data)


def run_for(robot: Robot, n_periods: int, dq_of_t=lambda t: np.zeros(7)):
    """Run a motion of n periods; returns the states and period_s the callback saw."""
    seen = []

    def cb(state, period_s):
        seen.append((state, period_s))
        k = len(seen)
        dq = dq_of_t(k * 1e-3)
        return JointVelocities(dq, motion_finished=k >= n_periods)

    final = robot.control_joint_velocities(cb)
    return seen, final


def smooth_bump(amplitude_rad_s: np.ndarray, duration_s: float):
    """dq(t) = A sin^2(pi t / T): starts and ends at zero with zero acceleration."""
    def f(t):
        return amplitude_rad_s * np.sin(np.pi * min(t, duration_s) / duration_s) ** 2
    return f


class BackendContract:
    """Checks every backend passes. Subclasses supply the ``make_backend`` fixture."""

    @pytest.fixture(scope="class")
    @classmethod
    def backend(cls, make_backend):
        return make_backend(0)

    def test_implements_protocols(self, backend):
        assert isinstance(backend, Backend)
        assert isinstance(backend.robot, Robot)
        assert isinstance(backend.camera, StereoCamera)

    def test_state_fields_and_shapes(self, backend):
        s = backend.robot.read_once()
        assert isinstance(s.time_ns, int)
        for name in ("q", "dq", "tau_J", "dq_d"):
            v = getattr(s, name)
            assert v.shape == (7,) and v.dtype == np.float64 and np.all(np.isfinite(v)), name
        assert s.O_T_EE.shape == (4, 4)
        np.testing.assert_allclose(s.O_T_EE[3], [0, 0, 0, 1])
        R = s.O_T_EE[:3, :3]
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
        assert isinstance(s.robot_mode, RobotMode)

    def test_time_advances_exactly_1ms_per_period(self, backend):
        t0 = backend.robot.read_once().time_ns
        seen, final = run_for(backend.robot, 25)
        times = [s.time_ns for s, _ in seen]
        assert times[0] == t0
        assert np.all(np.diff(times) == CONTROL_PERIOD_NS)
        assert [p for _, p in seen] == [0.0] + [0.001] * 24
        assert final.time_ns == t0 + 25 * CONTROL_PERIOD_NS
        assert backend.robot.read_once().time_ns == final.time_ns

    def test_time_stands_still_outside_motions(self, backend):
        t0 = backend.robot.read_once().time_ns
        backend.robot.read_once()
        frame = backend.camera.capture()
        assert frame.time_ns == t0
        assert backend.robot.read_once().time_ns == t0

    def test_command_over_the_limits_raises(self, backend):
        def jump(state, period_s):
            return JointVelocities(np.full(7, 0.5))  # 500 rad/s^2 from rest

        with pytest.raises(ControlException) as info:
            backend.robot.control_joint_velocities(jump)
        assert "acceleration" in info.value.reason
        assert len(info.value.log) >= 1
        with pytest.raises(CommandException):
            run_for(backend.robot, 1)
        backend.robot.automatic_error_recovery()
        _, final = run_for(backend.robot, 5)
        assert final.robot_mode != RobotMode.REFLEX

    def test_zero_velocity_holds_position(self, backend):
        q0 = backend.robot.read_once().q
        _, final = run_for(backend.robot, 300)
        np.testing.assert_allclose(final.q, q0, atol=2e-4)

    def test_tracks_commanded_velocity(self, backend):
        A = np.array([0.2, -0.15, 0.2, 0.2, -0.3, 0.3, 0.4])
        q0 = backend.robot.read_once().q
        seen, final = run_for(backend.robot, 600, smooth_bump(A, 0.6))
        dq = np.array([s.dq for s, _ in seen])
        dq_d = np.array([s.dq_d for s, _ in seen])
        assert np.abs(dq - dq_d).max() < 0.05
        # sin^2 bump integrates to A T / 2.
        np.testing.assert_allclose(final.q - q0, A * 0.3, atol=5e-3)
        _, back = run_for(backend.robot, 600, smooth_bump(-A, 0.6))
        np.testing.assert_allclose(back.q, q0, atol=5e-3)

    def test_capture_shape_and_dtype(self, backend):
        cal = backend.camera.device_calibration()
        frame = backend.camera.capture()
        for img, intr in ((frame.left, cal.left), (frame.right, cal.right)):
            assert img.dtype == np.uint8
            assert img.shape == (intr.height, intr.width)
        assert cal.baseline_m == pytest.approx(0.05, rel=0.1)
        assert frame.left.std() > 1.0

    def test_context_manager(self, make_backend):
        b = make_backend(3)
        with b as entered:
            assert entered is b


class SimulatedBackendContract(BackendContract):
    """Extra checks for simulators: ground truth and seeding."""

    def test_ground_truth(self, backend):
        gt = backend.ground_truth()
        assert isinstance(gt, GroundTruth)
        assert len(gt.holes) == 4
        for h in gt.holes:
            R = h.T_base_hole[:3, :3]
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-9)
            assert h.diameter_m == pytest.approx(0.0124)
            assert R[2, 2] > 0.5  # hole axes point up, out of the sheet
        assert gt.T_flange_pegtip[2, 3] > 0.1

    def test_calibration_target_appears(self, backend):
        backend.place_calibration_target(True)
        assert backend.ground_truth().T_base_target is not None
        backend.place_calibration_target(False)
        assert backend.ground_truth().T_base_target is None

    def test_same_seed_gives_identical_states_and_images(self, make_backend):
        runs = []
        for _ in range(2):
            b = make_backend(7)
            A = np.array([0.1, 0.1, -0.1, 0.1, 0.2, -0.2, 0.3])
            seen, final = run_for(b.robot, 100, smooth_bump(A, 0.1))
            runs.append((final, b.camera.capture(), b.ground_truth()))
        (s1, f1, g1), (s2, f2, g2) = runs
        for name in ("q", "dq", "tau_J", "O_T_EE"):
            np.testing.assert_array_equal(getattr(s1, name), getattr(s2, name))
        np.testing.assert_array_equal(f1.left, f2.left)
        np.testing.assert_array_equal(f1.right, f2.right)
        np.testing.assert_array_equal(g1.T_base_workpiece, g2.T_base_workpiece)

    def test_leaving_the_panda_joint_range_aborts(self, backend):
        """The simulated joint stops sit at the URDF's wider range; the robot's own limit is
        2.8973 rad on joint 7, and a motion beyond it ends in joint_position_limits_violation."""
        robot = backend.robot
        q_home = robot.read_once().q
        q = q_home.copy()
        q[6] = 2.85
        robot.set_joint_positions(q)
        with pytest.raises(ControlException) as info:
            run_for(robot, 1000, smooth_bump(np.array([0, 0, 0, 0, 0, 0, 0.3]), 1.0))
        assert info.value.reason == "joint_position_limits_violation"
        assert "joint 7" in info.value.message
        last = robot.read_once().q[6]
        assert 2.8973 < last < 2.91
        robot.automatic_error_recovery()
        robot.set_joint_positions(q_home)
        _, final = run_for(robot, 5)
        assert final.robot_mode != RobotMode.REFLEX

    def test_different_seeds_give_different_placements(self, make_backend):
        T = [make_backend(s).ground_truth().T_base_workpiece for s in (11, 12)]
        assert np.abs(T[0] - T[1]).max() > 1e-4
