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
Simulated backends also pass the `SimulatedBackendContract` checks (ground truth, seeds, and the
geometry its contacts see); those query distances through the ``workpiece_distance`` fixture,
``(backend, part) -> m`` with ``part`` "peg" or "fingers", which by default calls the backend's
own ``distance_to_workpiece(part)``; a backend without one supplies the fixture.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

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
    SimulatorTruth,
    StereoCamera,
)

GEOMETRY_TOLERANCE_M = 0.025e-3
"""Each engine's distances against the scene's own geometry: two engines then agree to 0.05 mm."""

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


def _origin(el) -> np.ndarray:
    from peghole_cli.scene.tool import pose, rpy_matrix

    o = el.find("origin") if el is not None else None
    if o is None:
        return np.eye(4)
    return pose(rpy_matrix([float(a) for a in o.get("rpy", "0 0 0").split()]),
                np.array([float(a) for a in o.get("xyz", "0 0 0").split()]))


def _find(el: ET.Element, path: str) -> ET.Element:
    found = el.find(path)
    assert found is not None, f"the robot description has no {path}"
    return found


def _attr(el: ET.Element, name: str) -> str:
    value = el.get(name)
    assert value is not None, f"<{el.tag}> has no {name}"
    return value


def collision_vertices_flange(urdf: str, link: str) -> np.ndarray:
    """(n, 3) vertices of a link's collision meshes in the flange frame, read from the robot
    description itself (the engine-independent reference); the link hangs below the flange by
    fixed joints."""
    from peghole_cli.scene.robot_description import FLANGE_LINK

    root = ET.fromstring(urdf)
    parent = {_attr(_find(j, "child"), "link"): j for j in root.findall("joint")}
    T, name = np.eye(4), link
    while name != FLANGE_LINK:
        joint = parent[name]
        assert joint.get("type") == "fixed", f"{name} moves relative to the flange"
        T = _origin(joint) @ T
        name = _attr(_find(joint, "parent"), "link")
    out = []
    for col in _find(root, f"link[@name='{link}']").findall("collision"):
        mesh = _find(col, "geometry/mesh")
        rows = [ln.split()[1:4] for ln in Path(_attr(mesh, "filename")).read_text().splitlines()
                if ln.startswith("v ")]
        v = np.array(rows, dtype=float) * [float(a) for a in mesh.get("scale", "1 1 1").split()]
        Tc = T @ _origin(col)
        out.append(v @ Tc[:3, :3].T + Tc[:3, 3])
    return np.concatenate(out)


def planar_holes() -> list[int]:
    """Holes whose neighbourhood is one plane (the flat and tilted regions; not the bend)."""
    from peghole_cli.scene.workpiece import HOLE_SPOTS

    return [i for i, spot in enumerate(HOLE_SPOTS[:4]) if spot[0] != "arc"]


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


