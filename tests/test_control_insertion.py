"""The insertion controller (eqs. 9-15) on the model-only dynamic plant, and its reference path."""

from __future__ import annotations

import numpy as np
import pytest

from peghole_cli.config import Config
from peghole_cli.control.insertion import InsertionController, InsertionGains
from peghole_cli.control.model import PandaModel
from peghole_cli.control.modelsim import ModelRobot
from peghole_cli.control.trajectory import Quintic, SpeedCappedPath
from peghole_cli.scene.tool import nominal_T_flange_pegtip

CFG = Config()
T_FP = nominal_T_flange_pegtip(CFG.scene.peg)


def test_speed_capped_path_caps_zone_speed_and_pauses():
    q = Quintic(np.array([0.0, 0.0, 0.03]), np.array([0.0, 0.0, -0.03]), 4.0)
    path = SpeedCappedPath(q, 2, [(-0.002, 0.002, 0.001)], ramp_s=0.0)
    zs, vs = [], []
    while not path.done:
        x, v = path.step(1e-3)
        zs.append(x[2])
        vs.append(v[2])
    zs, vs = np.array(zs), np.array(vs)
    inside = np.abs(zs) < 0.0019
    assert np.abs(vs[inside]).max() <= 0.001 * (1 + 1e-4)
    assert np.abs(vs[~inside]).max() > 0.01           # unchanged outside: ~1.875 * 60 mm / 4 s
    assert zs[-1] == pytest.approx(-0.03)
    assert len(zs) * 1e-3 > 4.0 + 0.004 / 0.001 * 0.9  # ~4 mm crossed at 1 mm/s
    # With a ramp the reference velocity never steps (|dv| per 1 ms stays tiny).
    ramped = SpeedCappedPath(q, 2, [(-0.002, 0.002, 0.001)], ramp_s=0.2)
    vr = []
    while not ramped.done:
        vr.append(ramped.step(1e-3)[1][2])
    assert np.abs(np.diff(vr)).max() < 2e-4
    assert np.abs(np.diff(vs)).max() > 5e-3  # whereas without a ramp it does
    paused = SpeedCappedPath(q, 2, [], ramp_s=0.0)
    x0, _ = paused.step(1e-3, scale=0.0)
    x1, v1 = paused.step(1.0, scale=0.0)
    np.testing.assert_array_equal(x0, x1)
    np.testing.assert_array_equal(v1, 0.0)


@pytest.fixture(scope="module")
def model():
    return PandaModel.from_config(CFG)


def _hole_below_tip(model, q0, depth_m=0.03):
    T = model.fk(q0, T_FP)
    T_h = T @ np.diag([1.0, -1.0, -1.0, 1.0])  # a_h = -a_p, x_h = x_p
    T_h[:3, 3] = T[:3, 3] + depth_m * T[:3, 2]
    return T_h


def _run(model, wrench=None, duration_s=3.0, hold_s=1.5):
    q0 = np.array(CFG.robot.q_home_rad)
    T_h = _hole_below_tip(model, q0)
    robot = ModelRobot(model, q0, dynamic=True, wrench=wrench, T_flange_wrench=T_FP, substeps=5)
    ctl = InsertionController(model, T_FP, T_h, delta2_m=0.01, duration_s=duration_s,
                              gains=InsertionGains.from_config(CFG.insert), hold_s=hold_s)
    final = robot.control_joint_velocities(ctl)
    return ctl, ctl.log(), final, T_h


def test_free_motion_tracks_the_quintic_to_P2(model):
    ctl, log, final, T_h = _run(model)
    assert not ctl.reflex
    # No contact: the observer sees nothing above the dead zone, so x_r = x_d ...
    assert np.abs(log["h_dead_zone"]).max() == 0.0
    assert np.abs(log["h_hat"][:, :3]).max() < 0.5
    np.testing.assert_allclose(log["x_r"], log["x_d"], atol=1e-12)
    # ... and eq. (15) tracks it (the velocity loop lags a little).
    assert np.abs(log["x"][:, :3] - log["x_d"][:, :3]).max() < 2e-4
    p_end = (final.O_T_EE @ T_FP)[:3, 3]
    np.testing.assert_allclose(p_end, T_h[:3, 3] - 0.01 * T_h[:3, 2], atol=5e-5)
    np.testing.assert_array_equal(final.dq_d, 0.0)


def test_constant_lateral_wrench_makes_the_reference_yield(model):
    """3.6 N along the hole's x axis on the tip: the estimate finds it, the dead zone removes 3 N,
    and the admittance moves x_r along the force (Table I: K = 45 N/m, so it creeps at ~1 mm/s)."""
    f = 3.6

    def wrench(t, q):
        T_h = _hole_below_tip(model, np.array(CFG.robot.q_home_rad))
        return np.r_[f * T_h[:3, 0], 0, 0, 0]

    ctl, log, _, _ = _run(model, wrench, duration_s=2.0, hold_s=3.0)
    assert not ctl.reflex
    h_task_x = log["h_filtered"][-1, 0]
    assert h_task_x == pytest.approx(f, rel=0.03)
    dev = log["x_r"][:, 0] - log["x_d"][:, 0]
    K, D = CFG.insert.K_p[0], CFG.insert.D_p[0]
    assert dev[-1] > 0.0
    # Overdamped: after t the deflection is at most (f - 3) t / D and at most (f - 3) / K.
    t = log["t_s"][-1]
    assert dev[-1] <= min((f - 3.0) * t / D, (f - 3.0) / K) + 1e-6
    assert dev[-1] > 0.5 * (f - 3.0) / D * (t - 1.0)
    # The robot follows the yielding reference (eq. 15).
    assert abs(log["x"][-1, 0] - log["x_r"][-1, 0]) < 1e-4


