"""PandaModel (pinocchio) against MuJoCo loading the same description, and against itself."""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import backends.mujoco  # noqa: F401  (MUJOCO_GL before mujoco is imported)
from peghole_cli.config import Config
from peghole_cli.control.model import PandaModel
from peghole_cli.scene.tool import nominal_T_flange_pegtip


@pytest.fixture(scope="module")
def model() -> PandaModel:
    return PandaModel.from_config(Config())


@pytest.fixture(scope="module")
def mj(model):
    mujoco = pytest.importorskip("mujoco")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        m = mujoco.MjSpec.from_string(model.urdf).compile()
    return mujoco, m, mujoco.MjData(m)


def _random_q(model, rng):
    return rng.uniform(model.q_min_rad, model.q_max_rad)


def test_dynamics_match_mujoco_on_same_description(model, mj):
    mujoco, m, d = mj
    rng = np.random.default_rng(1)
    for _ in range(10):
        q, dq = _random_q(model, rng), rng.normal(size=7)
        d.qpos[:], d.qvel[:] = q, 0.0
        mujoco.mj_forward(m, d)
        M = np.zeros((7, 7))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(model.mass_matrix(q), M, atol=1e-10)
        np.testing.assert_allclose(model.gravity(q), d.qfrc_bias, atol=1e-10)
        d.qvel[:] = dq
        mujoco.mj_forward(m, d)
        c = model.gravity(q) + model.coriolis_matrix(q, dq) @ dq
        np.testing.assert_allclose(c, d.qfrc_bias, atol=1e-10)


def test_fk_flange_matches_mujoco_link8(model, mj):
    mujoco, m, d = mj
    bid = m.body("panda_link8").id
    rng = np.random.default_rng(2)
    for _ in range(5):
        q = _random_q(model, rng)
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        T = model.fk_flange(q)
        np.testing.assert_allclose(T[:3, 3], d.xpos[bid], atol=1e-12)
        np.testing.assert_allclose(T[:3, :3], d.xmat[bid].reshape(3, 3), atol=1e-12)


def test_gaz_load_is_in_the_model(model):
    total = model.dynamics.mass_kg.sum() + model.dynamics.load_mass_kg
    masses = [model.model.inertias[i].mass for i in range(1, 8)]
    assert sum(masses) == pytest.approx(total)


def test_jacobian_of_pegtip_matches_finite_differences(model):
    rng = np.random.default_rng(3)
    T_fp = nominal_T_flange_pegtip(Config().scene.peg)
    q = _random_q(model, rng)
    J = model.jacobian(q, T_fp)
    h = 1e-6
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = h
        Tp, Tm = model.fk(q + dq, T_fp), model.fk(q - dq, T_fp)
        np.testing.assert_allclose((Tp[:3, 3] - Tm[:3, 3]) / (2 * h), J[:3, j], atol=1e-6)
        dR = Tp[:3, :3] @ Tm[:3, :3].T
        w = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / 2
        np.testing.assert_allclose(w / (2 * h), J[3:, j], atol=1e-6)


def test_coriolis_skew_property(model):
    """dM/dt - 2C is skew-symmetric (equivalently dM/dt = C + C^T), used by eq. (10)."""
    rng = np.random.default_rng(4)
    q, dq, h = _random_q(model, rng), rng.normal(size=7), 1e-6
    dM = (model.mass_matrix(q + h * dq) - model.mass_matrix(q - h * dq)) / (2 * h)
    C = model.coriolis_matrix(q, dq)
    np.testing.assert_allclose(dM, C + C.T, atol=1e-6)


def test_friction_zero_at_rest_and_dissipative(model):
    np.testing.assert_allclose(model.friction(np.zeros(7)), 0.0, atol=1e-15)
    assert np.all(model.friction(np.full(7, 1.0)) > 0)
    assert np.all(model.friction(np.full(7, -1.0)) < 0)


def test_gaz_friction_is_the_formula(model):
    """The one Gaz kernel against the sigmoid written out (Gaz et al. 2019), with the model's
    parameters, and its slope against a central difference."""
    from backends.mujoco.kernels import friction_torque
    from peghole_cli.control._kernels import gaz_friction_slope

    d = model.dynamics
    p1, p2, p3 = d.phi1_Nm, d.phi2_s_per_rad, d.phi3_rad_per_s
    rng = np.random.default_rng(1)
    for dq in rng.normal(size=(20, 7)):
        ref = p1 / (1 + np.exp(-p2 * (dq + p3))) - p1 / (1 + np.exp(-p2 * p3))
        np.testing.assert_allclose(model.friction(dq), ref, rtol=1e-12, atol=1e-14)
        out = np.empty(7)
        friction_torque(dq, p1, p2, p3, out)  # the MuJoCo plant's: the same kernel
        np.testing.assert_array_equal(out, model.friction(dq))
        slope, h = np.empty(7), 1e-6
        gaz_friction_slope(dq, p1, p2, p3, slope)
        fd = (model.friction(dq + h) - model.friction(dq - h)) / (2 * h)
        np.testing.assert_allclose(slope, fd, rtol=1e-5, atol=1e-8)


def test_ik_reaches_scan_and_insertion_poses(model):
    """Camera 300 mm above the workpiece looking down; peg pointing down at table height."""
    from peghole_cli.control.ik import ik
    from peghole_cli.scene.tool import nominal_T_flange_camera

    cfg = Config()
    q0 = np.array(cfg.robot.q_home_rad)
    down = np.diag([1.0, -1.0, -1.0])
    for T_ff, p, yaw in ((nominal_T_flange_camera(cfg.camera), (0.55, 0.04, 0.40), 0.3),
                         (nominal_T_flange_pegtip(cfg.scene.peg), (0.58, -0.04, 0.06), -0.3)):
        T = np.eye(4)
        c, s = np.cos(yaw), np.sin(yaw)
        T[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]) @ down
        T[:3, 3] = p
        res = ik(model, T, q0, T_ff)
        assert res.converged
        np.testing.assert_allclose(model.fk(res.q, T_ff), T, atol=1e-4)
        assert np.all(res.q >= model.q_min_rad) and np.all(res.q <= model.q_max_rad)
