"""`PybulletBackend`: the simulated Panda + D435 + speckled workpiece of one seed, on pybullet.

Construct with the whole `peghole_cli.config.Config`.  DIRECT mode (no GUI); the robot is the
shared robot description (`peghole_cli.scene.robot_description.panda_urdf`) and the world the
backend-neutral `Scene`, as in the MuJoCo backend.  Time advances only inside
``robot.control_joint_velocities`` (exactly 1 ms per period).  Sim-only extras for metrics and
tests: `ground_truth`, `sim_truth` (`peghole_cli.interfaces.SimulatorTruth`: the true contact
wrenches on the peg and on the whole tool), `distance_to_workpiece`, `_set_joint_positions`
(teleport, tests only).
"""

from __future__ import annotations

import shutil
import tempfile
from contextlib import nullcontext
from pathlib import Path

import numpy as np
import pybullet as p

from peghole_cli.config import Config
from peghole_cli.interfaces import BackendBase, GroundTruth, SimulatorTruth
from peghole_cli.scene.robot_description import panda_urdf
from peghole_cli.scene.tool import finger_half_opening_m
from peghole_cli.scene.world import Scene, build_scene, image_noise_stream

from .camera import PybulletStereoCamera, load_renderer, quiet_plugin_output, unload_renderer
from .config import PybulletBackendConfig
from .robot import PybulletRobot
from .world import TARGET_AWAY_M, WORKPIECE_AWAY_M, build_world, xyzw


def peg_contact_wrench(client: int, body: int, link: int | None,
                       p_tip_base: np.ndarray) -> np.ndarray:
    """Sum of the contact forces the environment exerts on a link (every link of ``body`` for
    ``link=None``), as [f; mu] at the tip (base).

    pybullet's contact normal points from B to A, so the normal force on A (the link) is +f_n n;
    the solver applies the friction impulses to A along ``lateralFrictionDir1/2`` (and the
    opposite to B), so they add with a plus sign too.
    """
    h = np.zeros(6)
    only = {} if link is None else {"linkIndexA": link}
    for cp in p.getContactPoints(bodyA=body, physicsClientId=client, **only):
        f = cp[9] * np.asarray(cp[7]) + cp[10] * np.asarray(cp[11]) + cp[12] * np.asarray(cp[13])
        h[:3] += f
        h[3:] += np.cross(np.asarray(cp[5]) - p_tip_base, f)
    return h


class PybulletBackend(BackendBase):
    name = "pybullet"
    config_model = PybulletBackendConfig

    def __init__(self, config: Config):
        bc = PybulletBackendConfig.of(config)
        self.config = config
        self.scene: Scene = build_scene(config)
        self._tmp = Path(tempfile.mkdtemp(prefix="peghole_pybullet_"))
        self.client = p.connect(p.DIRECT)
        self._render_plugin = None
        try:
            # Before any visual shape exists: the EGL plugin draws only shapes created after it.
            renderer, self._render_plugin = load_renderer(self.client, bc.renderer)
            urdf = panda_urdf(self.scene.plant_dynamics, finger_half_opening_m(config.scene.peg))
            # The EGL plugin prints its GL strings when it converts the first visual shapes.
            with quiet_plugin_output() if self._render_plugin is not None else nullcontext():
                self.world = build_world(self.client, self.scene, urdf, self._tmp)
            self._target_present = False
            self._robot = PybulletRobot(self.client, self.world, config, self.scene.plant_dynamics,
                                        contact_force_N=self._contact_force_norm)
            self._camera = PybulletStereoCamera(self.client, config.camera,
                                                self.scene.T_flange_camera, self._robot._O_T_EE,
                                                image_noise_stream(config, False),
                                                clock=lambda: self._robot.time_ns,
                                                renderer=renderer)
        except Exception:
            self.close()
            raise

    @property
    def robot(self) -> PybulletRobot:
        return self._robot

    @property
    def camera(self) -> PybulletStereoCamera:
        return self._camera

    def ground_truth(self) -> GroundTruth:
        return self.scene.ground_truth(self._target_present)

    def place_calibration_target(self, present: bool) -> None:
        """Move the target to its place, or back below the table. No time passes."""
        T = self.scene.T_base_target_placed
        pos = T[:3, 3] if present else TARGET_AWAY_M
        quat = xyzw(T[:3, :3]) if present else (0.0, 0.0, 0.0, 1.0)
        p.resetBasePositionAndOrientation(self.world.target, list(pos), list(quat),
                                          physicsClientId=self.client)
        # As on MuJoCo: the cell is calibrated without the workpiece on the table and with the
        # cell's noise stream, so the calibration depends on the cell alone.
        T_wp = self.scene.T_base_workpiece
        p_wp = T_wp[:3, 3] + (WORKPIECE_AWAY_M if present else 0.0)
        for body in self.world.workpiece_all:
            p.resetBasePositionAndOrientation(body, p_wp.tolist(), xyzw(T_wp[:3, :3]),
                                              physicsClientId=self.client)
        if bool(present) != self._target_present:
            self._camera.rng = image_noise_stream(self.config, bool(present))
        self._target_present = bool(present)

    def T_base_pegtip(self) -> np.ndarray:
        """True peg tip pose in the base frame (sim only)."""
        return self._robot.read_once().O_T_EE @ self.scene.T_flange_pegtip

    def sim_truth(self) -> SimulatorTruth:
        return self

    def peg_contact_wrench(self) -> np.ndarray:
        """True wrench [f (N); mu (N m)] of the environment on the peg, at the tip, base frame.

        Sim only (metrics/tests). Contacts are those of the last physics step.
        """
        return peg_contact_wrench(self.client, self.world.robot, self.world.peg_link,
                                  self.T_base_pegtip()[:3, 3])

    contact_wrench = peg_contact_wrench  # the name older tests use

    def tool_contact_wrench(self) -> np.ndarray:
        """True wrench of ALL world contacts on the arm and tool (peg, fingers, camera) at the
        peg tip, base frame: what the momentum observer sees (sim only, metrics)."""
        return peg_contact_wrench(self.client, self.world.robot, None,
                                  self.T_base_pegtip()[:3, 3])

    def distance_to_workpiece(self, part: str, max_m: float = 0.01) -> float:
        """Signed distance [m] of the peg or the fingers (``part``: "peg" | "fingers") to the
        workpiece's collision geometry, negative when they overlap; ``inf`` beyond ``max_m``.

        Sim only (metrics/tests): the geometry the contacts see, queried at the current state.
        """
        links = {"peg": (self.world.peg_link,), "fingers": self.world.finger_links}[part]
        return min((cp[8] for body in self.world.workpiece for link in links
                    for cp in p.getClosestPoints(self.world.robot, body, max_m, linkIndexA=link,
                                                 physicsClientId=self.client)),
                   default=float("inf"))

    def _contact_force_norm(self) -> float:
        return float(np.linalg.norm(self.contact_wrench()[:3]))

    def _set_joint_positions(self, q: np.ndarray) -> None:
        """Teleport the arm, at rest (TESTS ONLY: no time passes, no motion is simulated)."""
        self._robot.set_joint_positions(q)

    def close(self) -> None:
        if self.client is not None and self.client >= 0:
            if p.isConnected(self.client):
                unload_renderer(self.client, self._render_plugin)
                p.disconnect(self.client)
            self.client = None
        shutil.rmtree(self._tmp, ignore_errors=True)