def test_fast_rate_limiter_is_bit_identical_to_limit_rate():
    from peghole_cli.control.fastlimit import FastRateLimiter
    from peghole_cli.control.limits import RateLimiter

    a, b = RateLimiter(), FastRateLimiter()
    rng = np.random.default_rng(0)
    for _ in range(2000):
        c = rng.normal(size=7) * rng.choice([1e-3, 0.1, 3.0])
        np.testing.assert_array_equal(a(c), b(c))


def test_fused_act_safety_limit_kernel_equals_its_parts():
    """`insertion_act_limited` = eq. (13)-(15) + the reflex checks + the rate limiter towards that
    command (or towards zero when stopping), bit for bit."""
    from peghole_cli.control import _kernels as K
    from peghole_cli.control.admittance import AdmittanceFilter
    from peghole_cli.control.fastlimit import FastRateLimiter

    rng = np.random.default_rng(3)
    gains = dict(M_p=np.full(6, 10.0), D_p=np.full(6, 500.0), K_p=np.full(6, 45.0))
    a1, a2 = AdmittanceFilter(**gains), AdmittanceFilter(**gains)
    l1, l2 = FastRateLimiter(), FastRateLimiter()
    R_h, R0 = np.eye(3), np.eye(3)
    limits = (40.0, 4.0, 0.01, -0.04, 0.04, np.deg2rad(10.0))
    codes = set()
    for k in range(400):
        h_dz, h_hat = rng.normal(size=6), rng.normal(size=6) * (30 if k % 7 == 0 else 1)
        x, x_d, dx_d = rng.normal(size=6) * 1e-3, rng.normal(size=6) * 1e-3, rng.normal(size=6) * 1e-3
        J, T_phi = rng.normal(size=(6, 7)), np.eye(3) + 0.01 * rng.normal(size=(3, 3))
        check, stop = k % 5 != 4, k % 11 == 0
        xr1, xr2 = np.zeros(6), np.zeros(6)
        dq = K.insertion_act(True, h_dz, T_phi, *a1._a, *a1._b, a1.dx, a1.ddx, x_d, dx_d, x, J,
                             R_h, R0, np.full(6, 150.0), 1e-6, xr1)
        code, value = K.insertion_safety(h_hat, x, *limits) if check else (0, 0.0)
        ref = l1(np.zeros(7) if (code or stop or not check) else dq)
        got, code2, value2 = K.insertion_act_limited(
            True, h_dz, T_phi, *a2._a, *a2._b, a2.dx, a2.ddx, x_d, dx_d, x, J, R_h, R0,
            np.full(6, 150.0), 1e-6, xr2, check, stop, h_hat, *limits, l2.dq_last, l2.ddq_last,
            l2._J, l2._A, l2._V, l2.dt_s)
        codes.add(code)
        np.testing.assert_array_equal(got, ref)
        np.testing.assert_array_equal(xr1, xr2)
        np.testing.assert_array_equal(l1.ddq_last, l2.ddq_last)
        assert (code, value) == (code2, value2)
    assert {0, 1} <= codes


@pytest.mark.parametrize("case", ["force", "timeout"])
def test_reflex_and_timeout_stop_the_motion_with_a_message(model, case):
    """A 60 N push on the tip trips the force reflex (limit 40 N); a 0.3 s limit on a 2 s motion
    trips the timeout. Either way the command ramps to zero and the motion ends."""
    q0 = np.array(CFG.robot.q_home_rad)
    T_h = _hole_below_tip(model, q0)
    wrench = (lambda t, q: np.r_[0.0, 0.0, 60.0 * min(1.0, t / 0.2), 0, 0, 0]) \
        if case == "force" else None
    robot = ModelRobot(model, q0, dynamic=True, wrench=wrench, T_flange_wrench=T_FP, substeps=5)
    ctl = InsertionController(model, T_FP, T_h, delta2_m=0.01, duration_s=2.0,
                              gains=InsertionGains.from_config(CFG.insert), hold_s=0.5,
                              max_duration_s=0.3 if case == "timeout" else 120.0)
    final = robot.control_joint_velocities(ctl)
    expected = "force reflex: |f_hat|" if case == "force" else "timeout: the insertion took"
    assert ctl.reflex.startswith(expected), ctl.reflex
    assert ctl.stopping and ctl.t < 1.5
    np.testing.assert_array_equal(final.dq_d, 0.0)
    lg = ctl.log()
    if case == "force":
        assert np.linalg.norm(lg["h_hat"][-1, :3]) > 20.0  # it was the estimate that tripped it
