"""The backend-neutral simulated world, seeded by ``scene.seed``: same seed → same world.

`build_scene` draws, from independent random streams of the seed, the workpiece placement, the
speckle and the image noise generator the backend uses; the plant perturbations (masses,
friction, camera mount, load) and the image noise while the calibration target is placed come
from the cell's seed (``scene.cell_seed``, else ``scene.seed``): they belong to the cell, not to
the placement, so trials of one cell can share its calibration.  `Scene.ground_truth` is for
metrics and tests only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from peghole_cli.config import Config, Perturbation, PlacementConfig
from peghole_cli.geometry import pose, rpy_matrix
from peghole_cli.interfaces import GroundTruth, HoleTruth
from peghole_cli.scene.robot_description import PandaDynamics, nominal_dynamics, perturbed_dynamics
from peghole_cli.scene.target import CalibrationTarget, make_target, placed_T_base_target
from peghole_cli.scene.tool import nominal_T_flange_camera, nominal_T_flange_pegtip
from peghole_cli.scene.workpiece import Workpiece, make_workpiece

STREAMS = {"placement": 0, "speckle": 1, "perturbation": 2, "noise": 3, "calibration_noise": 4,
           "appearance": 5, "appearance_cell": 6}


def stream(seed: int, name: str) -> np.random.Generator:
    """An independent generator per purpose, so adding draws to one never shifts another."""
    return np.random.default_rng([int(seed) & 0xFFFFFFFF, STREAMS[name]])


def sample_T_base_workpiece(cfg: PlacementConfig, table_height_m: float,
                            rng: np.random.Generator) -> np.ndarray:
    """Nominal pose + uniform offset within ± the uncertainty in x, y and yaw."""
    dx, dy = rng.uniform(-cfg.uncertainty_xy_m, cfg.uncertainty_xy_m, size=2)
    dyaw = rng.uniform(-cfg.uncertainty_yaw_deg, cfg.uncertainty_yaw_deg)
    x, y, _ = cfg.nominal_xyz_m
    yaw = np.deg2rad(cfg.nominal_yaw_deg + dyaw)
    return pose(rpy_matrix((0.0, 0.0, yaw)), np.array([x + dx, y + dy, table_height_m]))


def nominal_T_base_workpiece(cfg: PlacementConfig, table_height_m: float) -> np.ndarray:
    x, y, _ = cfg.nominal_xyz_m
    return pose(rpy_matrix((0.0, 0.0, np.deg2rad(cfg.nominal_yaw_deg))),
                np.array([x, y, table_height_m]))


def image_noise_stream(config: Config, target_placed: bool) -> np.random.Generator:
    """The simulated imagers' noise: the cell's stream while the calibration target is on the
    table (the calibration belongs to the cell, so trials of one cell share it), the
    placement's own otherwise (a scan sees the same noise whether the calibration ran in this
    process or was shared)."""
    sc = config.scene
    return stream(sc.cell, "calibration_noise") if target_placed else stream(sc.seed, "noise")


def perturb_mount(T_flange_camera: np.ndarray, pert: Perturbation,
                  rng: np.random.Generator) -> np.ndarray:
    """True camera mount = nominal composed with a small random rigid error (mount frame): a
    rotation vector and a translation, per axis ``N(0, std)`` or, with ``distribution:
    uniform``, ``U(-bound, bound)`` (``camera_mount_deg`` / ``_mm``)."""
    if not pert.enabled:
        return T_flange_camera

    def unit() -> np.ndarray:
        if pert.distribution == "uniform":
            return rng.uniform(-1.0, 1.0, 3)
        return rng.standard_normal(3)

    rotvec = np.deg2rad(pert.camera_mount_deg) * unit()
    dp = 1e-3 * pert.camera_mount_mm * unit()
    return T_flange_camera @ pose(Rotation.from_rotvec(rotvec).as_matrix(), dp)


def speckle_radius_m(config: Config) -> float:
    """Speckle radius on the sheet that images to ``speckle_radius_px`` at the scan stand-off."""
    return config.scene.workpiece.speckle_radius_px * config.scan.stand_off_m / config.camera.fx_px


@dataclass(frozen=True)
class Scene:
    """The world of one seed. ``T_flange_*`` are the TRUE (plant) frames."""

    config: Config
    workpiece: Workpiece
    T_base_workpiece: np.ndarray
    T_flange_pegtip: np.ndarray
    T_flange_camera: np.ndarray
    target: CalibrationTarget
    T_base_target_placed: np.ndarray
    plant_dynamics: PandaDynamics

    @property
    def T_base_holes(self) -> np.ndarray:
        return self.T_base_workpiece @ self.workpiece.T_workpiece_hole

    def ground_truth(self, target_present: bool) -> GroundTruth:
        d = self.workpiece.config.hole_diameter_m
        holes = tuple(HoleTruth(T.copy(), d) for T in self.T_base_holes)
        return GroundTruth(
            T_base_workpiece=self.T_base_workpiece.copy(),
            holes=holes,
            T_flange_camera=self.T_flange_camera.copy(),
            T_flange_pegtip=self.T_flange_pegtip.copy(),
            T_base_target=self.T_base_target_placed.copy() if target_present else None,
            extras={"target_corners_target_m": self.target.corners_target_m.copy(),
                    "seed": self.config.scene.seed},
        )


def build_scene(config: Config) -> Scene:
    sc = config.scene
    pert = getattr(config.backend, "perturbation", Perturbation())
    seed = sc.seed
    wp = make_workpiece(sc.workpiece, speckle_radius_m(config), stream(seed, "speckle"))
    T_bw = sample_T_base_workpiece(sc.placement, sc.table_height_m, stream(seed, "placement"))
    rng_p = stream(sc.cell, "perturbation")
    dyn = perturbed_dynamics(nominal_dynamics(config.robot), pert, rng_p)
    T_fc = perturb_mount(nominal_T_flange_camera(config.camera), pert, rng_p)
    target = make_target(sc.target)
    return Scene(config, wp, T_bw, nominal_T_flange_pegtip(sc.peg), T_fc, target,
                 placed_T_base_target(target), dyn)
