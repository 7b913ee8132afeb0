"""MuJoCo plant physics: real 0.1 mm clearance, tau_J as eq. (3), model/plant consistency."""

from __future__ import annotations

import numpy as np
import pytest

import backends.mujoco  # noqa: F401  (MUJOCO_GL before mujoco is imported)
from peghole_cli.control.ik import ik, pose_error
from peghole_cli.control.limits import RateLimiter
from peghole_cli.control.model import PandaModel
from peghole_cli.interfaces import JointVelocities
from tests.backend_contract import contract_config, run_for, smooth_bump

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def world():
    from backends.mujoco.backend import MujocoBackend

    cfg = contract_config(0)
    b = MujocoBackend(cfg)
    yield b, PandaModel.from_config(cfg)
    b.close()


def put_peg_above(b, model, hole: int, lateral_m: float, height_m: float):
    """Teleport so that the peg axis is the hole axis (shifted along Σh x), tip above the hole."""
    gt = b.ground_truth()
    T_h = gt.holes[hole].T_base_hole
    T0 = T_h @ np.diag([1.0, -1.0, -1.0, 1.0])  # a_p = -a_h
    T0[:3, 3] = T_h[:3, 3] + height_m * T_h[:3, 2] + lateral_m * T_h[:3, 0]
    res = ik(model, T0, b.config.robot.q_home_rad, gt.T_flange_pegtip)
    assert res.converged
    b._set_joint_positions(res.q)
    return T_h, T0


def push(b, model, hole: int, lateral_m: float, depth_goal_m=0.025, force_N=8.0,
         speed_m_s=0.01, settle_periods=300):
    """Stiff Cartesian push along -a_h (CLIK on the model), slowed down by the contact force."""
    T_h, T0 = put_peg_above(b, model, hole, lateral_m, 0.002)
    a = T_h[:3, 2]
    T_fp = b.ground_truth().T_flange_pegtip
    lim = RateLimiter()
    log = {"p": T0[:3, 3].copy(), "f": [], "depth": [], "n": 0, "end": None}

    def cb(state, period_s):
        f = float(np.linalg.norm(b.contact_wrench()[:3]))
        T = model.fk(state.q, T_fp)
        depth = -(T[:3, 3] - T_h[:3, 3]) @ a
        log["f"].append(f)
        log["depth"].append(depth)
        log["n"] += 1
        reached = depth >= depth_goal_m
        if reached and log["end"] is None:
            log["end"] = log["n"]
        v = 0.0 if reached else speed_m_s * np.clip(1.0 - f / force_N, 0.0, 1.0)
        log["p"] = log["p"] - a * v * period_s
        T_d = T0.copy()
        T_d[:3, 3] = log["p"]
        twist = np.r_[-a * v, np.zeros(3)] + 50.0 * pose_error(T_d, T)
        dq = np.linalg.pinv(model.jacobian(state.q, T_fp)) @ twist
        stop = log["n"] > 4000 or (log["end"] and log["n"] > log["end"] + settle_periods)
        return JointVelocities(lim(dq), motion_finished=bool(stop))

    b.robot.control_joint_velocities(cb)
    # The motion ends with a non-zero command; start the next one from rest.
    b._set_joint_positions(b.robot.read_once().q)
    return np.array(log["depth"]), np.array(log["f"])


@pytest.mark.parametrize("hole", [0, 1, 2, 3])
def test_peg_on_the_hole_axis_slides_in_with_small_force(world, hole):
    b, model = world
    depth, force = push(b, model, hole, 0.0)
    assert depth.max() >= 0.025
    assert force.max() < 5.0


def test_peg_one_mm_off_axis_does_not_enter(world):
    b, model = world
    depth, force = push(b, model, 0, 0.001, settle_periods=0)
    assert depth.max() < 0.001  # only the chamfer dips below the rim
    assert force[-200:].mean() > 5.0  # it did push


def test_contact_wrench_appears_in_tau_J(world):
    """At rest in contact, eq. (3) gives tau_J = g(q) - J^T h."""
    b, model = world
    T_h, _ = put_peg_above(b, model, 0, 0.001, 0.002)
    depth, force = push(b, model, 0, 0.001, settle_periods=0)
    s = b.robot.read_once()
    assert force[-1] > 5.0
    h = b.contact_wrench()
    J = model.jacobian(s.q, b.ground_truth().T_flange_pegtip)
    expected = model.gravity(s.q) - J.T @ h
    np.testing.assert_allclose(s.tau_J, expected, atol=0.3)
    assert np.abs(J.T @ h).max() > 1.0


def test_tau_J_is_the_model_inverse_dynamics_in_free_motion(world):
    """1 physics step per period: tau_J_k = RNEA(q_{k-1}, dq_{k-1}, (dq_k - dq_{k-1}) / dt)."""
    b, model = world
    b._set_joint_positions(b.config.robot.q_home_rad)
    A = np.array([0.3, -0.2, 0.3, 0.3, -0.4, 0.4, 0.5])
    seen, final = run_for(b.robot, 300, smooth_bump(A, 0.3))
    states = [s for s, _ in seen[1:]] + [final]
    prev = [s for s, _ in seen]
    for s0, s1 in zip(prev[::10], states[::10], strict=True):
        ddq = (s1.dq - s0.dq) / 1e-3
        np.testing.assert_allclose(s1.tau_J, model.inverse_dynamics(s0.q, s0.dq, ddq), atol=1e-6)


def test_plant_mass_matrix_and_gravity_match_the_model(world):
    """MuJoCo's M (minus the rotor armature) and bias at dq = 0 equal pinocchio's."""
    import mujoco

    b, model = world
    arm = np.array(b.config.backend.armature_kgm2)
    rng = np.random.default_rng(5)
    m, d = b.model, mujoco.MjData(b.model)
    for _ in range(5):
        q = rng.uniform(model.q_min_rad, model.q_max_rad)
        d.qpos[:7] = q
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(M[:7, :7] - np.diag(arm), model.mass_matrix(q), atol=1e-10)
        np.testing.assert_allclose(d.qfrc_bias[:7], model.gravity(q), atol=1e-10)


def test_perturbed_plant_differs_from_the_nominal_model():
    from backends.mujoco.backend import MujocoBackend

    cfg = contract_config(0, backend={"kind": "mujoco", "perturbation": {
        "enabled": True, "link_mass_rel": 0.1, "camera_mount_mm": 2.0, "camera_mount_deg": 1.0}})
    b = MujocoBackend(cfg)
    model = PandaModel.from_config(cfg)
    s = b.robot.read_once()
    assert np.abs(s.tau_J - model.gravity(s.q)).max() > 0.1
    from peghole_cli.scene.tool import nominal_T_flange_camera

    dp = b.ground_truth().T_flange_camera[:3, 3] - nominal_T_flange_camera(cfg.camera)[:3, 3]
    assert 1e-4 < np.linalg.norm(dp) < 0.02
    b.close()
