"""A real cell's control loop (issue 20): late and lost periods.  The robot then repeats the last
command it got; the controllers resynchronise their rate limiter with what the robot executed
(the state's ``dq_d``, `_kernels.limiter_resync`), and their acceleration stays within what a
repeated command (acceleration 0 in one period) allows under the jerk limit (`rate_limits`'s
``ride_through``), so the robot's own limit check never trips."""

from __future__ import annotations

import numpy as np
import pytest

from peghole_cli import faults
from peghole_cli.control import _kernels as K
from peghole_cli.control.limits import rate_limits
from peghole_cli.limits import panda_limits

pytest.importorskip("mujoco")


def test_limiter_resync_tells_late_from_lost_and_in_step():
    last, prev = np.full(7, 0.2), np.full(7, 0.1)
    for dq_d, dt, code, dq_after, acc_zero in [
            (last, 1e-3, 0, last, False),   # in step: nothing changes
            (last, 3e-3, 1, last, True),    # late: the robot held the last command
            (prev, 2e-3, 2, prev, True),    # lost: it held the one before
            (np.full(7, 0.15), 1e-3, 0, last, False)]:  # something else shaped it: untouched
        dq_last, ddq_last = last.copy(), np.full(7, 5.0)
        assert K.limiter_resync(dq_d, dt, 1e-3, prev.copy(), dq_last, ddq_last) == code
        np.testing.assert_array_equal(dq_last, dq_after)
        assert (ddq_last == 0.0).all() == acc_zero


def test_ride_through_keeps_a_dropped_acceleration_within_the_jerk_limit():
    lim = panda_limits()
    J, A, _ = rate_limits(ride_through=True)
    assert (A <= J * 1e-3 + 1e-12).all()
    _, A0, _ = rate_limits()
    assert (A0 > J * 1e-3).any()  # without it a repeated command would be a jerk violation
    assert (A <= lim.acceleration_rad_s2).all()


@pytest.mark.slow
def test_approach_and_insert_ride_through_late_and_lost_periods():
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.control.approach import run_approach
    from peghole_cli.control.insertion import InsertionController, insertion_params
    from peghole_cli.control.model import PandaModel
    from tests.backend_contract import contract_config

    cfg = contract_config(0, faults={"robot": {"late_probability": 0.05,
                                               "lost_probability": 0.05}})
    b = faults.wrap(MujocoBackend(cfg), cfg)
    try:
        model = PandaModel.from_config(cfg)
        gt = b.ground_truth()
        T_h = gt.holes[0].T_base_hole
        res, _ = run_approach(b.robot, model, gt.T_flange_pegtip, T_h, cfg.approach)
        assert res.converged and res.resyncs > 20
        ctl = InsertionController(insertion_params(cfg.insert, model, gt.T_flange_pegtip, T_h,
                                                   cfg.scene.peg.length_m))
        b.robot.control_joint_velocities(ctl)
        assert not ctl.reflex and ctl.seated and ctl.resyncs > 100
    finally:
        b.close()