class GeometryContract:
    """The geometry the contacts see, checked against the scene's own numbers at joint angles
    found on the controller's model: the peg tip above the sheet, the fingers above the sheet
    with the peg in a hole, and the peg's clearance inside the hole (it is inside: > 0).
    Every engine within `GEOMETRY_TOLERANCE_M` of the same reference agrees with the others to
    twice that."""

    @pytest.fixture(scope="class")
    @classmethod
    def workpiece_distance(cls):
        def query(backend, part: str) -> float:
            if not hasattr(backend, "distance_to_workpiece"):
                pytest.fail(f"{type(backend).__name__} has no distance_to_workpiece(part): "
                            "implement it or supply the workpiece_distance fixture")
            return backend.distance_to_workpiece(part)
        return query

    @pytest.fixture(scope="class")
    @classmethod
    def geometry_backend(cls, make_backend):
        return make_backend(0)  # its own: the teleports leave the arm on the sheet

    @pytest.fixture(scope="class")
    @classmethod
    def geometry(cls, geometry_backend):
        from peghole_cli.control.ik import ik
        from peghole_cli.control.model import PandaModel
        from peghole_cli.scene.robot_description import nominal_dynamics, panda_urdf
        from peghole_cli.scene.tool import finger_half_opening_m

        backend = geometry_backend
        cfg = backend.config
        model = PandaModel.from_config(cfg)
        gt = backend.ground_truth()
        urdf = panda_urdf(nominal_dynamics(cfg.robot), finger_half_opening_m(cfg.scene.peg))
        fingers = np.concatenate([collision_vertices_flange(urdf, n)
                                  for n in ("panda_leftfinger", "panda_rightfinger")])

        def put_peg(hole: int, depth_m: float, offset_xy_m=(0.0, 0.0)) -> np.ndarray:
            """Peg axis on the hole axis (moved by ``offset_xy_m`` in Σh), tip ``depth_m`` below
            the hole's top plane; returns the joint angles, already set."""
            T_h = gt.holes[hole].T_base_hole
            T = T_h @ np.diag([1.0, -1.0, -1.0, 1.0])
            T[:3, 3] = T_h[:3, :3] @ np.array([*offset_xy_m, -depth_m]) + T_h[:3, 3]
            res = ik(model, T, np.array(cfg.robot.q_home_rad), gt.T_flange_pegtip)
            assert res.converged
            backend._set_joint_positions(res.q)
            return res.q

        def fingers_above_hole_plane(q: np.ndarray, hole: int) -> float:
            T_h = gt.holes[hole].T_base_hole
            p = fingers @ (model.fk_flange(q)[:3, :3].T) + model.fk_flange(q)[:3, 3]
            return float(np.min((p - T_h[:3, 3]) @ T_h[:3, 2]))

        def peg_clearance_in_ring(q: np.ndarray, hole: int) -> float:
            """min over the ring's inner faces (N_RING planes at the hole radius) of the gap to
            the peg's cylindrical part (its vertices projected on the hole plane: the axes are
            parallel)."""
            from peghole_cli.scene.peg import peg_vertices_pegtip
            from peghole_cli.scene.workpiece import N_RING

            T_h = gt.holes[hole].T_base_hole
            T_p = model.fk(q, gt.T_flange_pegtip)
            v = peg_vertices_pegtip(cfg.scene.peg)
            v = v[v[:, 2] <= -cfg.scene.peg.chamfer_m + 1e-9] @ T_p[:3, :3].T + T_p[:3, 3]
            ring = (v - T_h[:3, 3]) @ T_h[:3, :3]
            phi = 2 * np.pi * np.arange(N_RING) / N_RING
            n = np.column_stack([np.cos(phi), np.sin(phi)])
            return float(np.min(0.5 * gt.holes[hole].diameter_m - (ring[:, :2] @ n.T).max(axis=0)))

        return put_peg, fingers_above_hole_plane, peg_clearance_in_ring

    @pytest.mark.parametrize("hole", planar_holes())
    def test_peg_tip_above_the_sheet(self, geometry_backend, geometry, workpiece_distance, hole):
        put_peg, _, _ = geometry
        for height in (0.5e-3, 3e-3):
            put_peg(hole, -height, (0.0, 0.030 if hole != 1 else -0.030))
            d = workpiece_distance(geometry_backend, "peg")
            assert d == pytest.approx(height, abs=GEOMETRY_TOLERANCE_M)

    @pytest.mark.parametrize("hole", planar_holes())
    def test_fingers_above_the_sheet_with_the_peg_in_the_hole(self, geometry_backend, geometry,
                                                              workpiece_distance, hole):
        put_peg, fingers_ref, _ = geometry
        for depth in (0.026, 0.029, 0.0299):
            q = put_peg(hole, depth)
            ref = fingers_ref(q, hole)
            assert 0.0 < ref < 5e-3
            d = workpiece_distance(geometry_backend, "fingers")
            assert d == pytest.approx(ref, abs=GEOMETRY_TOLERANCE_M)

    @pytest.mark.parametrize("hole", planar_holes())
    def test_peg_inside_the_hole_is_inside(self, geometry_backend, geometry, workpiece_distance,
                                           hole):
        put_peg, _, clearance_ref = geometry
        for offset in ((0.0, 0.0), (0.05e-3, 0.0), (0.0, -0.07e-3)):
            q = put_peg(hole, 0.015, offset)
            ref = clearance_ref(q, hole)
            assert 0.0 < ref < 0.1e-3
            d = workpiece_distance(geometry_backend, "peg")
            assert d > 0.0, f"the peg in hole {hole} overlaps the workpiece by {-d * 1e3:.3f} mm"
            assert d == pytest.approx(ref, abs=GEOMETRY_TOLERANCE_M)


class SimulatedBackendContract(BackendContract, GeometryContract):
    """Extra checks for simulators: ground truth, seeding, geometry."""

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

    def test_sim_truth_is_zero_without_contact(self, backend):
        truth = backend.sim_truth()
        assert isinstance(truth, SimulatorTruth)
        run_for(backend.robot, 3)
        for h in (truth.peg_contact_wrench(), truth.tool_contact_wrench()):
            assert h.shape == (6,) and h.dtype == np.float64
            assert np.abs(h).max() == 0.0

    def test_sim_truth_fingers_on_the_sheet_push_the_tool_not_the_peg(self, geometry_backend,
                                                                      geometry):
        """The tool wrench sees every arm/tool contact (what the observer sees), the peg wrench
        the peg's only: with the peg in a hole and the fingers 0.2 mm into the sheet, the first
        pushes back along the hole axis and the second is zero."""
        put_peg, _, _ = geometry
        truth = geometry_backend.sim_truth()
        put_peg(0, 0.0302)
        run_for(geometry_backend.robot, 3)
        T_h = geometry_backend.ground_truth().holes[0].T_base_hole
        assert truth.tool_contact_wrench()[:3] @ T_h[:3, 2] > 1.0
        assert np.abs(truth.peg_contact_wrench()).max() < 1e-6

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

