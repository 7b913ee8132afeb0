"""The compiled model terms (`chain`) against pinocchio, and the insertion's fused period
(`_period`) against the documented equation functions it is made of."""

from __future__ import annotations

import numpy as np
import pytest

from peghole_cli.config import Config
from peghole_cli.control.admittance import (
    AdmittanceFilter,
    analytic_wrench,
    euler_rate_matrix,
    euler_xyz,
)
from peghole_cli.control.chain import SerialChain, chain_terms
from peghole_cli.control.fastlimit import FastRateLimiter
from peghole_cli.control.filters import LowPass, wrench_dead_zone
from peghole_cli.control.insertion import (
    InsertionController,
    InsertionGains,
    analytic_jacobian,
    inversion_velocity,
)
from peghole_cli.control.model import PandaModel
from peghole_cli.control.observer import MomentumObserver, wrench_estimate
from peghole_cli.control.trajectory import Quintic, SpeedCappedPath
from peghole_cli.interfaces import RobotMode, RobotState
from peghole_cli.scene.tool import nominal_T_flange_pegtip

CFG = Config()
T_FP = nominal_T_flange_pegtip(CFG.scene.peg)


@pytest.fixture(scope="module")
def model():
    return PandaModel.from_config(CFG)


def test_chain_terms_equal_pinocchio(model):
    chain = SerialChain.from_pinocchio(model.model, model.flange_id)
    rng = np.random.default_rng(7)
    Tf, Tp, J, M, Ctdq, g = np.eye(4), np.eye(4), np.zeros((6, 7)), np.zeros((7, 7)), \
        np.zeros(7), np.zeros(7)
    for _ in range(20):
        q = rng.uniform(model.q_min_rad, model.q_max_rad)
        dq = rng.normal(size=7) * 2.0
        chain_terms(q, dq, *chain.arrays(), T_FP, Tf, Tp, J, M, Ctdq, g, True)
        np.testing.assert_allclose(Tf, model.fk_flange(q), atol=1e-13)
        np.testing.assert_allclose(Tp, model.fk(q, T_FP), atol=1e-13)
        np.testing.assert_allclose(J, model.jacobian(q, T_FP), atol=1e-13)
        np.testing.assert_allclose(M, model.mass_matrix(q), atol=1e-12)
        np.testing.assert_allclose(g, model.gravity(q), atol=1e-11)
        C = model.coriolis_matrix(q, dq)
        np.testing.assert_allclose(Ctdq, C.T @ dq, atol=1e-12)
        # and C dq is the inverse dynamics' velocity term, so the pair is consistent
        np.testing.assert_allclose(C @ dq + g, model.inverse_dynamics(q, dq, np.zeros(7)),
                                   atol=1e-11)


