"""The insertion controller (eqs. 9-15) on the model-only dynamic plant, and its reference path
(`_kernels.path_step`) against the quintic's closed form and the speed caps it promises."""

from __future__ import annotations

import numpy as np
import pytest

from peghole_cli.config import Config
from peghole_cli.control import _kernels as K
from peghole_cli.control.insertion import InsertionController, insertion_params
from peghole_cli.control.model import PandaModel
from peghole_cli.scene.tool import nominal_T_flange_pegtip
from tests.model_robot import ModelRobot

CFG = Config()
T_FP = nominal_T_flange_pegtip(CFG.scene.peg)


def _path(zones, ramp_s, T=4.0, scale=lambda i: 1.0, n_max=20000):
    """Run `path_step` on the quintic z: 0.03 -> -0.03 (coordinate: the reference's own z)."""
    start, goal = np.array([0.0, 0.0, 0.03]), np.array([0.0, 0.0, -0.03])
    Z = np.zeros((4, 3))
    Z[:len(zones)] = np.reshape(zones, (-1, 3))
    state, lx, lv = np.array([0.0, 1.0]), np.zeros(3), np.zeros(3)
    x, v = np.zeros(3), np.zeros(3)
    has, c, out = False, 0.03, []
    for i in range(n_max):
        has = K.path_step(start, goal, T, Z, len(zones), ramp_s, state, lx, lv, has, 1e-3, c,
                          scale(i), x, v)
        c = x[2]
        out.append((state[0], x[2], v[2]))
        if state[0] >= T:
            break
    return np.array(out)


def test_path_step_follows_the_quintic_and_caps_the_zone_speed():
    tau, z, v = _path([(-0.002, 0.002, 0.001)], 0.0).T
    # Closed form of the quintic at the path time tau: s(u) = 10u^3 - 15u^4 + 6u^5.
    u = tau / 4.0
    np.testing.assert_allclose(z, 0.03 - 0.06 * (10 * u**3 - 15 * u**4 + 6 * u**5), atol=1e-15)
    inside = np.abs(z) < 0.0019
    assert np.abs(v[inside]).max() <= 0.001 * (1 + 1e-4)
    assert np.abs(v[~inside]).max() > 0.01           # unchanged outside: ~1.875 * 60 mm / 4 s
    assert z[-1] == pytest.approx(-0.03)
    assert len(z) * 1e-3 > 4.0 + 0.004 / 0.001 * 0.9  # ~4 mm crossed at 1 mm/s
    # Without zones the path time is the time and v is the quintic's derivative.
    tau, z, v = _path([], 0.0).T
    np.testing.assert_allclose(tau, np.minimum(np.arange(1, len(tau) + 1) * 1e-3, 4.0), atol=1e-12)
    np.testing.assert_allclose(np.gradient(z, 1e-3)[5:-5], v[5:-5], atol=1e-6)


def test_path_step_ramps_the_rate_and_pauses():
    _, _, vr = _path([(-0.002, 0.002, 0.001)], 0.2).T
    _, _, vs = _path([(-0.002, 0.002, 0.001)], 0.0).T
    assert np.abs(np.diff(vr)).max() < 2e-4   # with a ramp the reference velocity never steps
    assert np.abs(np.diff(vs)).max() > 5e-3   # whereas without a ramp it does
    # scale 0 from the second period on: the reference stops where it is.
    tau, z, v = _path([], 0.0, scale=lambda i: 1.0 if i == 0 else 0.0, n_max=100).T
    assert np.all(z[1:] == z[1]) and np.all(v[1:] == 0.0)


@pytest.fixture(scope="module")
def model():
    return PandaModel.from_config(CFG)


def _hole_below_tip(model, q0, depth_m=0.03):
    T = model.fk(q0, T_FP)
    T_h = T @ np.diag([1.0, -1.0, -1.0, 1.0])  # a_h = -a_p, x_h = x_p
    T_h[:3, 3] = T[:3, 3] + depth_m * T[:3, 2]
    return T_h


def _controller(model, T_h, **update):
    """The plain paper controller: Table I-style gains of the config, no speed zones, no pause."""
    cfg = CFG.insert.model_copy(update={"delta2_m": 0.01, "contact_speed_m_s": 0.0,
                                        "seat_speed_m_s": 0.0, "pause_force_N": (0.0, 0.0),
                                        **update})
    return InsertionController(insertion_params(cfg, model, T_FP, T_h, CFG.scene.peg.length_m))


