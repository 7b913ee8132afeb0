"""The simulated Panda: libfranka's joint-velocity interface on a pybullet plant.

The emulated internal controller of the Panda is, per joint (as in the MuJoCo backend),

    tau_motor = g(q) + K_v (dq_d - dq) + K_p (q_d - q),   q_d = q_start + integral of dq_d,

applied with ``TORQUE_CONTROL`` after the default velocity motors are switched off.  pybullet
integrates applied torques explicitly and has no rotor inertia, so with the stiff gains of the
real loop an explicit evaluation at 1 ms would be unstable on the light wrist joints.  The loop is
therefore evaluated implicitly: the torque is the one the law gives at the END of the step, with
``dq+`` predicted from the plant's own M(q), bias C dq + g and the Gaz friction linearised about
dq (semi-implicit Euler, pybullet's integrator, so without contact the prediction is exact):

    (M/dt + K_v + dt K_p + dtau_f/ddq) dq+ = M dq/dt - C dq - tau_f(dq) + dtau_f/ddq dq
                                             + K_v dq_d + K_p (q_d - q).

The friction acts on the motor side of the joint torque sensor, so the link-side torque is

    tau_J = M ddq + C dq + g - J^T h = tau_motor - tau_f

which is, by pybullet's own equation of motion of the step (constraint impulses included), the
torque applied to the joints: it is reported as such, averaged over the physics sub-steps.
"""

from __future__ import annotations

import numpy as np
import pybullet as p

from backends.simloop import SimulatedPandaLoop
from peghole_cli.config import Config
from peghole_cli.control._kernels import gaz_friction, gaz_friction_slope
from peghole_cli.interfaces import (
    CONTROL_PERIOD_NS,
    CONTROL_PERIOD_S,
    RobotState,
)
from peghole_cli.limits import JointLimitChecker
from peghole_cli.scene.robot_description import PandaDynamics

from .config import PybulletBackendConfig
from .world import World

LOG_LENGTH = 50
EFFORT_NM = np.array([87.0, 87.0, 87.0, 87.0, 12.0, 12.0, 12.0])


def gaz_friction_and_slope(dq: np.ndarray, phi1, phi2, phi3) -> tuple[np.ndarray, np.ndarray]:
    """Gaz friction tau_f(dq) and its derivative: the controller model's one kernel of each."""
    dq = np.asarray(dq, dtype=float)
    tau_f, slope = np.empty_like(dq), np.empty_like(dq)
    gaz_friction(dq, phi1, phi2, phi3, tau_f)
    gaz_friction_slope(dq, phi1, phi2, phi3, slope)
    return tau_f, slope


