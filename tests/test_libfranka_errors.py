"""libfranka 0.9.2's error texts (robot_impl.cpp, network.cpp/.h) become ours, with its names."""

from __future__ import annotations

import pytest

from backends.libfranka_stub.panda import map_libfranka_error
from peghole_cli.interfaces import CommandException, ControlException, NetworkException

REFLEX = ('libfranka: Move command aborted: motion aborted by reflex! ["cartesian_reflex", '
          '"joint_reflex"]\ncontrol_command_success_rate: 0.93 packets lost in a row in the last '
          'sample: 2')


def test_a_reflex_keeps_libfranka_flag_names_and_the_log():
    log = ("state",)
    exc = map_libfranka_error(RuntimeError(REFLEX), log)
    assert isinstance(exc, ControlException)
    assert exc.reason == "cartesian_reflex,joint_reflex"
    assert "\n" not in exc.message and "control_command_success_rate: 0.93" in exc.message
    assert exc.log == log


def test_finish_while_moving_keeps_its_text():
    text = ('libfranka: Motion finished commanded, but the robot is still moving! '
            '["joint_motion_generator_velocity_discontinuity"]')
    exc = map_libfranka_error(RuntimeError(text), ())
    assert exc.reason == "joint_motion_generator_velocity_discontinuity"
    assert "still moving" in exc.message


@pytest.mark.parametrize("text", ["libfranka: server closed connection",
                                  "libfranka: UDP receive: Timeout",
                                  "libfranka: TCP connection got interrupted."])
def test_a_lost_connection_is_a_network_error(text):
    exc = map_libfranka_error(RuntimeError(text), ())
    assert isinstance(exc, NetworkException) and "lost the connection to the robot" in str(exc)


def test_a_refused_command_and_a_missing_realtime_kernel():
    refused = map_libfranka_error(RuntimeError(
        "libfranka: Move command rejected: command not possible in the current mode (Reflex)!"), ())
    assert isinstance(refused, CommandException)
    rt = map_libfranka_error(RuntimeError(
        "libfranka: Running kernel does not have realtime capabilities."), ())
    assert isinstance(rt, CommandException) and "backend.realtime" in str(rt)