def _run(model, wrench=None, duration_s=3.0, hold_s=1.5, **update):
    q0 = np.array(CFG.robot.q_home_rad)
    T_h = _hole_below_tip(model, q0)
    robot = ModelRobot(model, q0, dynamic=True, wrench=wrench, T_flange_wrench=T_FP, substeps=5)
    ctl = _controller(model, T_h, duration_s=duration_s, hold_s=hold_s, **update)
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
    and the admittance moves x_r along the force (Table I: K = 45 N/m, so it creeps at ~1 mm/s).
    Untared: a wrench there from the start is, to the tare, indistinguishable from a model error
    (tests/test_model_error.py covers the tare)."""
    f = 3.6

    def wrench(t, q):
        T_h = _hole_below_tip(model, np.array(CFG.robot.q_home_rad))
        return np.r_[f * T_h[:3, 0], 0, 0, 0]

    ctl, log, _, _ = _run(model, wrench, duration_s=2.0, hold_s=3.0, tare=False)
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


@pytest.mark.parametrize("case", ["force", "timeout"])
def test_reflex_and_timeout_stop_the_motion_with_a_message(model, case):
    """A 60 N push on the tip trips the force reflex (limit 40 N); a 0.3 s limit on a 2 s motion
    trips the timeout. Either way the command ramps to zero and the motion ends."""
    q0 = np.array(CFG.robot.q_home_rad)
    T_h = _hole_below_tip(model, q0)
    wrench = (lambda t, q: np.r_[0.0, 0.0, 60.0 * min(1.0, t / 0.2), 0, 0, 0]) \
        if case == "force" else None
    robot = ModelRobot(model, q0, dynamic=True, wrench=wrench, T_flange_wrench=T_FP, substeps=5)
    ctl = _controller(model, T_h, duration_s=2.0, hold_s=0.5,
                      max_duration_s=0.3 if case == "timeout" else 120.0)
    final = robot.control_joint_velocities(ctl)
    expected = "force reflex: |f_hat|" if case == "force" else "timeout: the insertion took"
    assert ctl.reflex.startswith(expected), ctl.reflex
    assert ctl.stopping and ctl.t < 1.5
    np.testing.assert_array_equal(final.dq_d, 0.0)
    lg = ctl.log()
    if case == "force":
        assert np.linalg.norm(lg["h_hat"][-1, :3]) > 20.0  # it was the estimate that tripped it


def test_insertion_params_carry_the_config(model):
    """The constants the compiled period runs with are the config's, in the units it expects."""
    cfg = CFG.insert
    q0 = np.array(CFG.robot.q_home_rad)
    T_h = _hole_below_tip(model, q0)
    p = insertion_params(cfg, model, T_FP, T_h, CFG.scene.peg.length_m)[0]
    np.testing.assert_array_equal(p["K_o"], cfg.K_o)
    np.testing.assert_array_equal(p["Lambda"], cfg.Lambda)
    np.testing.assert_array_equal(p["R_h"], T_h[:3, :3])
    alpha = 1 - np.exp(-2 * np.pi * cfg.lowpass_cutoff_Hz * 1e-3)
    assert p["lowpass_alpha"] == pytest.approx(alpha)
    assert p["tilt_max"] == pytest.approx(np.radians(cfg.max_tilt_deg))
    assert p["seat_z"] == pytest.approx(-(CFG.scene.peg.length_m - cfg.seat_zone_m))
    assert (p["pause_lo"], p["pause_hi"]) == tuple(cfg.pause_force_N)
    above, below = cfg.rim_zone_m
    assert int(p["n_zones"]) == 2
    np.testing.assert_allclose(p["zones"][0], [-below, above, cfg.contact_speed_m_s])
    # a zone without a cap is left out
    off = cfg.model_copy(update={"seat_speed_m_s": 0.0})
    assert int(insertion_params(off, model, T_FP, T_h, 0.03)[0]["n_zones"]) == 1
    with pytest.raises(ValueError, match="K_o"):
        insertion_params(cfg.model_copy(update={"K_o": (1.0,) * 6}), model, T_FP, T_h, 0.03)
