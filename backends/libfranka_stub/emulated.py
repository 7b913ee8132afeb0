"""An in-process stand-in for the FCI and the D435, for dry runs of the hardware code path.

Kinematic only: the commanded joint velocity is integrated exactly (the real robot tracks it with
its own loop), ``tau_J`` is the model's gravity torque (a robot at rest in free space), ``O_T_EE``
comes from the same forward kinematics the controllers use.  The camera serves seeded speckle
frames of the right size.  It exercises the libfranka adapter, never the task: no contact, no
scene; use the mujoco or pybullet backends to simulate the task.
"""

from __future__ import annotations

import sys
from types import SimpleNamespace

import numpy as np

from peghole_cli.interfaces import StereoFrame
from peghole_cli.scene.tool import nominal_calibration

DT_S = 1e-3


class EmulatedFci:
    def __init__(self, config):
        from peghole_cli.control.model import PandaModel

        self.model = PandaModel.from_config(config)
        self.q = np.array(config.robot.q_home_rad, dtype=float)
        self.dq = np.zeros(7)
        self.dq_d = np.zeros(7)
        self.mode = "kIdle"

    def _raw(self) -> SimpleNamespace:
        T = self.model.fk_flange(self.q)
        return SimpleNamespace(q=self.q.copy(), dq=self.dq.copy(), dq_d=self.dq_d.copy(),
                               tau_J=self.model.gravity(self.q), O_T_EE=T.T.ravel().tolist(),
                               robot_mode=self.mode)

    def read_once(self) -> SimpleNamespace:
        return self._raw()

    def start_joint_velocity_control(self) -> _ActiveControl:
        self.mode = "kMove"
        return _ActiveControl(self)

    def stop(self) -> None:
        self.dq[:] = 0.0
        self.dq_d[:] = 0.0
        self.mode = "kIdle"

    def automatic_error_recovery(self) -> None:
        self.mode = "kIdle"

    def prompt_operator(self, message: str) -> None:
        print(f"[emulated robot] operator: {message}", file=sys.stderr)


class _ActiveControl:
    def __init__(self, fci: EmulatedFci):
        self.fci = fci

    def read_once(self) -> tuple[SimpleNamespace, float]:
        return self.fci._raw(), DT_S

    def write_once(self, dq: np.ndarray, motion_finished: bool) -> None:
        f = self.fci
        f.dq_d = np.asarray(dq, dtype=float).copy()
        f.dq = f.dq_d.copy()
        f.q = f.q + f.dq * DT_S
        if motion_finished:
            f.mode = "kIdle"


class EmulatedStereo:
    def __init__(self, config, clock):
        self.cfg = config.camera
        self.rng = np.random.default_rng([config.scene.seed, 4355])
        self.clock = clock

    def device_calibration(self):
        return nominal_calibration(self.cfg)

    def capture(self) -> StereoFrame:
        h, w = self.cfg.height_px, self.cfg.width_px
        left = (self.rng.random((h, w)) > 0.5).astype(np.uint8) * 200 + 30
        right = np.roll(left, -8, axis=1)
        return StereoFrame(left, right, int(self.clock()))
