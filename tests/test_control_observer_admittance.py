"""Momentum observer (eqs. 9-12), wrench filters and the admittance filter (eqs. 13-14)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from peghole_cli.config import Config
from peghole_cli.control import _kernels as K
from peghole_cli.control.admittance import (
    admittance_response,
    analytic_wrench,
    euler_rate_matrix,
    euler_xyz,
    euler_xyz_matrix,
    zoh_coefficients,
)
from peghole_cli.control.filters import lowpass, lowpass_alpha, wrench_dead_zone
from peghole_cli.control.limits import RateLimiter
from peghole_cli.control.model import PandaModel
from peghole_cli.control.observer import MomentumObserver, wrench_estimate
from peghole_cli.interfaces import JointVelocities
from peghole_cli.scene.tool import nominal_T_flange_pegtip
from tests.model_robot import ModelRobot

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
    """Dynamic model plant (M ddq + C dq + g = tau_J + J^T h, by ABA), the observer fed tau_J."""
    q0 = Q_HOME + np.array([0.1, 0.2, -0.1, 0.3, 0.1, -0.2, 0.0])
    wrench = lambda t, q: h_true if t >= t_on else np.zeros(6)  # noqa: E731
    robot = ModelRobot(model, q0, dynamic=True, wrench=wrench, T_flange_wrench=T_FP,
                       substeps=SUBSTEPS)
    obs = MomentumObserver(K_O)
    lim = RateLimiter()
    log = {"t": [], "r": [], "tau_e": [], "h_hat": []}

    def cb(state, period):
        t = state.time_ns * 1e-9
        q, dq = state.q, state.dq
        M = model.mass_matrix(q)
        if period == 0.0:
            obs.reset(M, dq)
        r = obs.update(state.tau_J, M, model.coriolis_matrix(q, dq).T @ dq, model.gravity(q), dq,
                       period)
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


def test_observer_step_is_the_discrete_eq10_written_out(model):
    """One period of eq. (10) against its update written out with pinocchio's M, C and g."""
    rng = np.random.default_rng(8)
    obs = MomentumObserver(K_O)
    q, dq = Q_HOME.copy(), rng.normal(size=7) * 0.3
    obs.reset(model.mass_matrix(q), dq)
    nu0, integral, r, dt = model.mass_matrix(q) @ dq, np.zeros(7), np.zeros(7), 1e-3
    for _ in range(50):
        q = q + dt * dq
        dq = dq + rng.normal(size=7) * 0.01
        tau = rng.normal(size=7) * 5.0
        M, C, g = model.mass_matrix(q), model.coriolis_matrix(q, dq), model.gravity(q)
        integral = integral + dt * (tau + C.T @ dq - g + r)
        r = K_O * (M @ dq - nu0 - integral)
        np.testing.assert_allclose(obs.update(tau, M, C.T @ dq, g, dq, dt), r, rtol=1e-12,
                                   atol=1e-12)


def test_wrench_estimate_inverts_J_transpose(model):
    """Eq. (12): ``J^{+T} (J^T h) = h`` on a non-singular Jacobian (to the damping)."""
    J = model.jacobian(Q_HOME, T_FP)
    h = np.array([3.0, -2.0, 5.0, 0.2, -0.1, 0.3])
    np.testing.assert_allclose(wrench_estimate(J, J.T @ h), h, rtol=1e-3, atol=1e-4)
    np.testing.assert_allclose(wrench_estimate(J, J.T @ h, damping=0.0),
                               np.linalg.pinv(J.T) @ (J.T @ h), atol=1e-9)


@given(st.floats(-20, 20), st.floats(0.0, 5.0), st.floats(0.0, 5.0))
@settings(max_examples=100, deadline=None)
def test_dead_zone_is_continuous_and_subtracts_the_threshold(x, f_thr, m_thr):
    y = wrench_dead_zone(np.full(6, x), f_thr, m_thr)
    for yi, thr in zip(y, [f_thr] * 3 + [m_thr] * 3, strict=True):
        if abs(x) <= thr:
            assert yi == 0.0
        else:
            assert yi == pytest.approx(np.sign(x) * (abs(x) - thr))
    eps = 1e-7
    assert np.abs(wrench_dead_zone(np.full(6, x + eps), f_thr, m_thr) - y).max() <= eps + 1e-12


def test_wrench_dead_zone_thresholds():
    h = np.array([2.9, -3.5, 10.0, 0.5, -1.5, 1.0])
    np.testing.assert_allclose(wrench_dead_zone(h, 3.0, 1.0), [0, -0.5, 7.0, 0, -0.5, 0.0])


