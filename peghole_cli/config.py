"""The typed configuration: pydantic v2 models of the YAML file, loading and ``--set`` overrides.

Every user-facing field has units in its name and a description.  Unknown keys are errors
(``extra="forbid"``).  Defaults are the physical task of DESIGN §1, so an empty YAML file is the
default MuJoCo run.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from peghole_cli.errors import ConfigError


class Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=False, validate_assignment=True)


Vec3 = tuple[float, float, float]
Vec7 = tuple[float, float, float, float, float, float, float]
Vec6 = tuple[float, float, float, float, float, float]


# ============================================================================ backends


class Perturbation(Section):
    """Deliberate plant/model mismatch, to emulate identification and calibration error."""

    enabled: bool = Field(False, description="Apply the perturbations below to the simulated plant.")
    link_mass_rel: float = Field(0.0, ge=0.0, le=0.5, description="Relative std of link-mass errors (plant vs model).")
    friction_rel: float = Field(0.0, ge=0.0, le=1.0, description="Relative std of Gaz friction-parameter errors.")
    camera_mount_mm: float = Field(0.0, ge=0.0, le=20.0, description="Std of the camera-mount translation error [mm].")
    camera_mount_deg: float = Field(0.0, ge=0.0, le=5.0, description="Std of the camera-mount rotation error [deg].")
    load_mass_kg: float = Field(0.0, ge=-1.0, le=1.0, description="Mass added to the load (gripper+peg) in the plant [kg].")


class MujocoBackendConfig(Section):
    kind: Literal["mujoco"] = "mujoco"
    timestep_s: float = Field(0.001, gt=0.0, le=0.001, description="Physics time step [s]; the 1 ms control period is an integer number of steps.")
    velocity_gain_Nm_s_per_rad: Vec7 = Field(
        (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0),
        description="Gains of the emulated internal joint-velocity loop of the Panda [N m s/rad].",
    )
    position_gain_Nm_per_rad: Vec7 = Field(
        (3000.0, 3000.0, 3000.0, 3000.0, 1250.0, 750.0, 250.0),
        description="Gains on the integral of the joint-velocity error (the commanded velocity integrated from the motion start) of the emulated internal loop [N m/rad]; 0 gives a pure velocity loop.",
    )
    armature_kgm2: Vec7 = Field(
        (0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05),
        description="Reflected rotor inertia of each joint in the plant (motor side of the torque sensor) [kg m^2].",
    )
    tau_J_includes_friction: bool = Field(False, description="Report tau_J with the Gaz joint friction inside it (friction on the link side of the torque sensor); default: friction is on the motor side, so tau_J = M ddq + C dq + g - J^T h.")
    reflex_contact_force_N: float = Field(150.0, ge=0.0, description="Cartesian reflex: abort a motion when the true contact force on the tool exceeds this (0 = off) [N].")
    perturbation: Perturbation = Field(default_factory=Perturbation, description="Plant/model mismatch.")
    render_gl: Literal["egl", "osmesa", "glfw"] = Field("egl", description="MuJoCo OpenGL backend for offscreen rendering (MUJOCO_GL).")


class PybulletBackendConfig(Section):
    kind: Literal["pybullet"] = "pybullet"
    timestep_s: float = Field(0.001, gt=0.0, le=0.001, description="Physics time step [s]; the 1 ms control period is an integer number of steps.")
    velocity_gain_Nm_s_per_rad: Vec7 = Field(
        (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0),
        description="Gains of the emulated internal joint-velocity loop of the Panda [N m s/rad] (evaluated implicitly: pybullet has no rotor inertia).",
    )
    position_gain_Nm_per_rad: Vec7 = Field(
        (3000.0, 3000.0, 3000.0, 3000.0, 1250.0, 750.0, 250.0),
        description="Gains on the integral of the joint-velocity error of the emulated internal loop [N m/rad]; 0 gives a pure velocity loop.",
    )
    reflex_contact_force_N: float = Field(150.0, ge=0.0, description="Cartesian reflex: abort a motion when the true contact force on the peg exceeds this (0 = off) [N].")
    perturbation: Perturbation = Field(default_factory=Perturbation, description="Plant/model mismatch.")


class LibfrankaStubConfig(Section):
    kind: Literal["libfranka_stub"] = "libfranka_stub"
    driver: Literal["emulated", "pylibfranka"] = Field("emulated", description="'pylibfranka': a real Panda through libfranka's Python bindings (not verified on hardware yet); 'emulated': an in-process kinematic FCI stand-in for dry runs of the hardware code path.")
    camera: Literal["emulated", "realsense"] = Field("emulated", description="'realsense': a D435 through pyrealsense2 (IR pair, Y8, emitter off; not verified on hardware yet); 'emulated': seeded speckle frames for dry runs.")
    robot_ip: str = Field("172.16.0.2", description="Address of the Panda's control box (FCI).")
    camera_serial: str | None = Field(None, description="Serial number of the D435 to open; the first one found if unset.")


class ReplayBackendConfig(Section):
    kind: Literal["replay"] = "replay"
    recording: str = Field("", description="Path of the MCAP recording to serve.")
    atol: float = Field(0.0, ge=0.0, description="Absolute tolerance when comparing replayed commands with recorded ones (0 = bit-exact).")


BackendConfig = Annotated[
    MujocoBackendConfig | PybulletBackendConfig | LibfrankaStubConfig | ReplayBackendConfig,
    Field(discriminator="kind"),
]


# ============================================================================ world


class WorkpieceConfig(Section):
    length_m: float = Field(0.25, gt=0.05, lt=0.6, description="Sheet size along its x axis [m].")
    width_m: float = Field(0.16, gt=0.05, lt=0.4, description="Sheet size along its y axis [m].")
    thickness_m: float = Field(0.002, gt=0.0005, lt=0.01, description="Sheet thickness [m].")
    n_holes: int = Field(4, ge=1, le=8, description="Number of holes.")
    hole_diameter_m: float = Field(0.0124, gt=0.002, lt=0.05, description="Hole diameter [m].")
    speckle_radius_px: float = Field(2.0, gt=0.5, lt=10.0, description="Mean speckle radius in the image at the scan stand-off [px].")
    speckle_coverage: float = Field(0.5, gt=0.1, lt=0.9, description="Fraction of the surface covered by black speckles.")
    texture_px: int = Field(4096, ge=512, le=16384, description="Speckle texture resolution along the sheet length [px].")
    base_height_m: float = Field(0.05, gt=0.0, lt=0.3, description="Height of the flat region's top surface above the table; the sheet stands on its bent-down end flanges [m].")
    flat_length_m: float = Field(0.10, gt=0.03, lt=0.5, description="Length of the flat region (developed) [m].")
    bend_radius_m: float = Field(0.12, gt=0.03, lt=1.0, description="Radius of the cylindrical bend between the flat and the tilted region [m].")
    bend_angle_deg: float = Field(30.0, ge=0.0, le=60.0, description="Bend angle: tilt of the last flat region [deg].")


class PegConfig(Section):
    diameter_m: float = Field(0.0122, gt=0.002, lt=0.05, description="Peg diameter [m].")
    length_m: float = Field(0.030, gt=0.005, lt=0.2, description="Cylindrical part δ of the peg (paper Fig. 2) [m].")
    chamfer_m: float = Field(0.001, ge=0.0, lt=0.005, description="45° tip chamfer [m].")
    mass_kg: float = Field(0.05, gt=0.0, lt=2.0, description="Peg mass [m].")
    grasp_depth_m: float = Field(0.015, gt=0.0, lt=0.05, description="Length of the peg held between the closed fingers, above the cylindrical part δ [m].")


class PlacementConfig(Section):
    nominal_xyz_m: Vec3 = Field((0.55, 0.0, 0.0), description="Nominal workpiece position in the base frame (on the table) [m].")
    nominal_yaw_deg: float = Field(0.0, description="Nominal workpiece yaw [deg].")
    uncertainty_xy_m: float = Field(0.04, ge=0.0, le=0.2, description="True position is nominal ± this in x and y [m].")
    uncertainty_yaw_deg: float = Field(15.0, ge=0.0, le=90.0, description="True yaw is nominal ± this [deg].")


class TargetConfig(Section):
    pattern: Literal["checkerboard", "charuco"] = Field("checkerboard", description="Calibration target type.")
    rows: int = Field(7, ge=3, le=30, description="Inner corners along the target's y axis.")
    cols: int = Field(10, ge=3, le=30, description="Inner corners along the target's x axis.")
    square_m: float = Field(0.012, gt=0.002, lt=0.1, description="Square size [m].")
    xyz_m: Vec3 = Field((0.50, -0.30, 0.003), description="Centre of the target's printed face when placed, in the base frame [m] (default: on the table beside the workpiece, clear of its placement uncertainty).")
    yaw_deg: float = Field(0.0, description="Yaw of the placed target about the base z axis [deg].")


class SceneConfig(Section):
    seed: int = Field(0, description="Seed of the simulated placement, speckle and noise; the same seed gives the same world.")
    table_height_m: float = Field(0.0, description="Table top height in the base frame [m].")
    workpiece: WorkpieceConfig = Field(default_factory=WorkpieceConfig, description="The speckled sheet.")
    peg: PegConfig = Field(default_factory=PegConfig, description="The peg held in the gripper.")
    placement: PlacementConfig = Field(default_factory=PlacementConfig, description="Where the workpiece lies.")
    target: TargetConfig = Field(default_factory=TargetConfig, description="Planar calibration target.")


class CameraConfig(Section):
    width_px: int = Field(1280, ge=64, le=4096, description="Image width [px].")
    height_px: int = Field(720, ge=48, le=4096, description="Image height [px].")
    fx_px: float = Field(640.0, gt=10.0, description="Focal length x [px].")
    fy_px: float = Field(640.0, gt=10.0, description="Focal length y [px].")
    baseline_m: float = Field(0.050, gt=0.005, lt=0.5, description="Stereo baseline, left (master) to right [m].")
    noise_sigma_gl: float = Field(2.0, ge=0.0, le=20.0, description="Gaussian sensor noise [grey levels].")
    exposure: float = Field(1.0, gt=0.05, lt=5.0, description="Relative exposure (gain on the rendered radiance).")
    mount_xyz_m: Vec3 = Field((0.035355, -0.035355, 0.07), description="Nominal position of the left imager in the flange frame [m] (beside the hand, 50 mm off the peg axis across the finger direction, lens 70 mm below the flange so fingers and peg stay out of view).")
    mount_rpy_deg: Vec3 = Field((0.0, 0.0, 45.0), description="Nominal orientation (roll, pitch, yaw; URDF fixed-axis XYZ) of the left imager's optical frame in the flange frame [deg]; default: looking along the peg (flange z), baseline along the finger direction.")


class RobotConfig(Section):
    q_home_rad: Vec7 = Field(
        (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398),
        description="Start/home joint configuration [rad].",
    )
    load_mass_kg: float = Field(0.9, gt=0.0, lt=3.0, description="Gripper + camera support + peg mass on the flange [kg].")
    load_com_m: Vec3 = Field((0.0, 0.0, 0.06), description="Centre of mass of the load in the flange frame [m].")
    load_inertia_kgm2: Vec3 = Field((0.004, 0.004, 0.002), description="Principal barycentric inertia of the load along the flange axes (Ixx, Iyy, Izz) [kg m^2].")


# ============================================================================ stages


class CalibrateConfig(Section):
    n_views: int = Field(30, ge=3, le=200, description="Robot poses viewing the target (Zhang's method, paper: 30).")
    stand_off_m: float = Field(0.30, gt=0.1, lt=1.0, description="Distance camera-target [m].")
    max_tilt_deg: float = Field(30.0, ge=0.0, le=60.0, description="Largest view tilt relative to the target normal [deg].")
    max_roll_deg: float = Field(35.0, ge=0.0, le=90.0, description="Largest turn of the camera about its optical axis between views [deg] (rotations about varied axes condition the hand-eye problem).")
    min_views: int = Field(10, ge=3, le=200, description="Fewest views with the whole target found in both images; fewer is an error.")
    settle_s: float = Field(0.1, ge=0.0, le=5.0, description="Time to wait still before each capture [s].")
    speed_scale: float = Field(0.5, gt=0.0, le=1.0, description="Fraction of the libfranka joint velocity/acceleration/jerk limits the moves between views may use.")
    distortion_model: Literal["none", "k1k2", "k1k2p1p2", "k1k2p1p2k3"] = Field("k1k2p1p2", description="Lens distortion coefficients estimated (OpenCV's Brown-Conrady order; the others are held at 0).")
    refine_hand_eye: bool = Field(True, description="Refine the best cv2.calibrateHandEye result by nonlinear least squares on the reprojection error of both imagers.")


class ScanConfig(Section):
    n_views: int = Field(4, ge=2, le=32, description="Viewpoints on the semi-sphere over the nominal workpiece.")
    stand_off_m: float = Field(0.30, gt=0.1, lt=1.0, description="Camera distance from the nominal workpiece centre [m].")
    min_overlap: float = Field(0.5, ge=0.0, le=1.0, description="Least overlap of contiguous views.")
    settle_s: float = Field(0.2, ge=0.0, le=5.0, description="Time to wait still before each capture [s].")
    tilt_deg: float = Field(15.0, ge=0.0, le=60.0, description="Polar angle of the viewpoints on the semi-sphere, from the vertical through the nominal workpiece centre [deg].")
    start_azimuth_deg: float = Field(180.0, description="Azimuth of the first viewpoint about the vertical, from the base x axis [deg] (180: on the robot's side).")
    speed_scale: float = Field(0.5, gt=0.0, le=1.0, description="Fraction of the libfranka joint velocity/acceleration/jerk limits the moves between views may use.")
    image_margin_px: float = Field(30.0, ge=0.0, le=300.0, description="A point counts as seen only this far inside the image border [px].")


class DetectConfig(Section):
    model: str = Field("builtin", description="ONNX detector file, or 'builtin' for the shipped model.")
    score_threshold: float = Field(0.5, gt=0.0, lt=1.0, description="Operating score threshold.")
    nms_iou: float = Field(0.45, gt=0.0, lt=1.0, description="IoU of non-maximum suppression.")
    threads: int = Field(2, ge=1, le=64, description="onnxruntime intra-op threads of the detector.")


class ReconstructConfig(Section):
    grid_step_px: int = Field(5, ge=1, le=50, description="DIC grid pitch on the left image [px].")
    subset_px: int = Field(21, ge=7, le=101, description="DIC subset size [px] (odd).")
    shape: Literal["affine", "quadratic"] = Field("affine", description="Subset shape function.")
    min_zncc: float = Field(0.9, gt=0.0, lt=1.0, description="Points below this ZNCC are invalid.")
    texture_min_std_gl: float = Field(6.0, ge=0.0, le=100.0, description="Subsets must lie wholly on speckle: pixels whose 7 x 7 grey-level std is below this (plain table, a hole's dark disc) are masked out, and the grid covers only the textured region [grey levels]; 0 disables.")
    hole_mask_margin_px: float = Field(3.0, ge=0.0, le=50.0, description="Subsets touching the ellipse inscribed in a detected hole's box, grown by this much, are masked out [px].")


class LocalizeConfig(Section):
    target_hole: int | Literal["best"] = Field("best", description="Hole to insert into: an index, or 'best' (best-conditioned).")
    annulus_m: tuple[float, float] = Field((0.009, 0.018), description="Inner/outer radius of the surface annulus for the hole axis fit [m].")
    surface_model: Literal["quadric", "plane"] = Field("quadric", description="Local surface fitted in the annulus: a quadric height field (unbiased on a bend) or a plane.")
    centre_method: Literal["ray_surface", "triangulation"] = Field("ray_surface", description="Hole centre: the viewing rays of every view and imager cut with the fitted surface, or the stereo triangulation of the centroids.")
    hole_diameter_m: float = Field(0.0124, ge=0.0, lt=0.1, description="Nominal (drawing) hole diameter, used only to correct the perspective shift of the centroid of a hole's image [m]; 0 disables the correction.")
    rim_weight: float = Field(0.5, ge=0.0, le=1.0, description="Weight of the multi-view rim fit in the hole centre, against the centroid rays' (1: the rim fit alone, 0: the rays alone). 0.5: the two have errors of the same size (0.045 / 0.050 mm mean over 160 simulated holes) and uncorrelated (correlation -0.05), so their mean is the minimum-variance combination: 0.035 mm mean, max 0.12 mm, where the rim fit alone gave 0.045 / 0.16.")
    rim_fusion_gate_m: float = Field(3e-4, gt=0.0, lt=0.01, description="Where the rim fit and the centroid rays disagree by more than this, the rays are taken to be off (a speckle cluster biasing a centroid by a pixel is ~0.5 mm at 300 mm) and the rim fit is used alone [m]; their normal disagreement is 0.05 mm median, 0.19 mm at the 95th percentile.")
    max_epipolar_px: float = Field(2.0, gt=0.0, le=50.0, description="Left/right centroids of one hole lie within this distance of each other's epipolar line [px].")
    max_depth_error_m: float = Field(0.01, gt=0.0, le=0.5, description="A left/right pair's triangulated depth must be within this of the reconstructed surface behind it [m].")
    cluster_radius_m: float = Field(0.005, gt=0.0, le=0.05, description="Estimates of one hole from different views agree within this distance [m].")


class ApproachConfig(Section):
    delta1_m: float = Field(0.03, gt=0.0, lt=0.3, description="Δ1: height of P1 above the hole along its axis [m].")
    k_alignment: float = Field(1.0, gt=0.0, description="k of eq. (8).")
    K_position: Vec3 = Field((150.0, 150.0, 150.0), description="K of eq. (8) (diagonal).")
    duration_s: float = Field(4.0, gt=0.1, lt=60.0, description="Duration of the trajectory to P1 [s] (to the pre-approach point P0 when pre_approach_m > 0).")
    pre_approach_m: float = Field(0.05, ge=0.0, lt=0.5, description="P0, the first waypoint, is this much farther out than P1 along the hole axis; the tip then moves down the axis to P1 (0: straight to P1) [m].")
    final_duration_s: float = Field(2.0, gt=0.1, lt=60.0, description="Duration of the segment P0 → P1 along the hole axis [s].")
    alignment_tolerance: float = Field(1e-6, gt=0.0, lt=0.1, description="The approach is done when sigma1 of eq. (6) is below this (dimensionless, squared norm of the axis error).")
    position_tolerance_m: float = Field(2e-5, gt=0.0, lt=0.01, description="... and the peg tip is within this of P1 [m].")
    settle_timeout_s: float = Field(20.0, gt=0.0, lt=120.0, description="Longest wait for convergence after the trajectory has ended [s].")
    k_finger_alignment: float = Field(1.0, ge=0.0, description="Gain [1/s] of a lowest-priority task (beyond the paper, in the null space of both tasks of eq. (8)) that turns the gripper about the peg axis until its fingers are perpendicular to the hole frame's x axis (the surface's curved direction), so that they land on a curved surface along its straight direction; 0 = off.")


class InsertConfig(Section):
    delta2_m: float = Field(0.031, gt=0.0, lt=0.2, description="Δ2: depth of P2 below the hole along -a_h [m] (δ plus a further push; the fingers land on the surface at depth δ, so the push is taken up by the admittance).")
    duration_s: float = Field(8.0, gt=0.1, lt=120.0, description="Duration of the quintic trajectory P1 → P2 [s].")
    K_o: Vec7 = Field((100, 100, 100, 100, 150, 150, 150), description="Observer gains K_o of eq. (10) (diagonal) [1/s]. Beyond Table I (10, 10, 10, 10, 15, 15, 15), which stays selectable: its 1/K_o = 0.1 s lag is slow next to a stiff steel rim (force builds at ~1-2 kN/s), so the admittance reacted after the peak and contacts limit-cycled at 55-75 N with a 0.1-1 mm lateral error; 10x the gains (same 1:1.5 ratio, K_o dt = 0.15 at 1 kHz) keep the peak true force under 20 N at 0.1-0.2 mm.")
    K_p: Vec6 = Field((45, 45, 150, 0.15, 0.15, 0.15), description="Admittance stiffness K_p of eq. (13) (diagonal).")
    D_p: Vec6 = Field((500, 500, 1000, 25, 25, 25), description="Admittance damping D_p of eq. (13) (diagonal).")
    M_p: Vec6 = Field((10, 10, 10, 0.5, 0.5, 0.5), description="Admittance inertia M_p of eq. (13) (diagonal).")
    Lambda: Vec6 = Field((150, 150, 150, 20, 20, 20), description="Λ of eq. (15) (diagonal).")
    dead_zone_force_N: float = Field(3.0, ge=0.0, description="Force dead zone (threshold subtracted above it) [N].")
    dead_zone_moment_Nm: float = Field(1.0, ge=0.0, description="Moment dead zone (threshold subtracted above it) [N m].")
    lowpass_cutoff_Hz: float = Field(20.0, gt=0.0, lt=500.0, description="Cut-off of the low-pass filter on the estimated wrench [Hz].")
    max_force_N: float = Field(40.0, gt=0.0, description="Reflex: stop the insertion above this estimated force [N].")
    max_moment_Nm: float = Field(4.0, gt=0.0, description="Reflex: stop the insertion above this estimated moment [N m].")
    hold_s: float = Field(0.5, ge=0.0, lt=10.0, description="Time spent at P2 after the trajectory before the motion ends [s].")
    contact_speed_m_s: float = Field(0.001, ge=0.0, lt=0.05, description="Cap on the reference speed while the tip crosses the rim zone, where the chamfer meets the hole edge (0: no cap) [m/s]. 1 mm/s (was 2): the force on a stiff rim grows with the approach speed faster than the observer can follow.")
    seat_speed_m_s: float = Field(0.00025, ge=0.0, lt=0.05, description="Cap on the reference speed in the seat zone, where the fingers land on the surface (0: no cap) [m/s].")
    pause_force_N: tuple[float, float] = Field((3.0, 10.0), description="The reference slows down linearly from the first to the second filtered estimated force and waits above it, so that it never runs away from a blocked peg (equal values: off) [N]. Starts at the force dead zone (was 5-15 N) so the reference slows as soon as a rim contact is seen.")
    rim_zone_m: tuple[float, float] = Field((0.002, 0.0015), description="Capped-speed zone around the rim: from this far above the hole's top surface to this far below it, along the axis [m].")
    seat_zone_m: float = Field(0.0015, ge=0.0, lt=0.05, description="Capped-speed zone before the seat: from depth δ − this down to P2 [m].")
    workspace_lateral_m: float = Field(0.01, gt=0.0, lt=0.1, description="Safety: stop when the tip is farther than this from the (estimated) hole axis [m].")
    workspace_margin_m: float = Field(0.01, gt=0.0, lt=0.1, description="Safety: stop when the tip is this far above the start or below P2 along the axis [m].")
    max_tilt_deg: float = Field(10.0, gt=0.0, lt=90.0, description="Safety: stop when the peg has tilted more than this from its start orientation [deg].")
    max_duration_s: float = Field(120.0, gt=1.0, lt=600.0, description="Safety: stop an insertion that takes longer than this [s].")
    seat_tolerance_m: float = Field(0.0005, ge=0.0, lt=0.01, description="Success: the tip is at least δ − this below the hole's top surface, inside the hole [m].")
    observer_subtract_friction: bool = Field(False, description="Subtract the model's Gaz friction in the observer (eq. 10's -F dq): only for torques measured on the MOTOR side. The Panda's tau_J is link-side: keep False.")
    at_P1_tolerance_m: float = Field(0.001, gt=0.0, lt=0.1, description="If the tip is farther than this from P1 when the insertion starts (e.g. resumed in a new process), move to P1 first [m].")


class RecordingConfig(Section):
    enabled: bool = Field(True, description="Write RUN_DIR/recording.mcap.")
    chunk_size_bytes: int = Field(1024 * 1024, ge=1024, description="MCAP chunk size [bytes]; smaller chunks leave more of a cut recording readable.")


class Config(Section):
    """The whole configuration of a run."""

    backend: BackendConfig = Field(default_factory=MujocoBackendConfig, description="Which backend runs the pipeline.")
    scene: SceneConfig = Field(default_factory=SceneConfig, description="The simulated world (ignored on hardware but for its nominal placement).")
    camera: CameraConfig = Field(default_factory=CameraConfig, description="Stereo camera model and mount.")
    robot: RobotConfig = Field(default_factory=RobotConfig, description="Robot description and load.")
    calibrate: CalibrateConfig = Field(default_factory=CalibrateConfig, description="Stage calibrate.")
    scan: ScanConfig = Field(default_factory=ScanConfig, description="Stage scan.")
    detect: DetectConfig = Field(default_factory=DetectConfig, description="Stage detect.")
    reconstruct: ReconstructConfig = Field(default_factory=ReconstructConfig, description="Stage reconstruct.")
    localize: LocalizeConfig = Field(default_factory=LocalizeConfig, description="Stage localize.")
    approach: ApproachConfig = Field(default_factory=ApproachConfig, description="Stage approach.")
    insert: InsertConfig = Field(default_factory=InsertConfig, description="Stage insert.")
    recording: RecordingConfig = Field(default_factory=RecordingConfig, description="MCAP recording.")

    def section(self, name: str) -> Any:
        return getattr(self, name)

    def section_json(self, name: str) -> str:
        """Canonical JSON of one section (sorted keys), used in stage keys."""
        return json.dumps(getattr(self, name).model_dump(mode="json"), sort_keys=True)


# ============================================================================ loading


def _set_path(data: dict, dotted: str, value: Any, origin: str) -> None:
    parts = dotted.split(".")
    if not all(parts):
        raise ConfigError(f"{origin}: bad key path {dotted!r}")
    node = data
    for i, part in enumerate(parts[:-1]):
        child = node.get(part)
        if child is None:
            child = node[part] = {}
        elif not isinstance(child, dict):
            where = ".".join(parts[: i + 1])
            raise ConfigError(f"{origin}: {where} is a value, not a section; cannot set {dotted}")
        node = child
    node[parts[-1]] = value


def parse_override(text: str) -> tuple[str, Any]:
    """``"a.b=3"`` → ``("a.b", 3)``; the value is parsed as a YAML scalar/flow value."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY.PATH=VALUE")
    key, raw = text.split("=", 1)
    key = key.strip()
    try:
        value = yaml.safe_load(raw) if raw.strip() else ""
    except yaml.YAMLError as exc:
        raise ConfigError(f"--set {key}: the value {raw!r} is not valid YAML ({exc.problem})") from None
    return key, value


