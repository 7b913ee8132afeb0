"""Task-priority CLIK of the approach (eqs. 6-8): the kernels against closed forms, finite
differences and numpy's pseudo-inverse, and on a kinematic model simulation."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from peghole_cli.config import Config
from peghole_cli.control import _kernels as K
from peghole_cli.control.clik import (
    ALIGN_DAMPING,
    alignment_error,
    alignment_jacobian,
    task_priority_velocity,
)
from peghole_cli.control.model import PandaModel
from peghole_cli.control.trajectory import Quintic
from peghole_cli.scene.tool import nominal_T_flange_pegtip

CFG = Config()
Q_HOME = np.array(CFG.robot.q_home_rad)
T_FP = nominal_T_flange_pegtip(CFG.scene.peg)


@pytest.fixture(scope="module")
def model():
    return PandaModel.from_config(CFG)


def unit(v):
    v = np.asarray(v, float)
    return v / np.linalg.norm(v)


@given(st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 0.1),
       st.lists(st.floats(-1, 1), min_size=3, max_size=3).filter(lambda v: np.linalg.norm(v) > 0.1))
@settings(max_examples=50, deadline=None)
def test_alignment_error_properties(a, b):
    a, b = unit(a), unit(b)
    s = alignment_error(a, b)
    assert 0.0 <= s <= 4.0 + 1e-12
    np.testing.assert_allclose(s, 2.0 - 2.0 * a @ b, atol=1e-12)
    assert alignment_error(a, a) == 0.0


def test_alignment_jacobian_is_the_derivative_of_sigma1(model):
    rng = np.random.default_rng(3)
    a_h = unit([0.3, -0.2, -1.0])
    for _ in range(5):
        q = Q_HOME + rng.normal(scale=0.3, size=7)
        dq = rng.normal(size=7)
        J = model.jacobian(q, T_FP)
        a_p = model.fk(q, T_FP)[:3, 2]
        J1 = alignment_jacobian(a_h, a_p, J[3:])
        h = 1e-6
        s_plus = alignment_error(a_h, model.fk(q + h * dq, T_FP)[:3, 2])
        s_minus = alignment_error(a_h, model.fk(q - h * dq, T_FP)[:3, 2])
        np.testing.assert_allclose(J1 @ dq, (s_plus - s_minus) / (2 * h), rtol=1e-5, atol=1e-9)


def test_alignment_jacobian_is_eq7_written_out(model):
    rng = np.random.default_rng(4)
    for _ in range(5):
        a_h, a_p = unit(rng.normal(size=3)), unit(rng.normal(size=3))
        J_O = rng.normal(size=(3, 7))
        S = np.array([[0, -a_p[2], a_p[1]], [a_p[2], 0, -a_p[0]], [-a_p[1], a_p[0], 0]])
        np.testing.assert_allclose(alignment_jacobian(a_h, a_p, J_O)[0],
                                   2.0 * (a_h - a_p) @ S @ J_O, atol=1e-14)


def test_task_priority_velocity_is_the_null_space_projection_of_eq8():
    """Eq. (8) with numpy's exact pseudo-inverses on random well-conditioned Jacobians (where the
    variable damping is off)."""
    rng = np.random.default_rng(5)
    for _ in range(20):
        J1 = rng.normal(size=(1, 7))
        J_P = rng.normal(size=(3, 7))
        assert np.linalg.svd(J_P, compute_uv=False).min() > 0.1
        sigma1, k, Kp = rng.uniform(0.01, 1.0), rng.uniform(0.5, 2.0), rng.uniform(1, 200, 3)
        p_d, dp_d, p_p = rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        J1p = np.linalg.pinv(J1)
        ref = J1p[:, 0] * (-k * sigma1) + (np.eye(7) - J1p @ J1) @ np.linalg.pinv(J_P) @ (
            dp_d + Kp * (p_d - p_p))
        dq = task_priority_velocity(sigma1, J1, J_P, p_d, dp_d, p_p, k, Kp)
        np.testing.assert_allclose(dq, ref, rtol=1e-9, atol=1e-12)
        # the primary task gets exactly its velocity, whatever the secondary one asks
        np.testing.assert_allclose(J1 @ dq, [-k * sigma1], rtol=1e-9)


def test_clik_aligns_below_1e6_while_tracking_p1(model):
    """Kinematic simulation at 1 kHz of eq. (8) with Table I gains (k = 1, K = 150)."""
    dt, k, K = 1e-3, CFG.approach.k_alignment, np.array(CFG.approach.K_position)
    q = Q_HOME.copy()
    T0 = model.fk(q, T_FP)
    a_hole = unit([np.sin(np.deg2rad(25)), 0.1, np.cos(np.deg2rad(25))])   # outward hole axis
    a_target = -a_hole                     # the peg's a_p points into the hole when aligned
    p_hole = np.array([0.55, 0.08, 0.06])
    P1 = p_hole + 0.03 * a_hole
    traj = Quintic(T0[:3, 3], P1, 4.0)
    sig = []
    for i in range(15000):
        T_fl = model.fk_flange(q)
        Tp = T_fl @ T_FP
        J = model.jacobian(q, T_FP)
        a_p = Tp[:3, 2]
        s1 = alignment_error(a_target, a_p)
        sig.append(s1)
        p_d, dp_d, _ = traj.evaluate(i * dt)
        dq = task_priority_velocity(s1, alignment_jacobian(a_target, a_p, J[3:]), J[:3], p_d, dp_d,
                                    Tp[:3, 3], k, K)
        q = q + dt * dq
    sig = np.array(sig)
    Tp = model.fk(q, T_FP)
    assert sig[0] > 0.1
    assert sig[-1] < 1e-6
    assert np.linalg.norm(Tp[:3, 3] - P1) < 1e-5
    # The primary task behaves as d(sigma1)/dt = -k sigma1 (eq. 8 with J1 J1^+ = 1).
    np.testing.assert_allclose(sig[2000] / sig[0], np.exp(-k * 2.0), rtol=0.02)
    assert np.all(np.diff(sig[:12000]) <= 1e-12)


def _finger_run(model, q, x_h, n=6000, q7_range=(-2.7973, 2.7973)):
    """Kinematic simulation of eq. (8) plus the finger task (`_kernels.finger_task_velocity`)."""
    dt, k, Kp = 1e-3, 1.0, np.full(3, 150.0)
    T0 = model.fk(q, T_FP)
    a_target, p_d = T0[:3, 2], T0[:3, 3].copy()   # already aligned (sigma1 = 0) and at the goal
    s3, sign = [], 0.0
    for _ in range(n):
        Tp = model.fk(q, T_FP)
        J = model.jacobian(q, T_FP)
        a_p, y_p = Tp[:3, 2], Tp[:3, 1]
        s1 = alignment_error(a_target, a_p)
        J1 = alignment_jacobian(a_target, a_p, J[3:])
        dq = task_priority_velocity(s1, J1, J[:3], p_d, np.zeros(3), Tp[:3, 3], k, Kp)
        axis_sign = 1.0 if a_p @ J[3:, 6] >= 0 else -1.0
        dq3, sigma3, chosen = K.finger_task_velocity(y_p, a_p, x_h, q[6], axis_sign, *q7_range,
                                                     sign, J1[0], J, 1.0, ALIGN_DAMPING)
        sign = chosen
        s3.append(sigma3)
        q = q + dt * (dq + dq3)
    Tp = model.fk(q, T_FP)
    return q, np.array(s3), Tp, a_target, p_d


def _x_h_at(model, q, angle_rad):
    """A hole x axis whose finger target is ``angle_rad`` about the peg axis from y_p."""
    T0 = model.fk(q, T_FP)
    a, y = T0[:3, 2], T0[:3, 1]
    x0 = np.cross(y, a)           # perpendicular to the fingers: aligned for x_h = x0
    return np.cos(angle_rad) * x0 + np.sin(angle_rad) * np.cross(a, x0)


def test_finger_task_turns_the_gripper_without_disturbing_eq8(model):
    """The lowest-priority finger task turns y_p perpendicular to x_h inside the null space of
    both tasks of eq. (8), with d(sigma3)/dt = -k3 sigma3."""
    q0 = Q_HOME.copy()
    x_h = _x_h_at(model, q0, np.deg2rad(45.0))
    q, s3, Tp, a_target, p_d = _finger_run(model, q0, x_h)
    assert abs(s3[0]) == pytest.approx(np.deg2rad(45.0), abs=1e-6)
    np.testing.assert_allclose(s3[-1] / s3[0], np.exp(-6.0), rtol=0.05)
    assert abs(Tp[:3, 1] @ x_h) < 1e-2                        # fingers perpendicular to x_h
    assert alignment_error(a_target, Tp[:3, 2]) < 1e-8      # the axis did not move
    assert np.linalg.norm(Tp[:3, 3] - p_d) < 1e-5             # nor the tip


def test_finger_task_turns_the_long_way_when_the_short_one_leaves_joint_7_range(model):
    """With joint 7 near its upper limit, the nearer finger direction (70 deg further up) is out
    of range: the task turns 110 deg the other way."""
    q0 = Q_HOME.copy()
    q0[6] = 2.5
    near = _x_h_at(model, q0, np.deg2rad(70.0))
    q, s3, _, _, _ = _finger_run(model, q0, near, n=10, q7_range=(-10.0, 10.0))
    if q[6] < q0[6]:  # this x_h's nearer direction is down: mirror it so that it is up
        near = _x_h_at(model, q0, np.deg2rad(-70.0))
    q, s3, _, _, _ = _finger_run(model, q0, near, n=10, q7_range=(-10.0, 10.0))
    assert abs(s3[0]) == pytest.approx(np.deg2rad(70.0), abs=1e-6)   # unconstrained: the near one
    assert q[6] > q0[6]
    q, s3, Tp, a_target, p_d = _finger_run(model, q0, near, n=9000)
    assert abs(s3[0]) == pytest.approx(np.deg2rad(110.0), abs=1e-6)
    assert q[6] < q0[6] - 1.0          # the long way down (the other joints share the turn)
    assert abs(s3[-1]) < 1e-3
    assert abs(Tp[:3, 1] @ near) < 1e-3
    assert np.linalg.norm(Tp[:3, 3] - p_d) < 1e-5


def test_compiled_approach_reaches_P1_aligned_on_a_kinematic_plant(model):
    """The whole compiled approach period (`approach_params` from the config, eqs. 6-8, the
    finger task, the rate limiter) on the model plant: it converges at P1 within the config's
    tolerances, aligned with -a_h, fingers perpendicular to x_h, and ends at rest."""
    from peghole_cli.control.approach import ApproachController, approach_params
    from tests.model_robot import ModelRobot

    a_h = unit([np.sin(np.deg2rad(15)), 0.1, np.cos(np.deg2rad(15))])
    T_h = np.eye(4)
    x_h = unit(np.cross([0.0, 1.0, 0.0], a_h))
    T_h[:3, 0], T_h[:3, 1], T_h[:3, 2] = x_h, np.cross(a_h, x_h), a_h
    T_h[:3, 3] = [0.55, 0.05, 0.05]
    cfg = CFG.approach
    ctl = ApproachController(approach_params(cfg, model, T_FP, T_h))
    final = ModelRobot(model, Q_HOME).control_joint_velocities(ctl)
    res = ctl.result()
    T = model.fk(final.q, T_FP)
    P1 = T_h[:3, 3] + cfg.delta1_m * a_h
    assert res.converged
    assert alignment_error(-a_h, T[:3, 2]) < cfg.alignment_tolerance
    assert np.linalg.norm(T[:3, 3] - P1) < cfg.position_tolerance_m
    assert abs(T[:3, 1] @ x_h) < 1e-2
    np.testing.assert_array_equal(final.dq_d, 0.0)
    # the logged sigma1 is eq. (6) of the logged tip (p_tip from the same kinematics)
    assert res.log["sigma1"][0] > 1e-3 and res.log["sigma1"][-1] < cfg.alignment_tolerance
