"""The fault layer on the libfranka cell: unmodified libfranka 0.9.2 (panda-python) against the
FCI emulator on 127.0.0.1.  The reflex and the lost packets happen on the wire (the emulator's
own fault switches, set by `faults.backend_config`); the torque-sensor error and the camera
faults in the layer above the network robot."""

from __future__ import annotations

import numpy as np
import pytest

from backends.libfranka_stub.config import LibfrankaStubConfig
from peghole_cli import faults
from peghole_cli.interfaces import ControlException, RobotMode
from tests.backend_contract import contract_config, run_for

EMULATED = {"kind": "libfranka_stub", "driver": "fci_emulator", "camera": "emulated",
            "robot_ip": "auto", "realtime": "ignore", "auto_recover": True,
            "emulator_grace_ms": 3.0}


def emulated(**fault_section):
    cfg = contract_config(0, kind="libfranka_stub", faults=fault_section)
    data = cfg.model_dump(mode="json")
    data["backend"] = dict(EMULATED)
    return type(cfg).model_validate(data)


def test_the_reflex_and_lost_packets_go_to_the_emulator_and_nowhere_else():
    cfg = emulated(robot={"reflex_motion": 3, "reflex_at_s": 0.25, "lost_probability": 0.01,
                          "tau_noise_Nm": 0.1})
    bc = LibfrankaStubConfig.of(faults.backend_config(cfg))
    assert (bc.emulator_reflex, bc.emulator_reflex_motion, bc.emulator_reflex_at_s,
            bc.emulator_loss) == ("cartesian_reflex", 3, 0.25, 0.01)
    assert LibfrankaStubConfig.of(cfg).emulator_reflex == ""  # a copy was changed
    real = cfg.model_copy(update={"backend": cfg.backend.model_copy(update={"driver": "panda_py"})})
    assert faults.backend_config(real) is real  # a real Panda gets no emulator switches
    mujoco = contract_config(0, faults={"robot": {"reflex_motion": 1}})
    assert faults.backend_config(mujoco) is mujoco


@pytest.mark.slow
def test_a_reflex_mid_motion_and_a_biased_torque_sensor_through_libfranka():
    pytest.importorskip("panda_py", reason="pip install 'peghole[panda]'")
    pytest.importorskip("pyrealsense2", reason="pip install 'peghole[panda]'")
    from backends.libfranka_stub.backend import LibfrankaStubBackend

    bias = np.array([0.0, 0.0, 1.0, 0.0, 0.0, -2.0, 0.0])
    cfg = emulated(robot={"reflex_motion": 2, "reflex_at_s": 0.05, "tau_bias_Nm": bias.tolist()})
    inner = LibfrankaStubBackend(faults.backend_config(cfg))
    b = faults.wrap(inner, cfg)
    try:
        assert isinstance(b, faults.FaultyBackend)
        tau = np.mean([b.robot.read_once().tau_J - inner.robot.read_once().tau_J
                       for _ in range(20)], axis=0)
        np.testing.assert_allclose(tau, bias, atol=0.3)  # the robot's own noise, 1 ms apart
        run_for(b.robot, 100)  # motion 1: untouched
        with pytest.raises(ControlException) as exc:
            run_for(b.robot, 300)
        assert exc.value.reason == "cartesian_reflex"
        assert "motion aborted by reflex" in exc.value.message
        b.robot.automatic_error_recovery()
        _, final = run_for(b.robot, 5)
        assert final.robot_mode != RobotMode.REFLEX
    finally:
        b.close()
