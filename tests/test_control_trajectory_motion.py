"""Quintic trajectories and the shared motion layer (move_joints / move_cartesian)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from peghole_cli.config import Config
from peghole_cli.control.model import PandaModel
from peghole_cli.control.motion import (
    JointTrajectoryFollower,
    MotionError,
    joint_move_duration,
    move_cartesian,
    move_joints,
)
from peghole_cli.control.trajectory import Quintic, quintic_min_duration
from peghole_cli.limits import panda_limits
from tests.model_robot import ModelRobot


@pytest.fixture(scope="module")
def model():
    return PandaModel.from_config(Config())


Q_HOME = np.array(Config().robot.q_home_rad)


@given(st.lists(st.floats(-2, 2), min_size=3, max_size=3), st.floats(0.1, 10.0))
@settings(max_examples=50, deadline=None)
def test_quintic_boundaries_and_derivatives(delta, T):
    tr = Quintic(np.zeros(3), np.array(delta), T)
    for t, x_exp in ((0.0, np.zeros(3)), (T, np.array(delta)), (2 * T, np.array(delta))):
        x, v, a = tr.evaluate(t)
        np.testing.assert_allclose(x, x_exp, atol=1e-12)
        np.testing.assert_allclose(v, 0.0, atol=1e-12)
        np.testing.assert_allclose(a, 0.0, atol=1e-9)
    # Velocity/acceleration are the derivatives of the position (central differences).
    t, h = 0.37 * T, 1e-6 * T
    x0, v0, a0 = tr.evaluate(t)
    np.testing.assert_allclose((tr.position(t + h) - tr.position(t - h)) / (2 * h), v0,
                               rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose((tr.evaluate(t + h)[1] - tr.evaluate(t - h)[1]) / (2 * h), a0,
                               rtol=1e-4, atol=1e-6)
    # The closed form x0 + dx (10u^3 - 15u^4 + 6u^5) in between.
    u = 0.37
    np.testing.assert_allclose(x0, np.array(delta) * (10 * u**3 - 15 * u**4 + 6 * u**5),
                               atol=1e-12)
    # Peak velocity is 15/8 |dx|/T at mid-time.
    np.testing.assert_allclose(np.abs(tr.evaluate(T / 2)[1]), 1.875 * np.abs(delta) / T, atol=1e-12)


def test_min_duration_respects_peaks():
    d = np.array([1.0, -0.5, 0.0])
    T = quintic_min_duration(d, v_max=np.full(3, 1.0), a_max=np.full(3, 2.0),
                             j_max=np.full(3, 50.0))
    ts = np.linspace(0, T, 2001)
    v = np.array([Quintic(np.zeros(3), d, T).evaluate(t)[1] for t in ts])
    a = np.array([Quintic(np.zeros(3), d, T).evaluate(t)[2] for t in ts])
    assert np.abs(v).max() <= 1.0 + 1e-9 and np.abs(a).max() <= 2.0 + 1e-6
    assert max(np.abs(v).max() / 1.0, np.abs(a).max() / 2.0) > 0.99  # tight: one peak is active


def test_move_joints_reaches_goal_within_limits(model):
    robot = ModelRobot(model, Q_HOME)
    q_goal = Q_HOME + np.array([0.4, -0.3, 0.2, 0.5, -0.6, 0.3, 1.0])
    res = move_joints(robot, q_goal)  # JointLimitChecker inside ModelRobot checks each command
    assert res.position_error_rad < 1e-3
    T = joint_move_duration(Q_HOME, q_goal)
    assert T <= res.duration_s <= T + 0.2
    np.testing.assert_array_equal(res.state.dq_d, 0.0)  # ended with an exactly zero command


def test_move_joints_with_lagging_dynamic_plant(model):
    robot = ModelRobot(model, Q_HOME, dynamic=True, substeps=4)
    q_goal = Q_HOME + np.array([0.2, 0.1, -0.1, 0.2, 0.0, -0.2, 0.3])
    res = move_joints(robot, q_goal, tol_rad=2e-3)
    assert res.position_error_rad < 2e-3


def test_follower_is_rate_limited_for_an_impossible_duration(model):
    # A 2 rad move in 50 ms would need ~75 rad/s; the limiter keeps every command legal.
    robot = ModelRobot(model, Q_HOME)
    f = JointTrajectoryFollower(Q_HOME + np.array([2.0, 0, 0, 0, 0, 0, 0]), duration_s=0.05,
                                settle_timeout_s=3.0)
    robot.control_joint_velocities(f)
    lim = panda_limits()
    assert np.abs(robot.q[0] - Q_HOME[0] - 2.0) < 1e-3
    assert f.t > 1.0  # took as long as the velocity limit 0.95*2.175 rad/s demands
    assert lim.velocity_rad_s[0] > 0


def test_move_cartesian_puts_the_frame_at_the_goal(model):
    robot = ModelRobot(model, Q_HOME)
    T_ff = np.eye(4)
    T_ff[2, 3] = 0.2
    T_goal = model.fk(Q_HOME, T_ff)
    T_goal[:3, 3] += [0.05, -0.08, -0.1]
    move_cartesian(robot, model, T_goal, T_ff)
    np.testing.assert_allclose(model.fk(robot.q, T_ff)[:3, 3], T_goal[:3, 3], atol=2e-4)
    far = T_goal.copy()
    far[:3, 3] = [2.0, 0.0, 0.5]
    with pytest.raises(MotionError):
        move_cartesian(robot, model, far, T_ff)


def test_no_gc_pauses_turns_the_collector_off_for_the_motion_only():
    import gc

    from peghole_cli.control.realtime import no_gc_pauses

    assert gc.isenabled()
    with no_gc_pauses():
        assert not gc.isenabled() and gc.get_freeze_count() > 0
    assert gc.isenabled() and gc.get_freeze_count() == 0
    with pytest.raises(RuntimeError):
        with no_gc_pauses():
            raise RuntimeError("a reflex")
    assert gc.isenabled() and gc.get_freeze_count() == 0