class PybulletRobot(SimulatedPandaLoop):
    """`peghole_cli.interfaces.Robot` on the pybullet client owned by the backend."""

    def __init__(self, client: int, world: World, config: Config, dynamics: PandaDynamics,
                 contact_force_N=None):
        self.c, self.w = client, world
        bcfg = PybulletBackendConfig.of(config)
        self.dt = bcfg.timestep_s
        self.n_sub = int(round(CONTROL_PERIOD_S / self.dt))
        if abs(self.n_sub * self.dt - CONTROL_PERIOD_S) > 1e-12:
            raise ValueError("backend.timestep_s must divide the 1 ms control period")
        self.kv = np.array(bcfg.velocity_gain_Nm_s_per_rad)
        self.kp = np.array(bcfg.position_gain_Nm_per_rad)
        self.reflex_force_N = bcfg.reflex_contact_force_N
        self._contact_force_N = contact_force_N
        self.phi = (dynamics.phi1_Nm, dynamics.phi2_s_per_rad, dynamics.phi3_rad_per_s)
        self.joints = list(world.arm_joints)
        self._zeros = [0.0] * 7
        self.checker = JointLimitChecker()
        self.time_ns = 0
        self._init_loop(LOG_LENGTH)
        self.q_d = np.zeros(7)
        self.tau_J = np.zeros(7)
        self.set_joint_positions(np.array(config.robot.q_home_rad))

    # ------------------------------------------------------------------ state

    def _q_dq(self) -> tuple[np.ndarray, np.ndarray]:
        states = p.getJointStates(self.w.robot, self.joints, physicsClientId=self.c)
        return (np.array([s[0] for s in states]), np.array([s[1] for s in states]))

    def _O_T_EE(self) -> np.ndarray:
        ls = p.getLinkState(self.w.robot, self.w.flange_link, computeForwardKinematics=True,
                            physicsClientId=self.c)
        T = np.eye(4)
        T[:3, :3] = np.array(p.getMatrixFromQuaternion(ls[5])).reshape(3, 3)
        T[:3, 3] = ls[4]
        return T

    def read_once(self) -> RobotState:
        q, dq = self._q_dq()
        return RobotState(time_ns=self.time_ns, q=q, dq=dq, tau_J=self.tau_J.copy(),
                          dq_d=self.dq_d.copy(), O_T_EE=self._O_T_EE(), robot_mode=self.mode)

    def _gravity(self, q: np.ndarray) -> np.ndarray:
        return np.array(p.calculateInverseDynamics(self.w.robot, q.tolist(), self._zeros,
                                                   self._zeros, physicsClientId=self.c))

    # ------------------------------------------------------------------ physics

    def _substep(self, dq_d: np.ndarray) -> np.ndarray:
        """One physics step of the implicit joint loop; returns the applied (link-side) torque."""
        c, r = self.c, self.w.robot
        q, dq = self._q_dq()
        ql, dql = q.tolist(), dq.tolist()
        M = np.array(p.calculateMassMatrix(r, ql, physicsClientId=c))
        bias = np.array(p.calculateInverseDynamics(r, ql, dql, self._zeros, physicsClientId=c))
        g = self._gravity(q)
        tau_f, slope = gaz_friction_and_slope(dq, *self.phi)
        dt = self.dt
        A = M / dt
        A[np.diag_indices(7)] += self.kv + dt * self.kp + slope
        rhs = (M @ dq) / dt - (bias - g) - tau_f + slope * dq + self.kv * dq_d \
            + self.kp * (self.q_d - q)
        dq_next = np.linalg.solve(A, rhs)
        tau_motor = g + self.kv * (dq_d - dq_next) + self.kp * (self.q_d - q - dt * dq_next)
        tau = np.clip(tau_motor, -EFFORT_NM, EFFORT_NM) - (tau_f + slope * (dq_next - dq))
        p.setJointMotorControlArray(r, self.joints, p.TORQUE_CONTROL, forces=tau.tolist(),
                                    physicsClientId=c)
        p.stepSimulation(physicsClientId=c)
        return tau

    def _advance(self, dq_d: np.ndarray) -> None:
        """One 1 ms control period: the internal joint loop tracks dq_d."""
        acc = np.zeros(7)
        for _ in range(self.n_sub):
            self.q_d += dq_d * self.dt
            acc += self._substep(dq_d)
        self.tau_J = acc / self.n_sub
        self.time_ns += CONTROL_PERIOD_NS

    # ------------------------------------------------------------------ control

    def _hold_still(self) -> None:
        q, _ = self._q_dq()
        for j, qi in zip(self.joints, q):
            p.resetJointState(self.w.robot, j, qi, 0.0, physicsClientId=self.c)

    def _brake(self) -> None:
        self._hold_still()

    def _measured_q(self) -> np.ndarray:
        return self._q_dq()[0]

    # ------------------------------------------------------------------ test helpers

    def set_joint_positions(self, q: np.ndarray) -> None:
        """Teleport the arm at rest (tests only: a real robot cannot do this). No time passes."""
        q = np.asarray(q, dtype=float)
        for j, qi in zip(self.joints, q):
            p.resetJointState(self.w.robot, j, qi, 0.0, physicsClientId=self.c)
        self.dq_d = np.zeros(7)
        self.q_d = q.copy()
        self.checker.reset(self.dq_d)
        self.tau_J = self._gravity(q)  # at rest, contact-free: g(q)