def test_lowpass_step_response_from_zero():
    """The pipeline's filter starts at zero: ``y_n = 1 - (1 - alpha)^n`` for a unit step, and
    ``alpha = 1 - exp(-2 pi f_c dt)`` samples the continuous first-order lag exactly."""
    alpha = lowpass_alpha(20.0, 1e-3)
    y = lowpass(np.ones((200, 6)), alpha)[:, 0]
    n = np.arange(1, 201)
    np.testing.assert_allclose(y, 1.0 - (1.0 - alpha) ** n, rtol=1e-12)
    np.testing.assert_allclose(y, 1.0 - np.exp(-2 * np.pi * 20.0 * n * 1e-3), rtol=1e-12)
    with pytest.raises(ValueError):
        lowpass_alpha(0.0, 1e-3)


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


def _table1(dt=1e-3):
    c = CFG.insert
    return zoh_coefficients(np.array(c.M_p), np.array(c.D_p), np.array(c.K_p), dt)


def test_admittance_zoh_is_scipys_discretisation():
    """The per-axis coefficients equal scipy.signal's ZOH discretisation of the state space
    ``d/dt [Dx; dDx] = [[0, 1], [-k/m, -d/m]] [Dx; dDx] + [0; 1/m] u``."""
    from scipy.signal import cont2discrete

    c = CFG.insert
    a, b = _table1()
    for i, (m, d, k) in enumerate(zip(c.M_p, c.D_p, c.K_p, strict=True)):
        A = np.array([[0.0, 1.0], [-k / m, -d / m]])
        B = np.array([[0.0], [1.0 / m]])
        Ad, Bd, *_ = cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), 1e-3, method="zoh")
        np.testing.assert_allclose([a[0, i], a[1, i], a[2, i]], [Ad[0, 0], Ad[0, 1], Bd[0, 0]],
                                   rtol=1e-10, atol=1e-15)
        np.testing.assert_allclose([b[0, i], b[1, i], b[2, i]], [Ad[1, 0], Ad[1, 1], Bd[1, 0]],
                                   rtol=1e-10, atol=1e-15)
    with pytest.raises(ValueError):
        zoh_coefficients(np.zeros(6), np.ones(6), np.ones(6), 1e-3)


def test_admittance_rests_with_zero_input():
    np.testing.assert_array_equal(admittance_response(np.zeros((500, 6)), *_table1()), 0.0)


def test_admittance_yields_to_a_constant_wrench_by_Kp_inverse():
    c = CFG.insert
    Kp = np.array(c.K_p)
    u = np.array([3.0, -2.0, 6.0, 0.1, -0.05, 0.02])
    # Translation at the 1 ms period for 120 s (slowest pole K/D = 0.09 1/s: e^-10.8).
    dx = admittance_response(np.tile(u, (120_000, 1)), *_table1(1e-3))[-1]
    np.testing.assert_allclose(dx[:3], u[:3] / Kp[:3], rtol=1e-4)
    # Rotation: slowest pole K/D = 0.006 1/s; the exact discretisation allows a 0.1 s step.
    dx = admittance_response(np.tile(u, (30_000, 1)), *_table1(0.1))[-1]
    np.testing.assert_allclose(dx, u / Kp, rtol=1e-4)
    # The 1 ms and 0.1 s discretisations agree (exact zero-order hold).
    d1 = admittance_response(np.tile(u, (2000, 1)), *_table1(1e-3))[-1]
    d2 = admittance_response(np.tile(u, (20, 1)), *_table1(0.1))[-1]
    np.testing.assert_allclose(d1, d2, rtol=1e-9, atol=1e-15)


def test_admittance_transient_matches_second_order_ode():
    """One axis against a fine explicit integration of M a + D v + K x = u."""
    m, d, k = 10.0, 500.0, 45.0
    a, b = zoh_coefficients(np.full(6, m), np.full(6, d), np.full(6, k), 1e-3)
    dx, ddx = np.zeros(6), np.zeros(6)
    x = v = 0.0
    u = 4.0
    for _i in range(2000):
        K.admittance_step(a, b, dx, ddx, np.full(6, u))
        for _ in range(100):
            acc = (u - d * v - k * x) / m
            v += 1e-5 * acc
            x += 1e-5 * v
    np.testing.assert_allclose(dx[0], x, rtol=1e-3)
    np.testing.assert_allclose(ddx[0], v, rtol=1e-3)
