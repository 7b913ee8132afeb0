"""`MujocoBackend`: the simulated Panda + D435 + speckled workpiece of one seed.

Construct with the whole `peghole_cli.config.Config`.  Time advances only inside
``robot.control_joint_velocities`` (exactly 1 ms per period).  Sim-only extras for metrics and
tests: `ground_truth`, `sim_truth` (the true contact wrenches on the peg and on the whole tool,
`peghole_cli.interfaces.SimulatorTruth`), `_set_joint_positions` (teleport, tests only).
"""

from __future__ import annotations

import os
import warnings
from collections.abc import Callable

import mujoco  # after backends/mujoco/__init__.py has chosen MUJOCO_GL
import numpy as np

from peghole_cli.config import Config
from peghole_cli.interfaces import BackendBase, GroundTruth, SimulatorTruth
from peghole_cli.scene.robot_description import panda_urdf
from peghole_cli.scene.tool import finger_half_opening_m
from peghole_cli.scene.world import Scene, build_scene, image_noise_stream

from .camera import MujocoStereoCamera
from .config import MujocoBackendConfig
from .robot import MujocoRobot
from .world import (
    ARM_TYPE,
    PEG,
    TARGET_AWAY_M,
    TARGET_BODY,
    WORKPIECE_AWAY_M,
    WORKPIECE_BODY,
    build_model,
    quat,
)


def _warnings_to_stderr_only() -> None:
    """MuJoCo appends every warning to MUJOCO_LOG.TXT in the current directory as well as
    printing it, whatever --run-dir says; keep the printed copy (the run's log) only."""
    log = mujoco.MjLogConfig.get()
    log.logto_file = False
    log.set()


_warnings_to_stderr_only()  # before any model is loaded or stepped


def _contact_wrench(m: mujoco.MjModel, d: mujoco.MjData, on_body: Callable[[int], bool],
                    p_tip_base: np.ndarray) -> np.ndarray:
    """Sum of the contact forces the environment exerts on the geoms where ``on_body(geom)``
    holds, as [f; mu] at the tip (base frame).  A contact between two such geoms is internal and
    left out."""
    h = np.zeros(6)
    f6 = np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        on1, on2 = on_body(c.geom1), on_body(c.geom2)
        if on1 == on2:
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        frame = c.frame.reshape(3, 3)  # rows: normal (geom1 -> geom2), tangents
        f = frame.T @ f6[:3]
        tau = frame.T @ f6[3:]
        if on1:  # the force in the contact frame acts on geom2
            f, tau = -f, -tau
        h[:3] += f
        h[3:] += tau + np.cross(c.pos - p_tip_base, f)
    return h


def peg_contact_wrench(m: mujoco.MjModel, d: mujoco.MjData, peg_geom: int,
                       p_tip_base: np.ndarray) -> np.ndarray:
    """The contact wrench the environment exerts on the peg, as [f; mu] at the tip (base)."""
    return _contact_wrench(m, d, lambda g: g == peg_geom, p_tip_base)


def tool_contact_wrench(m: mujoco.MjModel, d: mujoco.MjData, p_tip_base: np.ndarray) -> np.ndarray:
    """The contact wrench of the world on the arm and tool (their geoms have contype 2), as
    [f; mu] at the tip (base)."""
    arm = m.geom_contype == ARM_TYPE
    return _contact_wrench(m, d, lambda g: bool(arm[g]), p_tip_base)


class MujocoBackend(BackendBase):
    name = "mujoco"
    config_model = MujocoBackendConfig

    def __init__(self, config: Config):
        bc = MujocoBackendConfig.of(config)
        if os.environ.get("MUJOCO_GL") != bc.render_gl:
            warnings.warn(f"MUJOCO_GL={os.environ.get('MUJOCO_GL')} (set before mujoco was "
                          f"imported) wins over backend.render_gl={bc.render_gl}",
                          stacklevel=2)
        self.config = config
        self.scene: Scene = build_scene(config)
        urdf = panda_urdf(self.scene.plant_dynamics, finger_half_opening_m(config.scene.peg))
        self.model = build_model(config, self.scene, urdf)
        self.data = mujoco.MjData(self.model)
        self.data.qpos[:7] = config.robot.q_home_rad
        self._peg = self.model.geom(PEG).id
        self._target_mocap = self.model.body_mocapid[self.model.body(TARGET_BODY).id]
        self._workpiece = self.model.body(WORKPIECE_BODY).id
        self._target_present = False
        self._robot = MujocoRobot(self.model, self.data, config, self.scene.plant_dynamics,
                                  contact_force_N=self._contact_force_norm)
        self._camera = MujocoStereoCamera(self.model, self.data, config.camera,
                                          image_noise_stream(config, False),
                                          clock=lambda: self._robot.time_ns)

    @property
    def robot(self) -> MujocoRobot:
        return self._robot

    @property
    def camera(self) -> MujocoStereoCamera:
        return self._camera

    def ground_truth(self) -> GroundTruth:
        return self.scene.ground_truth(self._target_present)

    def place_calibration_target(self, present: bool) -> None:
        """Move the target (a mocap body) to its place, or back below the table. No time passes.

        The cell is calibrated before a workpiece is placed: while the target is on the table the
        workpiece is below it and the image noise is the cell's (`image_noise_stream`), so that
        the calibration is a function of the cell alone (trials of one ``scene.cell_seed`` share
        it).  Taking the target away brings the workpiece and the placement's own noise back."""
        T = self.scene.T_base_target_placed
        self.data.mocap_pos[self._target_mocap] = T[:3, 3] if present else TARGET_AWAY_M
        self.data.mocap_quat[self._target_mocap] = quat(T[:3, :3]) if present else (1, 0, 0, 0)
        T_wp = self.scene.T_base_workpiece
        self.model.body_pos[self._workpiece] = (T_wp[:3, 3] + WORKPIECE_AWAY_M if present
                                                else T_wp[:3, 3])
        if bool(present) != self._target_present:
            self._camera.rng = image_noise_stream(self.config, bool(present))
        self._target_present = bool(present)
        mujoco.mj_forward(self.model, self.data)

    def T_base_pegtip(self) -> np.ndarray:
        """True peg tip pose in the base frame (sim only)."""
        return self._robot.read_once().O_T_EE @ self.scene.T_flange_pegtip

    def sim_truth(self) -> SimulatorTruth:
        return self

    def peg_contact_wrench(self) -> np.ndarray:
        """True wrench [f (N); mu (N m)] of the environment on the peg, at the tip, base frame.

        Sim only (metrics/tests). Contacts are those of the last physics step.
        """
        return peg_contact_wrench(self.model, self.data, self._peg, self.T_base_pegtip()[:3, 3])

    contact_wrench = peg_contact_wrench  # the name the FCI emulator and older tests use

    def tool_contact_wrench(self) -> np.ndarray:
        """True wrench of ALL world contacts on the arm and tool (peg, fingers, camera) at the
        peg tip, base frame: what the momentum observer sees (sim only, metrics)."""
        return tool_contact_wrench(self.model, self.data, self.T_base_pegtip()[:3, 3])

    def _contact_force_norm(self) -> float:
        return float(np.linalg.norm(self.contact_wrench()[:3])) if self.data.ncon else 0.0

    def _set_joint_positions(self, q: np.ndarray) -> None:
        """Teleport the arm, at rest (TESTS ONLY: no time passes, no motion is simulated)."""
        self._robot.set_joint_positions(q)

    def close(self) -> None:
        self._camera.close()