def test_chain_rejects_a_model_that_is_not_a_revolute_serial_chain():
    import pinocchio as pin

    m = pin.Model()
    j = m.addJoint(0, pin.JointModelPX(), pin.SE3.Identity(), "slider")
    m.appendBodyToJoint(j, pin.Inertia.Random(), pin.SE3.Identity())
    f = m.addFrame(pin.Frame("tip", j, 0, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(ValueError, match="not a revolute"):
        SerialChain.from_pinocchio(m, f)


def _states(model, n, rng):
    """A smooth random joint motion with torques = gravity + a slowly varying 'contact'."""
    q0 = np.array(CFG.robot.q_home_rad)
    out = []
    for k in range(n):
        t = k * 1e-3
        q = q0 + 0.004 * np.sin(2.0 * t + np.arange(7))
        dq = 0.008 * np.cos(2.0 * t + np.arange(7))
        f = np.r_[6.0 * np.sin(3.0 * t), 5.0, 4.0 * np.cos(2.0 * t), 0.0, 0.0, 0.0]  # on the tip
        tau = (model.gravity(q) + 0.3 * np.sin(5.0 * t + np.arange(7) * 0.7)
               + rng.normal(size=7) * 0.05 - model.jacobian(q, T_FP).T @ f)
        out.append(RobotState(time_ns=int(t * 1e9), q=q, dq=dq, tau_J=tau, dq_d=dq,
                              O_T_EE=model.fk_flange(q), robot_mode=RobotMode.MOVE))
    return out


def test_fused_insertion_period_equals_the_equation_functions(model):
    """`InsertionController` (one compiled call a period) against the same law written with the
    public functions of `observer`, `filters`, `admittance`, `trajectory`, `limits` and
    pinocchio's model terms, period by period."""
    gains = InsertionGains.from_config(CFG.insert)
    q0 = np.array(CFG.robot.q_home_rad)
    T0 = model.fk(q0, T_FP)
    T_h = T0 @ np.diag([1.0, -1.0, -1.0, 1.0])
    T_h[:3, 3] = T0[:3, 3] + 0.02 * T0[:3, 2]
    zones = [(-0.002, 0.004, 0.001), (-0.02, -0.015, 0.002)]
    ctl = InsertionController(model, T_FP, T_h, delta2_m=0.01, duration_s=1.0, gains=gains,
                              hold_s=0.05, speed_zones=zones, pause_force_N=(3.0, 10.0),
                              seat_z_m=-0.005, seat_force_N=3.0)
    R_h, o_h = T_h[:3, :3], T_h[:3, 3]
    obs = MomentumObserver(gains.K_o)
    lp = LowPass(gains.lowpass_cutoff_Hz)
    adm = AdmittanceFilter(gains.M_p, gains.D_p, gains.K_p)
    lim = FastRateLimiter()  # tested bit-identical to `limits.limit_rate` elsewhere
    path = R0 = None
    seated = False
    t = 0.0
    worst = {"dq": 0.0, "h_hat": 0.0, "x_r": 0.0}
    states = _states(model, 1500, np.random.default_rng(1))
    for st in states:
        cmd = ctl(st, 1e-3)
        # the reference implementation of the same period
        t += 1e-3
        T_tip = model.fk(st.q, T_FP)
        J = model.jacobian(st.q, T_FP)
        M, C, g = model.mass_matrix(st.q), model.coriolis_matrix(st.q, st.dq), model.gravity(st.q)
        if path is None:
            R0 = T_tip[:3, :3].copy()
            x0 = np.r_[R_h.T @ (T_tip[:3, 3] - o_h), euler_xyz(R0.T @ T_tip[:3, :3])]
            path = SpeedCappedPath(Quintic(x0, np.r_[0.0, 0.0, -0.01, 0.0, 0.0, 0.0], 1.0), 2,
                                   zones)
            lp.reset(np.zeros(6))
            lim.reset(st.dq_d)
            obs.reset(M, st.dq)
        tau_e = obs.update(st.tau_J, M, C, g, st.dq, 1e-3)
        h_hat = wrench_estimate(J, tau_e)
        h_f = lp(np.r_[R_h.T @ h_hat[:3], R0.T @ h_hat[3:]])
        h_dz = wrench_dead_zone(h_f, gains.dead_zone_force_N, gains.dead_zone_moment_Nm)
        x = np.r_[R_h.T @ (T_tip[:3, 3] - o_h), euler_xyz(R0.T @ T_tip[:3, :3])]
        T_phi = euler_rate_matrix(x[3:])
        scale = min(1.0, max(0.0, (10.0 - np.linalg.norm(h_f[:3])) / 7.0))
        x_d, dx_d = path.step(1e-3, x[2], scale)
        seated = seated or (x[2] <= -0.005 and abs(h_f[2]) >= 3.0)
        Dx, dDx = adm.step(analytic_wrench(h_dz, T_phi))
        x_r, dx_r = x_d - Dx, dx_d - dDx
        J_A = analytic_jacobian(J, R_h, R0, T_phi)
        dq = lim(inversion_velocity(J_A, dx_r, x_r, x, gains.Lambda))
        if ctl.stopping:
            break  # the reference has no reflexes/ending: compare the running periods only
        lg = ctl.log()
        worst["dq"] = max(worst["dq"], np.abs(cmd.dq - dq).max())
        worst["h_hat"] = max(worst["h_hat"], np.abs(lg["h_hat"][-1] - h_hat).max())
        worst["x_r"] = max(worst["x_r"], np.abs(lg["x_r"][-1] - x_r).max())
        assert ctl.seated == seated
    assert len(ctl.log()["t_s"]) > 1000, ctl.reflex
    assert np.abs(ctl.log()["h_dead_zone"]).max() > 1.0, "and wrenches beyond the dead zone"
    assert worst["dq"] < 1e-9 and worst["h_hat"] < 1e-9 and worst["x_r"] < 1e-12, worst


def test_compiled_path_step_equals_speed_capped_path():
    from peghole_cli.control._period import path_step

    q = Quintic(np.array([0.0, 0.001, 0.03, 0.0, 0.0, 0.0]), np.array([0.0, 0.0, -0.01, 0, 0, 0]),
                3.0)
    zones = [(-0.002, 0.002, 0.001), (-0.01, -0.006, 0.002)]
    ref = SpeedCappedPath(q, 2, zones)
    Z = np.zeros((4, 3))
    Z[:2] = zones
    state, lx, lv = np.array([0.0, 1.0]), np.zeros(6), np.zeros(6)
    has = False
    x, v = np.zeros(6), np.zeros(6)
    rng = np.random.default_rng(0)
    for k in range(6000):
        c = None if k % 3 else float(rng.uniform(-0.012, 0.03))
        scale = float(rng.uniform(0.0, 1.0)) if k % 7 == 0 else 1.0
        xr, vr = ref.step(1e-3, c, scale)
        coord = lx[2] if (c is None and has) else (c if c is not None else q.start[2])
        has = path_step(q.start, q.goal, 3.0, 2, Z, 2, ref.ramp_s, state, lx, lv, has, 1e-3,
                        coord, scale, x, v)
        np.testing.assert_allclose(x, xr, rtol=0, atol=1e-15)
        np.testing.assert_allclose(v, vr, rtol=0, atol=1e-15)
    assert ref.done and state[0] == 3.0


class _ReferenceApproach:
    """The approach period written with the `clik` functions and pinocchio (the law of
    `ApproachController`, kept here as the reference of its compiled period)."""

    def __init__(self, model, a_insert, waypoints, k, K, x_hole, k_finger, q7_range):
        from peghole_cli.control.fastlimit import FastRateLimiter

        self.model, self.a, self.k, self.K = model, a_insert, k, np.asarray(K, float)
        self.waypoints, self.x_hole, self.k_finger, self.q7_range = waypoints, x_hole, k_finger, q7_range
        self.limiter = FastRateLimiter()
        self.segments, self.t, self.sign, self.sigma3 = [], 0.0, 0.0, 0.0

    def __call__(self, st, dt):
        from peghole_cli.control import clik

        self.t += dt
        T = self.model.fk(st.q, T_FP)
        J = self.model.jacobian(st.q, T_FP)
        p_tip, a_p, y_p = T[:3, 3], T[:3, 2], T[:3, 1]
        if not self.segments:
            self.limiter.reset(st.dq_d)
            t0, p0 = 0.0, p_tip.copy()
            for p, D in self.waypoints:
                self.segments.append((t0, Quintic(p0, p, D)))
                t0, p0 = t0 + D, p
        sigma1 = clik.alignment_error(self.a, a_p)
        p_d, dp_d = self.waypoints[-1][0], np.zeros(3)
        for t0, seg in self.segments:
            if self.t < t0 + seg.duration_s:
                p_d, dp_d, _ = seg.evaluate(self.t - t0)
                break
        J1 = clik.alignment_jacobian(self.a, a_p, J[3:])
        dq = clik.task_priority_velocity(sigma1, J1, J[:3], p_d, dp_d, p_tip, self.k, self.K)
        axis_sign = 1.0 if a_p @ J[3:, 6] >= 0.0 else -1.0
        choice = clik.choose_finger_direction(y_p, a_p, self.x_hole, st.q[6], axis_sign,
                                              *self.q7_range, prefer=self.sign)
        if choice is not None:
            d, self.sign = choice
            self.sigma3 = clik.finger_angle(y_p, a_p, d)
            J3 = clik.finger_angle_jacobian(a_p, J[3:])
            dq = dq + clik.tertiary_velocity(J1, J[:3], self.sigma3, J3, self.k_finger)
        return self.limiter(dq), sigma1


def test_compiled_approach_period_equals_the_clik_functions(model):
    """`ApproachController` against eq. (6)-(8) + the finger task written with `clik`, on a
    kinematic simulation that turns the peg by 30 deg and moves it 10 cm, period by period."""
    from peghole_cli.control.approach import ApproachController
    from peghole_cli.limits import panda_limits

    q = np.array(CFG.robot.q_home_rad)
    T0 = model.fk(q, T_FP)
    a_ins = T0[:3, :3] @ np.array([np.sin(np.deg2rad(30.0)), 0.0, np.cos(np.deg2rad(30.0))])
    waypoints = [(T0[:3, 3] + np.array([0.05, 0.03, -0.05]), 1.5),
                 (T0[:3, 3] + np.array([0.06, 0.03, -0.08]), 0.8)]
    x_hole = T0[:3, 1] + 0.3 * T0[:3, 0]
    lim = panda_limits()
    q7 = (float(lim.position_min_rad[6]) + 0.1, float(lim.position_max_rad[6]) - 0.1)
    ctl = ApproachController(model, T_FP, a_ins, waypoints, k=8.0, K=(150.0, 150.0, 150.0),
                             x_hole=x_hole, k_finger=5.0, settle_timeout_s=0.5)
    ref = _ReferenceApproach(model, ctl.a_insert, ctl.waypoints, 8.0, (150.0,) * 3, x_hole, 5.0, q7)
    dq_d = np.zeros(7)
    worst = 0.0
    for _ in range(2300):  # through both segments (2.3 s), before the settle phase ends
        st = RobotState(time_ns=0, q=q, dq=dq_d, tau_J=np.zeros(7), dq_d=dq_d,
                        O_T_EE=model.fk_flange(q), robot_mode=RobotMode.MOVE)
        cmd = ctl(st, 1e-3)
        dq_ref, sigma1 = ref(st, 1e-3)
        assert ctl.sigma1 == pytest.approx(sigma1, rel=1e-9, abs=1e-15)
        assert ctl.sigma3 == pytest.approx(ref.sigma3, rel=1e-9, abs=1e-12)
        worst = max(worst, np.abs(cmd.dq - dq_ref).max())
        if ctl.n == 1:
            sigma3_first = ctl.sigma3
        q = q + 1e-3 * cmd.dq
        dq_d = cmd.dq
    assert worst < 1e-9, worst
    assert ctl.sigma1 < 1e-6 and abs(ctl.sigma3) < 0.01  # it did align and turn the fingers
    assert ctl.position_error_m < 1e-3 and abs(sigma3_first) > 0.1


def test_sym_eig_and_null_projector():
    from peghole_cli.control._period import null_projector, sym_eig

    rng = np.random.default_rng(2)
    for n in (3, 4, 6):
        A = rng.normal(size=(n, n))
        A = A + A.T
        w, V = sym_eig(A)
        np.testing.assert_allclose(np.sort(w), np.linalg.eigvalsh(A), atol=1e-12)
        np.testing.assert_allclose(V @ np.diag(w) @ V.T, A, atol=1e-12)
    J = rng.normal(size=(4, 7))
    J[0] *= 1e-8  # a nearly vanishing row (the aligned primary task): dropped as by pinv
    for rc in (1e-6, 1e-10):
        np.testing.assert_allclose(null_projector(J, rc),
                                   np.eye(7) - np.linalg.pinv(J, rcond=rc) @ J, atol=1e-8)
