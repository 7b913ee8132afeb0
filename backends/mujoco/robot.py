"""The simulated Panda: libfranka's joint-velocity interface on a MuJoCo plant.

The emulated internal controller of the Panda (what runs inside the control box when FCI gets a
joint-velocity command) is, per joint,

    tau_motor = g(q) + K_v (dq_d - dq) + K_p (q_d - q),   q_d = q_start + integral of dq_d,

with gravity compensation through the actuators (``actgravcomp``), the velocity term as MuJoCo
velocity actuators (integrated implicitly, so stiff gains are stable at 1 ms) and the K_p term (the
integral of the velocity error) added to their command.  The Gaz friction acts on the joints as a
generalised force.  The arm's rotor inertia (armature) and the friction sit on the motor side of
the joint torque sensor, so the reported link-side torque is

    tau_J = M(q) ddq + C(q, dq) dq + g(q) - J^T h        (eq. 3; contact torques included)

computed from the plant's own discrete step (M, bias and constraint forces of the step, ddq the
velocity change of the step), averaged over the physics sub-steps of a control period so that it is
consistent with the generalised momentum.  ``tau_J_includes_friction`` moves the friction to the
link side instead (tau_J then also contains tau_f(dq)).
"""

from __future__ import annotations

import mujoco
import numpy as np

from backends.simloop import SimulatedPandaLoop
from peghole_cli.config import Config
from peghole_cli.interfaces import (
    CONTROL_PERIOD_NS,
    CONTROL_PERIOD_S,
    RobotState,
)
from peghole_cli.limits import JointLimitChecker
from peghole_cli.scene.robot_description import FLANGE_LINK, PandaDynamics

from . import kernels
from .config import MujocoBackendConfig

LOG_LENGTH = 50


class MujocoRobot(SimulatedPandaLoop):
    """`peghole_cli.interfaces.Robot` on a MuJoCo model/data pair owned by the backend."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, config: Config,
                 dynamics: PandaDynamics, contact_force_N=None):
        self.m, self.d = model, data
        bcfg = MujocoBackendConfig.of(config)
        self.n_sub = int(round(CONTROL_PERIOD_S / model.opt.timestep))
        if abs(self.n_sub * model.opt.timestep - CONTROL_PERIOD_S) > 1e-12:
            raise ValueError("backend.timestep_s must divide the 1 ms control period")
        self.kv = np.array(bcfg.velocity_gain_Nm_s_per_rad)
        self.kp = np.array(bcfg.position_gain_Nm_per_rad)
        self.armature = np.array(bcfg.armature_kgm2)
        self.friction_in_tau_J = bcfg.tau_J_includes_friction
        self.reflex_force_N = bcfg.reflex_contact_force_N
        self._contact_force_N = contact_force_N
        phi1, phi2, phi3 = (np.ascontiguousarray(p, dtype=float) for p in
                            (dynamics.phi1_Nm, dynamics.phi2_s_per_rad, dynamics.phi3_rad_per_s))
        self.phi = (phi1, phi2, phi3)
        self.flange_id = model.body(FLANGE_LINK).id
        self.checker = JointLimitChecker()
        self.time_ns = 0
        self._init_loop(LOG_LENGTH)
        self.q_d = data.qpos[:7].copy()
        self.tau_J = np.zeros(7)
        if model.nv != 7 or model.nu != 7:
            raise ValueError("the plant must have exactly the 7 arm joints and actuators")
        self._kp_over_kv = self.kp / self.kv
        self._inv_dt = 1.0 / model.opt.timestep
        self._dq0, self._ddq, self._Mddq, self._tau_f, self._tau_acc, self._ctrl = (
            np.zeros(7) for _ in range(6))
        kernels.warm_up()
        self._refresh_static_torque()

    # ------------------------------------------------------------------ state

    def _O_T_EE(self) -> np.ndarray:
        T = np.empty((4, 4))
        T[:3, :3] = self.d.xmat[self.flange_id].reshape(3, 3)
        T[:3, 3] = self.d.xpos[self.flange_id]
        T[3] = (0.0, 0.0, 0.0, 1.0)
        return T

    def read_once(self) -> RobotState:
        return RobotState(time_ns=self.time_ns, q=self.d.qpos[:7].copy(), dq=self.d.qvel[:7].copy(),
                          tau_J=self.tau_J.copy(), dq_d=self.dq_d.copy(), O_T_EE=self._O_T_EE(),
                          robot_mode=self.mode)

    def _refresh_static_torque(self) -> None:
        """tau_J at rest (q, dq as they are, ddq = 0) after a teleport: g - J^T h."""
        mujoco.mj_forward(self.m, self.d)
        self.tau_J = (self.d.qfrc_bias - self.d.qfrc_constraint)[:7].copy()

    # ------------------------------------------------------------------ physics

    def _substep(self, ctrl: np.ndarray) -> None:
        """One physics step; adds its link-side torque to ``self._tau_acc``."""
        m, d = self.m, self.d
        self._dq0[:] = d.qvel
        kernels.friction_torque(self._dq0, *self.phi, self._tau_f)
        kernels.negate_into(self._tau_f, d.qfrc_applied)
        d.ctrl[:] = ctrl
        mujoco.mj_step(m, d)
        # After mj_step, d.M / qfrc_bias / qfrc_constraint are those of the step just taken.
        kernels.velocity_change(d.qvel, self._dq0, self._inv_dt, self._ddq)
        mujoco.mj_mulM(m, d, self._Mddq, self._ddq)
        kernels.accumulate_link_torque(self._Mddq, self.armature, self._ddq, d.qfrc_bias,
                                       d.qfrc_constraint, self._tau_f, self.friction_in_tau_J,
                                       self._tau_acc)

    def _advance(self, dq_d: np.ndarray) -> None:
        """One 1 ms control period: the internal joint loop tracks dq_d."""
        self.q_d += dq_d * CONTROL_PERIOD_S
        self._tau_acc[:] = 0.0
        for _ in range(self.n_sub):
            kernels.velocity_command(dq_d, self._kp_over_kv, self.q_d, self.d.qpos, self._ctrl)
            self._substep(self._ctrl)
        self.tau_J = self._tau_acc / self.n_sub
        mujoco.mj_kinematics(self.m, self.d)
        self.time_ns += CONTROL_PERIOD_NS

    # ------------------------------------------------------------------ control

    def _brake(self) -> None:
        self.d.qvel[:] = 0.0

    def _measured_q(self) -> np.ndarray:
        return self.d.qpos[:7].copy()

    # ------------------------------------------------------------------ test helpers

    def set_joint_positions(self, q: np.ndarray) -> None:
        """Teleport the arm at rest (tests only: a real robot cannot do this). No time passes."""
        self.d.qpos[:7] = np.asarray(q, dtype=float)
        self.d.qvel[:] = 0.0
        self.dq_d = np.zeros(7)
        self.q_d = self.d.qpos[:7].copy()
        self.checker.reset(self.dq_d)
        self._refresh_static_torque()
