"""Momentum observer (eqs. 9-12), wrench filters and the admittance filter (eqs. 13-14)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from peghole_cli.config import Config
from peghole_cli.control.admittance import (
    AdmittanceFilter,
    analytic_wrench,
    euler_rate_matrix,
    euler_xyz,
    euler_xyz_matrix,
    reference_pose,
)
from peghole_cli.control.filters import LowPass, dead_zone, wrench_dead_zone
from peghole_cli.control.limits import RateLimiter
from peghole_cli.control.model import PandaModel
from peghole_cli.control.modelsim import ModelRobot
from peghole_cli.control.observer import MomentumObserver, wrench_estimate
from peghole_cli.interfaces import JointVelocities
from peghole_cli.scene.tool import nominal_T_flange_pegtip

CFG = Config()
Q_HOME = np.array(CFG.robot.q_home_rad)
T_FP = nominal_T_flange_pegtip(CFG.scene.peg)
# Table I's gains (K_o dt << 1, where the discrete observer is eq. (11) sampled to < 2 %); the
# default config's are 10x higher (see InsertConfig.K_o), where the 1 ms step shows by ~3 %.
K_O = np.array((10, 10, 10, 10, 15, 15, 15), dtype=float)
SUBSTEPS = 10


@pytest.fixture(scope="module")
def model():
    return PandaModel.from_config(CFG)


def _run_observer(model, h_true, t_on, t_end, *, moving):
    """Dynamic model plant (M ddq + C dq + g = tau_J + J^T h, by ABA) with the observer fed tau_J."""
    q0 = Q_HOME + np.array([0.1, 0.2, -0.1, 0.3, 0.1, -0.2, 0.0])
    wrench = lambda t, q: h_true if t >= t_on else np.zeros(6)  # noqa: E731
    robot = ModelRobot(model, q0, dynamic=True, wrench=wrench, T_flange_wrench=T_FP, substeps=SUBSTEPS)
    obs = MomentumObserver(K_O)
    lim = RateLimiter()
    log = {"t": [], "r": [], "tau_e": [], "h_hat": []}

    def cb(state, period):
        t = state.time_ns * 1e-9
        q, dq = state.q, state.dq
        r = obs.update(state.tau_J, model.mass_matrix(q), model.coriolis_matrix(q, dq),
                       model.gravity(q), dq, period)
        J = model.jacobian(q, T_FP)
        log["t"].append(t)
        log["r"].append(r.copy())
        log["tau_e"].append(J.T @ wrench(t, q))
        log["h_hat"].append(wrench_estimate(J, r))
        # Hold position (or sweep joint 1 and 4) through the velocity loop.
        q_ref = q0 + (0.15 * np.sin(2 * t) * np.array([1, 0, 0, 1, 0, 0, 1]) if moving else 0.0)
        dq_ref = 0.3 * np.cos(2 * t) * np.array([1, 0, 0, 1, 0, 0, 1]) if moving else 0.0
        cmd = lim(dq_ref + 20.0 * (q_ref - q))
        if t >= t_end:
            return JointVelocities.finished(cmd)
        return JointVelocities(cmd)

    robot.control_joint_velocities(cb)
    return {k: np.array(v) for k, v in log.items()}


def test_observer_has_the_first_order_dynamics_of_eq11(model):
    h = np.array([6.0, -4.0, 10.0, 0.4, -0.3, 0.2])
    t_on = 0.2
    log = _run_observer(model, h, t_on, 1.5, moving=False)
    t, r, tau_e = log["t"], log["r"], log["tau_e"]
    on = t >= t_on + 1e-9
    tau = t[on] - t_on
    expected = tau_e[on] * (1.0 - np.exp(-K_O * tau[:, None]))  # eq. (11) from zero
    scale = np.abs(tau_e[on]).max(axis=0)
    err = np.abs(r[on] - expected).max(axis=0) / scale
    assert err.max() < 0.02, err
    # Before contact the estimate is ~0; after 10 time constants the wrench is recovered (eq. 12).
    assert np.abs(r[~on]).max() < 1e-3 * np.abs(tau_e[on]).max()
    np.testing.assert_allclose(log["h_hat"][-1], h, rtol=0, atol=0.01 * np.abs(h).max())
    # Time constant 1/K_o per joint: at tau = 1/K_o the estimate is 1 - 1/e of the torque.
    for j in (0, 5):
        i = np.argmin(np.abs(tau - 1.0 / K_O[j]))
        np.testing.assert_allclose(r[on][i, j] / tau_e[on][i, j], 1 - np.exp(-1), atol=0.01)


def test_observer_is_insensitive_to_motion(model):
    """While the arm sweeps (so M(q), C^T dq and g(q) all vary), the estimate still obeys eq. (11):
    it is the first-order-filtered tau_e = J^T h, with no dynamics leaking in."""
    h = np.array([0.0, 5.0, -8.0, 0.0, 0.2, 0.0])
    log = _run_observer(model, h, 0.0, 2.0, moving=True)
    tau_e, r = log["tau_e"], log["r"]
    filt = np.zeros(7)
    expected = []
    for te in tau_e:          # eq. (11) integrated exactly over each 1 ms sample
        expected.append(filt.copy())
        filt = te + (filt - te) * np.exp(-K_O * 1e-3)
    late = log["t"] > 0.5
    err = np.abs(r[late] - np.array(expected)[late]).max()
    swing = np.abs(np.diff(tau_e[late], axis=0)).sum(axis=0).max()
    assert swing > 0.4                 # tau_e really changes while moving [N m]
    assert err < 0.03, err             # [N m]
    # The wrench estimate lags but stays close to h.
    assert np.abs(log["h_hat"][late] - h).max() < 0.6


@given(st.floats(-20, 20), st.floats(0.0, 5.0))
@settings(max_examples=100, deadline=None)
def test_dead_zone_is_continuous_and_subtracts_the_threshold(x, thr):
    y = dead_zone(np.array([x]), thr)[0]
    if abs(x) <= thr:
        assert y == 0.0
    else:
        assert y == pytest.approx(np.sign(x) * (abs(x) - thr))
    eps = 1e-7
    assert abs(dead_zone(np.array([x + eps]), thr)[0] - y) <= eps + 1e-12


def test_wrench_dead_zone_thresholds():
    h = np.array([2.9, -3.5, 10.0, 0.5, -1.5, 1.0])
    np.testing.assert_allclose(wrench_dead_zone(h, 3.0, 1.0), [0, -0.5, 7.0, 0, -0.5, 0.0])
    # Continuity across the threshold: a sweep has no jumps larger than the input step.
    xs = np.linspace(-6, 6, 12001)
    ys = np.array([wrench_dead_zone(np.full(6, x), 3.0, 1.0) for x in xs])
    assert np.abs(np.diff(ys, axis=0)).max() <= (xs[1] - xs[0]) * (1 + 1e-9)


def test_lowpass_step_response():
    lp = LowPass(20.0, 1e-3)
    lp.reset(np.zeros(6))
    y = [lp(np.ones(6))[0] for _ in range(200)]
    tau = 1.0 / (2 * np.pi * 20.0)
    np.testing.assert_allclose(y[int(round(tau / 1e-3)) - 1], 1 - np.exp(-1), atol=0.02)
    assert y[-1] > 0.999


def test_euler_xyz_roundtrip_and_rate_matrix():
    rng = np.random.default_rng(0)
    for _ in range(20):
        phi = rng.uniform(-1.2, 1.2, 3)
        R = euler_xyz_matrix(phi)
        np.testing.assert_allclose(euler_xyz(R), phi, atol=1e-12)
        # w = T(phi) dphi: compare with the finite-difference angular velocity of R(phi(t)).
        dphi = rng.normal(size=3)
        h = 1e-6
        dR = (euler_xyz_matrix(phi + h * dphi) - euler_xyz_matrix(phi - h * dphi)) / (2 * h)
        W = dR @ R.T
        w = np.array([W[2, 1], W[0, 2], W[1, 0]])
        np.testing.assert_allclose(euler_rate_matrix(phi) @ dphi, w, atol=1e-7)
    T0 = euler_rate_matrix(np.zeros(3))
    np.testing.assert_allclose(T0, np.eye(3))
    h = np.arange(6.0)
    np.testing.assert_allclose(analytic_wrench(h, T0), h)


def _table1_filter(dt=1e-3):
    c = CFG.insert
    return AdmittanceFilter(np.array(c.M_p), np.array(c.D_p), np.array(c.K_p), dt)


def test_admittance_follows_xd_with_zero_input():
    adm = _table1_filter()
    x_d = np.array([0.01, -0.02, 0.03, 0.0, 0.01, 0.0])
    for _ in range(500):
        dx, ddx = adm.step(np.zeros(6))
        x_r, dx_r = reference_pose(x_d, np.zeros(6), dx, ddx)
    np.testing.assert_array_equal(x_r, x_d)
    np.testing.assert_array_equal(dx_r, 0.0)


def test_admittance_yields_to_a_constant_wrench_by_Kp_inverse():
    c = CFG.insert
    K = np.array(c.K_p)
    h = np.array([3.0, -2.0, 6.0, 0.1, -0.05, 0.02])
    # Translation at the 1 ms period for 120 s (slowest pole K/D = 0.09 1/s: e^-10.8).
    adm = _table1_filter(1e-3)
    for _ in range(120_000):
        dx, _ = adm.step(h)
    x_r, _ = reference_pose(np.zeros(6), np.zeros(6), dx, np.zeros(6))
    np.testing.assert_allclose(x_r[:3], h[:3] / K[:3], rtol=1e-4)
    # Rotation: slowest pole K/D = 0.006 1/s; the exact discretisation allows a 0.1 s step.
    adm = _table1_filter(0.1)
    for _ in range(30_000):
        dx, _ = adm.step(h)
    np.testing.assert_allclose(-dx, h / K, rtol=1e-4)
    # The 1 ms and 0.1 s discretisations agree (exact zero-order hold).
    a1, a2 = _table1_filter(1e-3), _table1_filter(0.1)
    for _ in range(2000):
        d1, _ = a1.step(h)
    for _ in range(20):
        d2, _ = a2.step(h)
    np.testing.assert_allclose(d1, d2, rtol=1e-9, atol=1e-15)


def test_admittance_transient_matches_second_order_ode():
    """Compare one axis with a fine explicit integration of M a + D v + K x = -h."""
    m, d, k = 10.0, 500.0, 45.0
    adm = AdmittanceFilter(np.full(6, m), np.full(6, d), np.full(6, k), 1e-3)
    x = v = 0.0
    h = 4.0
    for _i in range(2000):
        dx, ddx = adm.step(np.full(6, h))
        for _ in range(100):
            a = (-h - d * v - k * x) / m
            v += 1e-5 * a
            x += 1e-5 * v
    np.testing.assert_allclose(dx[0], x, rtol=1e-3)
    np.testing.assert_allclose(ddx[0], v, rtol=1e-3)