def _format_validation_error(exc: ValidationError, origin: str) -> str:
    lines = []
    for err in exc.errors():
        loc = [str(p) for p in err["loc"]]
        # Drop the discriminated-union tag pydantic inserts ("backend.mujoco.x" -> "backend.x").
        if len(loc) >= 2 and loc[0] == "backend" and loc[1] in {"mujoco", "pybullet", "libfranka_stub", "replay"}:
            loc = [loc[0], *loc[2:]]
        path = ".".join(loc) or "(top level)"
        msg = err["msg"]
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        inp = err.get("input")
        if err["type"] not in {"extra_forbidden", "missing"} and not isinstance(inp, dict):
            msg += f" (got {inp!r})"
        lines.append(f"{origin}: {path}: {msg}")
    return "\n".join(lines)


def load_config(path: str | Path | None, overrides: tuple[str, ...] | list[str] = ()) -> Config:
    """Load a YAML config, apply ``--set`` overrides, validate. Raises `ConfigError`."""
    data: dict = {}
    origin = "<defaults>"
    if path is not None:
        p = Path(path)
        origin = str(p)
        if not p.exists():
            raise ConfigError(f"{p}: config file not found")
        if p.is_dir():
            raise ConfigError(f"{p}: is a directory, not a config file")
        try:
            text = p.read_text(encoding="utf-8")
        except (OSError, UnicodeDecodeError) as exc:
            raise ConfigError(f"{p}: cannot read ({exc})") from None
        try:
            loaded = yaml.safe_load(text)
        except yaml.YAMLError as exc:
            mark = getattr(exc, "problem_mark", None)
            where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
            problem = getattr(exc, "problem", None) or str(exc)
            raise ConfigError(f"{p}: malformed YAML{where}: {problem}") from None
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"{p}: the top level must be a mapping of sections, got {type(loaded).__name__}")
        data = loaded
    for ov in overrides:
        key, value = parse_override(ov)
        _set_path(data, key, value, "--set")
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        src = origin if not overrides else f"{origin} (with --set {' '.join(overrides)})"
        raise ConfigError(_format_validation_error(exc, src)) from None


def dump_config(cfg: Config) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


def config_schema() -> dict:
    return Config.model_json_schema()
