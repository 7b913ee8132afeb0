"""libfranka 0.9.2 limit check and the rate limiter."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from peghole_cli.control.limits import MARGIN, RateLimiter, limit_rate
from peghole_cli.interfaces import ControlException
from peghole_cli.limits import JointLimitChecker, panda_limits

LIM = panda_limits()


def test_limits_match_the_reference():
    assert LIM.velocity_rad_s[0] == 2.175 and LIM.velocity_rad_s[6] == 2.61
    assert LIM.acceleration_rad_s2[1] == 7.5 and LIM.jerk_rad_s3[6] == 10000


def test_velocity_over_limit_raises():
    c = JointLimitChecker()
    c.reset(np.full(7, 2.17))
    c._ddq_last = np.zeros(7)
    dq = np.full(7, 2.17)
    dq[0] = 2.2
    with pytest.raises(ControlException) as exc:
        c.check(dq)
    assert exc.value.reason in {"joint_velocity_limits_violation",
                                "joint_motion_generator_acceleration_discontinuity",
                                "joint_motion_generator_jerk_discontinuity"}


def test_velocity_step_from_rest_raises_acceleration_or_jerk():
    c = JointLimitChecker()
    with pytest.raises(ControlException, match="discontinuity"):
        c.check(np.array([0.1, 0, 0, 0, 0, 0, 0]))


def test_tiny_smooth_command_passes():
    c = JointLimitChecker()
    c.check(np.full(7, 1e-6))


def test_nan_command_raises():
    with pytest.raises(ControlException, match="invalid_command"):
        JointLimitChecker().check(np.full(7, np.nan))


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-10, 10), min_size=7, max_size=7), st.integers(1, 400))
def test_rate_limited_commands_always_pass_the_check(target, hold):
    r, c = RateLimiter(), JointLimitChecker()
    for i in range(600):
        goal = np.array(target) if i < hold else np.zeros(7)
        c.check(r(goal))
    assert np.all(np.abs(r.dq_last) <= LIM.velocity_rad_s)


def test_rate_limiter_converges_to_a_feasible_target():
    r = RateLimiter()
    goal = np.full(7, 0.5)
    for _ in range(2000):
        out = r(goal)
    assert np.allclose(out, goal, atol=1e-6)


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 2**31 - 1), st.sampled_from([1e-3, 0.1, 3.0, 30.0]))
def test_rate_limiter_never_exceeds_its_limits(seed, scale):
    """Over random command streams the output's velocity, acceleration and jerk (finite
    differences of the output) stay within margin x the libfranka limits."""
    rng = np.random.default_rng(seed)
    r = RateLimiter()
    J, A, V = (MARGIN * x for x in (LIM.jerk_rad_s3, LIM.acceleration_rad_s2, LIM.velocity_rad_s))
    # piecewise-constant targets, each held long enough to drive the output into its limits
    cmds = np.concatenate([np.tile(rng.normal(size=7) * scale, (int(rng.integers(1, 400)), 1))
                           for _ in range(6)])
    out = np.array([r(c) for c in cmds])
    dt = 1e-3
    vel = np.vstack([np.zeros(7), out])
    acc = np.diff(vel, axis=0) / dt
    jerk = np.diff(np.vstack([np.zeros(7), acc]), axis=0) / dt
    assert np.all(np.abs(vel) <= V * (1 + 1e-12))
    assert np.all(np.abs(acc) <= A * (1 + 1e-9))
    assert np.all(np.abs(jerk) <= J * (1 + 1e-6))


def test_rate_limiter_passes_a_command_within_its_limits_unchanged():
    """A smooth command well inside every limit comes out exactly as given (up to rounding)."""
    t = np.arange(2000) * 1e-3
    cmd = 0.2 * np.sin(2.0 * t)[:, None] * np.linspace(0.5, 1.0, 7)[None, :]
    r = RateLimiter()
    out = np.array([r(c) for c in cmd])
    np.testing.assert_allclose(out, cmd, rtol=0, atol=1e-12)
    # and the stateless form gives the same step
    np.testing.assert_allclose(limit_rate(cmd[1], cmd[0], np.zeros(7)), cmd[1], atol=1e-12)
