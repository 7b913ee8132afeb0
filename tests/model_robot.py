"""A model-only Panda plant (pinocchio) behind the `Robot` interface: a test double.

Not a backend: no camera, no contact geometry.  ``kinematic`` mode integrates the commanded joint
velocities exactly; ``dynamic`` mode integrates ``M ddq + C dq + g = tau_J + J^T h`` (forward
dynamics by ABA, semi-implicit Euler on sub-steps) with the emulated internal velocity loop of
the Panda ``tau_J = K_v (dq_cmd - dq) + g(q)`` and an optional external wrench ``h(t, q)`` on a
flange-attached frame.  Every command goes through `JointLimitChecker`, as on the robot.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pinocchio as pin

from peghole_cli.control.model import PandaModel
from peghole_cli.interfaces import (
    CONTROL_PERIOD_NS,
    CONTROL_PERIOD_S,
    ControlCallback,
    ControlException,
    RobotMode,
    RobotState,
)
from peghole_cli.limits import JointLimitChecker


class ModelRobot:
    """Args:
      model: the pinocchio model (used as the plant).
      q0: initial joint positions.
      dynamic: integrate the dynamics (True) or the commanded velocities (False).
      velocity_gain: (7,) K_v of the emulated velocity loop [N m s/rad].
      wrench: ``(t_s, q) -> h`` (6,) applied at ``T_flange_wrench``'s origin, base frame.
      substeps: integration sub-steps per 1 ms period.
    """

    def __init__(self, model: PandaModel, q0: np.ndarray, *, dynamic: bool = False,
                 velocity_gain: np.ndarray | None = None,
                 wrench: Callable[[float, np.ndarray], np.ndarray] | None = None,
                 T_flange_wrench: np.ndarray | None = None, substeps: int = 10,
                 max_periods: int = 200_000):
        self.model = model
        self.q = np.asarray(q0, dtype=float).copy()
        self.dq = np.zeros(7)
        self.tau_J = model.gravity(self.q) if dynamic else np.zeros(7)
        self.dq_d = np.zeros(7)
        self.time_ns = 0
        self.dynamic = dynamic
        self.K_v = np.asarray(velocity_gain if velocity_gain is not None
                              else (600, 600, 600, 600, 250, 150, 50), dtype=float)
        self.wrench = wrench
        self.T_fw = np.eye(4) if T_flange_wrench is None else np.asarray(T_flange_wrench)
        self.substeps = substeps
        self.max_periods = max_periods
        self.checker = JointLimitChecker()
        self._data = model.model.createData()

    def read_once(self) -> RobotState:
        return RobotState(self.time_ns, self.q.copy(), self.dq.copy(), self.tau_J.copy(),
                          self.dq_d.copy(), self.model.fk_flange(self.q), RobotMode.IDLE)

    def external_torque(self) -> np.ndarray:
        if self.wrench is None:
            return np.zeros(7)
        h = np.asarray(self.wrench(self.time_ns * 1e-9, self.q), dtype=float)
        return self.model.jacobian(self.q, self.T_fw).T @ h

    def _advance(self, dq_cmd: np.ndarray) -> None:
        if not self.dynamic:
            self.q = self.q + CONTROL_PERIOD_S * dq_cmd
            self.dq = dq_cmd.copy()
        else:
            h = CONTROL_PERIOD_S / self.substeps
            tau_e = self.external_torque()
            m, d = self.model.model, self._data
            tau_sum = np.zeros(7)
            for _ in range(self.substeps):
                g = pin.computeGeneralizedGravity(m, d, self.q)
                tau = self.K_v * (dq_cmd - self.dq) + g
                ddq = pin.aba(m, d, self.q, self.dq, tau + tau_e)
                self.dq = self.dq + h * ddq
                self.q = self.q + h * self.dq
                tau_sum += tau
            # The sensor reports the torque averaged over the period (its anti-aliasing filter).
            self.tau_J = tau_sum / self.substeps
        self.time_ns += CONTROL_PERIOD_NS

    def control_joint_velocities(self, callback: ControlCallback) -> RobotState:
        self.checker.reset(self.dq_d)
        period = 0.0
        for _ in range(self.max_periods):
            state = self.read_once()
            cmd = callback(state, period)
            dq_cmd = np.asarray(cmd.dq, dtype=float)
            self.checker.check(dq_cmd)
            self.dq_d = dq_cmd.copy()
            if cmd.motion_finished:
                if self.dynamic:
                    self._advance(dq_cmd)
                return self.read_once()
            self._advance(dq_cmd)
            period = CONTROL_PERIOD_S
        raise ControlException("timeout",
                               f"motion did not finish within {self.max_periods} periods")

    def stop(self) -> None:
        self.dq_d = np.zeros(7)

    def automatic_error_recovery(self) -> None:
        pass
