"""The typed configuration: pydantic v2 models of the YAML file, loading and ``--set`` overrides.

Every user-facing field has units in its name and a description.  Unknown keys are errors
(``extra="forbid"``).  Defaults are the physical task of DESIGN §1, so an empty YAML file is the
default MuJoCo run.
"""

from __future__ import annotations

import functools
import json
import os
import re
import reprlib
import stat
from pathlib import Path
from typing import Annotated, Any, Literal, Self

import yaml
from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    SerializeAsAny,
    ValidationError,
    field_validator,
    model_validator,
)

from peghole_cli.errors import ConfigError

MAX_CONFIG_BYTES = 256 * 1024
"""Largest config text read (a file, or a recording's stored config): real ones are < 10 kB."""
MAX_YAML_DEPTH = 32
"""Deepest YAML nesting accepted (the config's own is 4)."""
MAX_OVERRIDE_BYTES = 16 * 1024
"""Longest ``--set`` value."""


class Section(BaseModel):
    # Every float finite (a NaN or inf would pass every `ge`/`le` test or disable a limit), every
    # string bounded.
    model_config = ConfigDict(extra="forbid", frozen=False, validate_assignment=True,
                              allow_inf_nan=False, str_max_length=4096)


# Bounded floats, for the elements of vectors.
_Coord = Annotated[float, Field(ge=-2.0, le=2.0)]  # a position in the robot's base frame [m]
Deg = Annotated[float, Field(ge=-360.0, le=360.0)]
_KObserver = Annotated[float, Field(ge=0.001, le=999.0)]
_Offset = Annotated[float, Field(ge=-0.5, le=0.5)]
_Pos1e4 = Annotated[float, Field(ge=1e-06, le=10000.0)]
_Pos1e6 = Annotated[float, Field(ge=1e-06, le=1000000.0)]
_Upto0_05 = Annotated[float, Field(ge=0.0, le=0.05)]
_Upto0_1 = Annotated[float, Field(ge=0.0, le=0.1)]
_Upto1 = Annotated[float, Field(ge=0.0, le=1.0)]
Upto10 = Annotated[float, Field(ge=0.0, le=10.0)]
_Upto150 = Annotated[float, Field(ge=0.0, le=150.0)]
_Upto1e4 = Annotated[float, Field(ge=0.0, le=10000.0)]
_Upto1e5 = Annotated[float, Field(ge=0.0, le=100000.0)]
_Upto1e6 = Annotated[float, Field(ge=0.0, le=1000000.0)]
# Per-joint gains, public for the backends' own config models (backends/<name>/config.py).
Upto1e5x7 = tuple[_Upto1e5, _Upto1e5, _Upto1e5, _Upto1e5, _Upto1e5, _Upto1e5, _Upto1e5]
Upto1e6x7 = tuple[_Upto1e6, _Upto1e6, _Upto1e6, _Upto1e6, _Upto1e6, _Upto1e6, _Upto1e6]
_KObserver7 = tuple[
    _KObserver, _KObserver, _KObserver, _KObserver, _KObserver, _KObserver, _KObserver
]

Vec3 = tuple[float, float, float]
Vec7 = tuple[float, float, float, float, float, float, float]
Vec6 = tuple[float, float, float, float, float, float]
Pos3 = tuple[_Coord, _Coord, _Coord]
Deg3 = tuple[Deg, Deg, Deg]


@functools.cache
def _panda_joint_range() -> tuple[tuple[float, ...], tuple[float, ...]]:
    from importlib import resources

    text = resources.files("peghole_cli.assets").joinpath("panda_gaz2019.yaml").read_text()
    lim = yaml.safe_load(text)["limits"]
    return tuple(lim["joint_position_min_rad"]), tuple(lim["joint_position_max_rad"])


# ============================================================================ backends


class Perturbation(Section):
    """Deliberate plant/model mismatch, to emulate identification and calibration error."""

    enabled: bool = Field(
        False,
        description="Apply the perturbations below to the simulated plant.",
    )
    link_mass_rel: float = Field(
        0.0, ge=0.0, le=0.5,
        description="Relative std (uniform: bound) of link-mass errors (plant vs model).",
    )
    friction_rel: float = Field(
        0.0, ge=0.0, le=1.0,
        description="Relative std (uniform: bound) of Gaz friction-parameter errors.",
    )
    camera_mount_mm: float = Field(
        0.0, ge=0.0, le=20.0,
        description="Std (uniform: bound) of the camera-mount translation error per axis [mm].",
    )
    camera_mount_deg: float = Field(
        0.0, ge=0.0, le=5.0,
        description="Std (uniform: bound) of the camera-mount rotation error per axis [deg].",
    )
    load_mass_kg: float = Field(
        0.0, ge=-1.0, le=1.0,
        description="Mass added to the load (gripper+peg) in the plant [kg].",
    )
    load_mass_spread_kg: float = Field(
        0.0, ge=0.0, le=1.0,
        description=(
            "Spread of a random load-mass error drawn on top of load_mass_kg (its std, or its "
            "bound with distribution: uniform) [kg]."
        ),
    )
    distribution: Literal["normal", "uniform"] = Field(
        "normal",
        description=(
            "How the plant's link-mass, friction and load errors and the camera mount error are "
            "drawn: normal (the *_rel, the spread and camera_mount_* are standard deviations) or "
            "uniform (they are bounds: 1 ± rel, ± spread, ± camera_mount_* per axis)."
        ),
    )


class BackendSection(Section):
    """The base of every backend's config model, the ``backend:`` section.

    Its ``kind`` names the backend in the registry (`peghole_cli.registry`), which gives the
    model that validates the rest: each backend owns its model beside its code
    (``backends/<name>/config.py``, a plugin's ``config_model``).
    """

    kind: str = Field(
        min_length=1, max_length=100,
        description="The backend: one of the names `peghole backends` lists.",
    )

    @classmethod
    def of(cls, config: Config) -> Self:
        """``config.backend`` as this model: how a backend reads its own section, typed."""
        section = config.backend
        if not isinstance(section, cls):
            raise ConfigError(f"backend.kind {section.kind!r}: not a {cls.__name__} section")
        return section


def backend_model(kind: str) -> type[BackendSection]:
    """The config model of the backend ``kind`` (imported lazily through the registry)."""
    from peghole_cli import registry

    model = registry.config_model(kind)
    if not issubclass(model, BackendSection):
        raise ConfigError(f"backend {kind!r}: its config model {model.__name__} is not a "
                          "peghole_cli.config.BackendSection")
    return model


def _backend_section(value: Any) -> Any:
    """A ``backend:`` mapping validated by the model its ``kind`` selects (two steps: the kind
    is looked up in the registry, then the section is validated by that backend's model)."""
    from pydantic_core import InitErrorDetails, PydanticCustomError

    from peghole_cli import registry
    from peghole_cli.errors import UserError

    if not isinstance(value, dict):
        return value  # an instance passes as it is; anything else fails as a BackendSection
    kind = value.get("kind", "mujoco")

    def bad(why: str) -> ValidationError:
        err = InitErrorDetails(type=PydanticCustomError("backend_kind", why), loc=("kind",),
                               input=kind)
        return ValidationError.from_exception_data("BackendSection", [err])

    if not isinstance(kind, str):
        raise bad("must be a backend's name")
    if kind not in registry.registry():
        raise bad(f"not a registered backend; valid kinds: {', '.join(registry.names())}")
    try:
        model = backend_model(kind)
    except UserError as exc:  # a plugin that cannot be imported, or has no model
        raise bad(str(exc).replace("{", "(").replace("}", ")")) from None
    return model.model_validate(value)


# ============================================================================ world


class WorkpieceConfig(Section):
    length_m: float = Field(0.25, gt=0.05, lt=0.6, description="Sheet size along its x axis [m].")
    width_m: float = Field(0.16, gt=0.05, lt=0.4, description="Sheet size along its y axis [m].")
    thickness_m: float = Field(0.002, gt=0.0005, lt=0.01, description="Sheet thickness [m].")
    n_holes: int = Field(4, ge=1, le=8, description="Number of holes.")
    hole_diameter_m: float = Field(0.0124, gt=0.002, lt=0.05, description="Hole diameter [m].")
    speckle_radius_px: float = Field(
        2.0, gt=0.5, lt=10.0,
        description="Mean speckle radius in the image at the scan stand-off [px].",
    )
    speckle_coverage: float = Field(
        0.5, gt=0.1, lt=0.9,
        description="Fraction of the surface covered by black speckles.",
    )
    texture_px: int = Field(
        4096, ge=512, le=16384,
        description="Speckle texture resolution along the sheet length [px].",
    )
    base_height_m: float = Field(
        0.05, gt=0.0, lt=0.3,
        description=(
            "Height of the flat region's top surface above the table; the sheet stands on its "
            "bent-down end flanges [m]."
        ),
    )
    flat_length_m: float = Field(
        0.10, gt=0.03, lt=0.5,
        description="Length of the flat region (developed) [m].",
    )
    bend_radius_m: float = Field(
        0.12, gt=0.03, lt=1.0,
        description="Radius of the cylindrical bend between the flat and the tilted region [m].",
    )
    bend_angle_deg: float = Field(
        30.0, ge=0.0, le=60.0,
        description="Bend angle: tilt of the last flat region [deg].",
    )


class PegConfig(Section):
    diameter_m: float = Field(0.0122, gt=0.002, lt=0.05, description="Peg diameter [m].")
    length_m: float = Field(
        0.030, gt=0.005, lt=0.2,
        description="Cylindrical part δ of the peg (paper Fig. 2) [m].",
    )
    chamfer_m: float = Field(0.001, ge=0.0, lt=0.005, description="45° tip chamfer [m].")
    mass_kg: float = Field(0.05, gt=0.0, lt=2.0, description="Peg mass [m].")
    grasp_depth_m: float = Field(
        0.015, gt=0.0, lt=0.05,
        description=(
            "Length of the peg held between the closed fingers, above the cylindrical part δ [m]."
        ),
    )


class PlacementConfig(Section):
    nominal_xyz_m: Pos3 = Field(
        (0.55, 0.0, 0.0),
        description="Nominal workpiece position in the base frame (on the table) [m].",
    )
    nominal_yaw_deg: Deg = Field(0.0, description="Nominal workpiece yaw [deg].")
    uncertainty_xy_m: float = Field(
        0.04, ge=0.0, le=0.2,
        description="True position is nominal ± this in x and y [m].",
    )
    uncertainty_yaw_deg: float = Field(
        15.0, ge=0.0, le=90.0,
        description="True yaw is nominal ± this [deg].",
    )


class TargetConfig(Section):
    pattern: Literal["checkerboard", "charuco"] = Field(
        "checkerboard",
        description="Calibration target type.",
    )
    rows: int = Field(7, ge=3, le=30, description="Inner corners along the target's y axis.")
    cols: int = Field(10, ge=3, le=30, description="Inner corners along the target's x axis.")
    square_m: float = Field(0.012, gt=0.002, lt=0.1, description="Square size [m].")
    xyz_m: Pos3 = Field(
        (0.50, -0.30, 0.003),
        description=(
            "Centre of the target's printed face when placed, in the base frame [m] (default: on "
            "the table beside the workpiece, clear of its placement uncertainty)."
        ),
    )
    yaw_deg: Deg = Field(0.0, description="Yaw of the placed target about the base z axis [deg].")


class AppearanceConfig(Section):
    """What a real IR image brings (issue 20): see `peghole_cli.scene.appearance`."""

    randomize: bool = Field(
        False,
        description=(
            "Draw every appearance factor from the scene seed (the fields below are then "
            "ignored)."
        ),
    )
    hole_interior: Literal["dark", "bright", "textured"] = Field(
        "dark",
        description="What is seen through the holes: dark, bright, or a textured surface.",
    )
    rim_highlight: float = Field(
        0.0, ge=0.0, le=1.0,
        description="Glint of the chamfer just inside each hole's rim (0 = none, 1 = white).",
    )
    specular: float = Field(
        0.0, ge=0.0, le=1.0,
        description="Specular reflectance of the sheet (0 = matte paint).",
    )
    illumination_gradient: float = Field(
        0.0, ge=0.0, le=0.8,
        description="Relative illumination change from the image centre to its corner.",
    )
    vignetting: float = Field(
        0.0, ge=0.0, le=0.8,
        description="Relative darkening at the image corners.",
    )
    blur_px: float = Field(0.0, ge=0.0, le=5.0, description="Optical blur (Gaussian sigma) [px].")
    exposure: float = Field(
        1.0, gt=0.2, lt=5.0,
        description="Exposure gain on top of camera.exposure.",
    )


class SceneConfig(Section):
    seed: int = Field(
        0, ge=0, le=2**32 - 1,
        description=(
            "Seed of the simulated placement, speckle and noise; the same seed gives the same "
            "world."
        ),
    )
    cell_seed: int | None = Field(
        None, ge=0, le=2**32 - 1,
        description=(
            "Seed of the cell: the plant perturbations, the camera mount error and the image "
            "noise while the calibration target is placed (the workpiece is not on the table "
            "then). Unset: scene.seed. Trials of one cell_seed share a calibration."
        ),
    )
    table_height_m: float = Field(
        0.0, ge=-1.0, le=1.0,
        description="Table top height in the base frame [m].",
    )
    workpiece: WorkpieceConfig = Field(
        default_factory=WorkpieceConfig,
        description="The speckled sheet.",
    )
    peg: PegConfig = Field(default_factory=PegConfig, description="The peg held in the gripper.")
    placement: PlacementConfig = Field(
        default_factory=PlacementConfig,
        description="Where the workpiece lies.",
    )
    target: TargetConfig = Field(
        default_factory=TargetConfig,
        description="Planar calibration target.",
    )
    appearance: AppearanceConfig = Field(
        default_factory=AppearanceConfig,
        description="Appearance randomization of the simulated images (hole interior, rim, ...).",
    )

    @property
    def cell(self) -> int:
        """The seed of the cell's draws (`cell_seed`, else `seed`)."""
        return self.seed if self.cell_seed is None else self.cell_seed


class CameraConfig(Section):
    width_px: int = Field(1280, ge=64, le=4096, description="Image width [px].")
    height_px: int = Field(720, ge=48, le=4096, description="Image height [px].")
    fx_px: float = Field(640.0, gt=10.0, le=1e5, description="Focal length x [px].")
    fy_px: float = Field(640.0, gt=10.0, le=1e5, description="Focal length y [px].")
    baseline_m: float = Field(
        0.050, gt=0.005, lt=0.5,
        description="Stereo baseline, left (master) to right [m].",
    )
    noise_sigma_gl: float = Field(
        2.0, ge=0.0, le=20.0,
        description="Gaussian sensor noise [grey levels].",
    )
    exposure: float = Field(
        1.0, gt=0.05, lt=5.0,
        description="Relative exposure (gain on the rendered radiance).",
    )
    mount_xyz_m: tuple[_Offset, _Offset, _Offset] = Field(
        (0.035355, -0.035355, 0.07),
        description=(
            "Nominal position of the left imager in the flange frame [m] (beside the hand, 50 mm "
            "off the peg axis across the finger direction, lens 70 mm below the flange so fingers "
            "and peg stay out of view)."
        ),
    )
    mount_rpy_deg: Deg3 = Field(
        (0.0, 0.0, 45.0),
        description=(
            "Nominal orientation (roll, pitch, yaw; URDF fixed-axis XYZ) of the left imager's "
            "optical frame in the flange frame [deg]; default: looking along the peg (flange z), "
            "baseline along the finger direction."
        ),
    )


class RobotConfig(Section):
    q_home_rad: Vec7 = Field(
        (0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398),
        description="Start/home joint configuration [rad].",
    )
    load_mass_kg: float = Field(
        0.9, gt=0.0, lt=3.0,
        description="Gripper + camera support + peg mass on the flange [kg].",
    )
    load_com_m: tuple[_Offset, _Offset, _Offset] = Field(
        (0.0, 0.0, 0.06),
        description="Centre of mass of the load in the flange frame [m].",
    )
    load_inertia_kgm2: tuple[_Upto1, _Upto1, _Upto1] = Field(
        (0.004, 0.004, 0.002),
        description=(
            "Principal barycentric inertia of the load along the flange axes (Ixx, Iyy, Izz) [kg "
            "m^2]."
        ),
    )

    @field_validator("q_home_rad")
    @classmethod
    def _inside_joint_range(cls, q: tuple[float, ...]) -> tuple[float, ...]:
        lo, hi = _panda_joint_range()
        for i, (v, a, b) in enumerate(zip(q, lo, hi), 1):
            if not a <= v <= b:
                raise ValueError(
                    f"joint {i} at {v:.4g} rad is outside the Panda's range [{a}, {b}]")
        return q


# ============================================================================ stages


class CalibrateConfig(Section):
    n_views: int = Field(
        30, ge=3, le=200,
        description="Robot poses viewing the target (Zhang's method, paper: 30).",
    )
    stand_off_m: float = Field(0.30, gt=0.1, lt=1.0, description="Distance camera-target [m].")
    max_tilt_deg: float = Field(
        30.0, ge=0.0, le=60.0,
        description="Largest view tilt relative to the target normal [deg].",
    )
    max_roll_deg: float = Field(
        35.0, ge=0.0, le=90.0,
        description=(
            "Largest turn of the camera about its optical axis between views [deg] (rotations "
            "about varied axes condition the hand-eye problem)."
        ),
    )
    min_views: int = Field(
        10, ge=3, le=200,
        description="Fewest views with the whole target found in both images; fewer is an error.",
    )
    settle_s: float = Field(
        0.1, ge=0.0, le=5.0,
        description="Time to wait still before each capture [s].",
    )
    speed_scale: float = Field(
        0.5, gt=0.0, le=1.0,
        description=(
            "Fraction of the libfranka joint velocity/acceleration/jerk limits the moves between "
            "views may use."
        ),
    )
    distortion_model: Literal["none", "k1k2", "k1k2p1p2", "k1k2p1p2k3"] = Field(
        "k1k2p1p2",
        description=(
            "Lens distortion coefficients estimated (OpenCV's Brown-Conrady order; the others are "
            "held at 0)."
        ),
    )
    refine_hand_eye: bool = Field(
        True,
        description=(
            "Refine the best cv2.calibrateHandEye result by nonlinear least squares on the "
            "reprojection error of both imagers."
        ),
    )

    @model_validator(mode="after")
    def _views_ordered(self) -> CalibrateConfig:
        if self.min_views > self.n_views:
            raise ValueError(f"min_views ({self.min_views}) exceeds n_views ({self.n_views})")
        return self


class ScanConfig(Section):
    n_views: int = Field(
        4, ge=2, le=32,
        description=(
            "Viewpoints on the semi-sphere over the nominal workpiece (with scan.adapt, the "
            "least a searched plan has)."
        ),
    )
    stand_off_m: float = Field(
        0.30, gt=0.1, lt=1.0,
        description="Camera distance from the nominal workpiece centre [m].",
    )
    min_overlap: float = Field(
        0.5, ge=0.0, le=1.0,
        description="Least overlap of contiguous views.",
    )
    settle_s: float = Field(
        0.2, ge=0.0, le=5.0,
        description="Time to wait still before each capture [s].",
    )
    tilt_deg: float = Field(
        15.0, ge=0.0, le=60.0,
        description=(
            "Polar angle of the viewpoints on the semi-sphere, from the vertical through the "
            "nominal workpiece centre [deg]."
        ),
    )
    start_azimuth_deg: Deg = Field(
        180.0,
        description=(
            "Azimuth of the first viewpoint about the vertical, from the base x axis [deg] (180: "
            "on the robot's side)."
        ),
    )
    speed_scale: float = Field(
        0.5, gt=0.0, le=1.0,
        description=(
            "Fraction of the libfranka joint velocity/acceleration/jerk limits the moves between "
            "views may use."
        ),
    )
    image_margin_px: float = Field(
        30.0, ge=0.0, le=300.0,
        description="A point counts as seen only this far inside the image border [px].",
    )
    adapt: bool = Field(
        True,
        description=(
            "When the configured ring (n_views, stand_off_m, tilt_deg, start_azimuth_deg) does not "
            "cover the placement uncertainty or is not reachable, search for a plan that is: more "
            "views, a larger stand-off, views aimed around the centre, a second ring "
            "(`planning.views.plan_scan`). False: refuse instead."
        ),
    )
    max_views: int = Field(
        16, ge=2, le=32,
        description="Most views a searched plan may have.",
    )
    max_stand_off_m: float = Field(
        0.40, gt=0.1, lt=1.0,
        description=(
            "Largest stand-off a searched plan may use [m] (farther, the speckles and holes image "
            "smaller: at 0.40 m a speckle of 2 px radius at 0.30 m has 1.5 px)."
        ),
    )
    min_hole_views: int = Field(
        2, ge=1, le=8,
        description=(
            "Views in which every hole centre must be seen (both imagers), for every placement "
            "inside the uncertainty."
        ),
    )
    max_hole_incidence_deg: float = Field(
        50.0, gt=0.0, le=90.0,
        description=(
            "A hole counts as seen by a view only when the ray to it is within this angle of "
            "the hole axis [deg] (the detector's recall drops beyond ~50°)."
        ),
    )
    table_clearance_m: float = Field(
        0.10, ge=0.0, le=1.0,
        description=(
            "Least height of the arm's link frames (links 3-8, hand) above the table at the views "
            "and on the moves between them [m]."
        ),
    )
    tool_clearance_m: float = Field(
        0.05, ge=0.0, le=1.0,
        description=(
            "Least height of the fingers, the peg tip and the camera above the top of the part "
            "(anywhere in its uncertainty) at the views and on the moves between them [m]."
        ),
    )


_Ratio100 = Annotated[float, Field(gt=0.0, le=100.0)]


class HoleCentreConfig(Section):
    """The sub-pixel hole centre inside a detector box (`vision.hole_centre`)."""

    grow: float = Field(
        0.35, ge=0.05, le=2.0,
        description=(
            "The image region searched around a box: the box grown by this fraction of its "
            "larger side on every side (the network's box is off by a few pixels)."
        ),
    )
    n_rays: int = Field(
        120, ge=16, le=1440,
        description="Rays cast from the mask centre to find the rim's grey-level crossings.",
    )
    ray_step_px: float = Field(
        0.25, gt=0.0, le=2.0,
        description="Sampling step along each ray [px] (the crossing is interpolated between).",
    )
    shape_fraction: float = Field(
        0.6, gt=0.0, lt=1.0,
        description=(
            "Size of the elliptical opening element relative to the hole's mask ellipse: "
            "speckles clinging to the rim, narrower than it, are cut off the mask."
        ),
    )
    sigma_floor_px: float = Field(
        0.15, ge=0.0, le=5.0,
        description=(
            "Added in quadrature to a fitted centre's sigma: the fit's scatter misses the "
            "systematic part (edge blur asymmetry, perspective) [px]."
        ),
    )
    box_grow_px: float = Field(
        2.0, ge=0.0, le=50.0,
        description=(
            "Dark pixels farther outside the box than this (or box_grow_fraction of its larger "
            "side, whichever is larger) are speckle or background, not hole [px]."
        ),
    )
    box_grow_fraction: float = Field(
        0.15, ge=0.0, le=1.0, description="See box_grow_px (fraction of the box's larger side).",
    )
    box_centre_fraction: float = Field(
        0.3, gt=0.0, le=1.0,
        description=(
            "A rim fit agrees with its box when its centre is within this fraction of the box's "
            "smaller side (at least box_centre_px) of the box centre; else it is refitted from "
            "the box."
        ),
    )
    box_centre_px: float = Field(
        1.5, ge=0.0, le=50.0, description="See box_centre_fraction (the least tolerance) [px].",
    )
    box_size_ratio: tuple[_Ratio100, _Ratio100] = Field(
        (0.6, 1.5),
        description=(
            "A rim fit agrees with its box when its bounding box is between these multiples of "
            "the box's width and height (plus 2 px)."
        ),
    )
    rim_box_grow_px: float = Field(
        1.0, ge=0.0, le=50.0,
        description=(
            "Rim crossings farther outside the box than this (or rim_box_grow_fraction of its "
            "larger side) were pushed out by a speckle touching the rim: not used [px]."
        ),
    )
    rim_box_grow_fraction: float = Field(
        0.1, ge=0.0, le=1.0, description="See rim_box_grow_px (fraction of the box's larger side).",
    )
    grey_band_px: float = Field(
        3.0, gt=0.0, le=20.0,
        description="The grey-level rim model is fitted to the pixels this close to the rim [px].",
    )
    grey_noise_k: float = Field(
        4.0, gt=0.0, le=100.0,
        description="The robust scale of the grey-level fit is at least this many noise sigmas.",
    )
    grey_contrast_k: float = Field(
        0.15, gt=0.0, le=1.0,
        description=(
            "Robust scale of the first grey-level passes, as a fraction of the hole/paper "
            "contrast: wide enough to converge from the rays' ellipse."
        ),
    )
    grey_fine_k: float = Field(
        0.05, gt=0.0, le=1.0,
        description=(
            "Robust scale of the last grey-level passes, as a fraction of the contrast: narrower "
            "than the ink/hole grey-level difference, so ink merged with the rim stops pulling."
        ),
    )
    grey_passes: tuple[Annotated[int, Field(ge=0, le=20)], Annotated[int, Field(ge=0, le=20)]] = (
        Field((2, 1), description="Most grey-level passes with the wide and the narrow scale.")
    )
    grey_moved_px: float = Field(
        0.02, ge=0.0, le=5.0,
        description="A grey-level pass that moves the centre less than this ends its stage [px].",
    )
    grey_iterations: int = Field(
        20, ge=1, le=500, description="Most Levenberg-Marquardt iterations per grey-level pass.",
    )
    grey_tol_px: float = Field(
        1e-3, gt=0.0, le=1.0,
        description="A Levenberg-Marquardt step moving the centre less than this converged [px].",
    )
    grey_blur0_px: float = Field(
        0.8, gt=0.0, le=20.0,
        description="Initial edge blur (Gaussian sigma) of the rim model [px].",
    )
    grey_blur_range_px: tuple[_Ratio100, _Ratio100] = Field(
        (0.3, 4.0), description="Bounds of the rim model's edge blur [px].",
    )

    @field_validator("box_size_ratio", "grey_blur_range_px")
    @classmethod
    def _ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 < v[0] < v[1] <= 100.0:
            raise ValueError(f"needs 0 < low < high <= 100, got {list(v)}")
        return v


class DetectConfig(Section):
    model: str = Field(
        "builtin",
        description="ONNX detector file, or 'builtin' for the shipped model.",
    )
    score_threshold: float = Field(0.5, gt=0.0, lt=1.0, description="Operating score threshold.")
    nms_iou: float = Field(0.45, gt=0.0, lt=1.0, description="IoU of non-maximum suppression.")
    threads: int = Field(
        2, ge=1, le=64,
        description="onnxruntime intra-op threads of the detector.",
    )
    centre: HoleCentreConfig = Field(
        default_factory=HoleCentreConfig,
        description="How the sub-pixel hole centre is measured inside each box.",
    )


class ReconstructConfig(Section):
    grid_step_px: int = Field(5, ge=1, le=50, description="DIC grid pitch on the left image [px].")
    subset_px: int = Field(21, ge=7, le=101, description="DIC subset size [px] (odd).")
    shape: Literal["affine", "quadratic"] = Field("affine", description="Subset shape function.")
    min_zncc: float = Field(0.9, gt=0.0, lt=1.0, description="Points below this ZNCC are invalid.")
    texture_min_std_gl: float = Field(
        6.0, ge=0.0, le=100.0,
        description=(
            "Subsets must lie wholly on speckle: pixels whose 7 x 7 grey-level std is below this "
            "(plain table, a hole's dark disc) are masked out, and the grid covers only the "
            "textured region [grey levels]; 0 disables."
        ),
    )
    hole_mask_margin_px: float = Field(
        3.0, ge=0.0, le=50.0,
        description=(
            "Subsets touching the ellipse inscribed in a detected hole's box, grown by this much, "
            "are masked out [px]."
        ),
    )

    @field_validator("subset_px")
    @classmethod
    def _odd(cls, v: int) -> int:
        if v % 2 == 0:
            raise ValueError(f"must be odd (a subset is centred on its grid point), got {v}")
        return v


class LocalizeConfig(Section):
    target_hole: Annotated[int, Field(ge=0, le=7)] | Literal["best", "all"] = Field(
        "best",
        description=(
            "Hole(s) to insert into: a hole's id (its number on the workpiece model, shown in the "
            "overlays), 'best' (the best-conditioned one) or 'all' (every hole in turn, in the "
            "order of their ids: the same peg is withdrawn up each hole's axis to P0's height "
            "before the approach to the next)."
        ),
    )
    annulus_m: tuple[_Upto0_1, _Upto0_1] = Field(
        (0.009, 0.018),
        description="Inner/outer radius of the surface annulus for the hole axis fit [m].",
    )
    surface_model: Literal["quadric", "plane"] = Field(
        "quadric",
        description=(
            "Local surface fitted in the annulus: a quadric height field (unbiased on a bend) or a "
            "plane."
        ),
    )
    centre_method: Literal["ray_surface", "triangulation"] = Field(
        "ray_surface",
        description=(
            "Hole centre: the viewing rays of every view and imager cut with the fitted surface, "
            "or the stereo triangulation of the centroids."
        ),
    )
    hole_diameter_m: float = Field(
        0.0124, ge=0.0, lt=0.1,
        description=(
            "Nominal (drawing) hole diameter, used only to correct the perspective shift of the "
            "centroid of a hole's image [m]; 0 disables the correction."
        ),
    )
    rim_weight: float = Field(
        0.5, ge=0.0, le=1.0,
        description=(
            "Weight of the multi-view rim fit in the hole centre, against the centroid rays' (1: "
            "the rim fit alone, 0: the rays alone). 0.5: the two have errors of the same size and "
            "uncorrelated, so their mean is the minimum-variance combination."
        ),
    )
    rim_edge_level: float = Field(
        0.2, ge=0.05, le=0.5,
        description=(
            "Where on each blurred hole -> paper edge the rim fit takes the transition, as a "
            "fraction of the step: 0.5 the half-level crossing; lower, the edge's foot, moved out "
            "by the clean edges' foot-to-half distance (ink near the rim shifts it less)."
        ),
    )
    rim_fusion_gate_m: float = Field(
        5e-5, gt=0.0, lt=0.01,
        description=(
            "Where the rim fit and the centroid rays disagree by more than this, the rays are "
            "taken to be off and the rim fit is used alone [m]: speckle ink touching the rim "
            "biases a hole's centroids alike in every view by up to 0.25 mm at 300 mm, the "
            "foot-level rim fit by at most ~0.07 mm (simulation, README localize)."
        ),
    )
    max_epipolar_px: float = Field(
        2.0, gt=0.0, le=50.0,
        description=(
            "Left/right centroids of one hole lie within this distance of each other's epipolar "
            "line [px]."
        ),
    )
    max_depth_error_m: float = Field(
        0.01, gt=0.0, le=0.5,
        description=(
            "A left/right pair's triangulated depth must be within this of the reconstructed "
            "surface behind it [m]."
        ),
    )
    cluster_radius_m: float = Field(
        0.005, gt=0.0, le=0.05,
        description="Estimates of one hole from different views agree within this distance [m].",
    )

    @field_validator("annulus_m")
    @classmethod
    def _annulus_ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if not 0.0 < v[0] < v[1]:
            raise ValueError(f"needs 0 < inner < outer radius, got {list(v)}")
        return v


class ApproachConfig(Section):
    delta1_m: float = Field(
        0.03, gt=0.0, lt=0.3,
        description="Δ1: height of P1 above the hole along its axis [m].",
    )
    k_alignment: float = Field(1.0, gt=0.0, le=1e3, description="k of eq. (8).")
    K_position: tuple[_Pos1e4, _Pos1e4, _Pos1e4] = Field(
        (150.0, 150.0, 150.0),
        description="K of eq. (8) (diagonal).",
    )
    duration_s: float = Field(
        4.0, gt=0.1, lt=60.0,
        description=(
            "Duration of the trajectory to P1 [s] (to the pre-approach point P0 when "
            "pre_approach_m > 0)."
        ),
    )
    pre_approach_m: float = Field(
        0.05, ge=0.0, lt=0.5,
        description=(
            "P0, the first waypoint, is this much farther out than P1 along the hole axis; the tip "
            "then moves down the axis to P1 (0: straight to P1) [m]."
        ),
    )
    final_duration_s: float = Field(
        2.0, gt=0.1, lt=60.0,
        description="Duration of the segment P0 → P1 along the hole axis [s].",
    )
    alignment_tolerance: float = Field(
        1e-6, gt=0.0, lt=0.1,
        description=(
            "The approach is done when sigma1 of eq. (6) is below this (dimensionless, squared "
            "norm of the axis error)."
        ),
    )
    position_tolerance_m: float = Field(
        2e-5, gt=0.0, lt=0.01,
        description="... and the peg tip is within this of P1 [m].",
    )
    settle_timeout_s: float = Field(
        20.0, gt=0.0, lt=120.0,
        description="Longest wait for convergence after the trajectory has ended [s].",
    )
    k_finger_alignment: float = Field(
        1.0, ge=0.0, le=100.0,
        description=(
            "Gain [1/s] of a lowest-priority task (beyond the paper, in the null space of both "
            "tasks of eq. (8)) that turns the gripper about the peg axis until its fingers are "
            "perpendicular to the hole frame's x axis (the surface's curved direction), so that "
            "they land on a curved surface along its straight direction; 0 = off."
        ),
    )


class InsertConfig(Section):
    delta2_m: float = Field(
        0.031, gt=0.0, lt=0.2,
        description=(
            "Δ2: depth of P2 below the hole along -a_h [m] (δ plus a further push; the fingers "
            "land on the surface at depth δ, so the push is taken up by the admittance)."
        ),
    )
    duration_s: float = Field(
        8.0, gt=0.1, lt=120.0,
        description="Duration of the quintic trajectory P1 → P2 [s].",
    )
    K_o: _KObserver7 = Field(
        (100, 100, 100, 100, 150, 150, 150),
        description=(
            "Observer gains K_o of eq. (10) (diagonal) [1/s]. 10x Table I (10, 10, 10, 10, 15, "
            "15, 15; still selectable), same 1:1.5 ratio, K_o dt = 0.15 at 1 kHz: Table I's "
            "1/K_o = 0.1 s lag is slow next to a stiff steel rim (force builds at ~1-2 kN/s), so "
            "the admittance would react after the force peak."
        ),
    )
    K_p: tuple[_Upto1e5, _Upto1e5, _Upto1e5, _Upto1e5, _Upto1e5, _Upto1e5] = Field(
        (45, 45, 150, 0.15, 0.15, 0.15),
        description="Admittance stiffness K_p of eq. (13) (diagonal).",
    )
    D_p: tuple[_Pos1e6, _Pos1e6, _Pos1e6, _Pos1e6, _Pos1e6, _Pos1e6] = Field(
        (500, 500, 1000, 25, 25, 25),
        description="Admittance damping D_p of eq. (13) (diagonal).",
    )
    M_p: tuple[_Pos1e4, _Pos1e4, _Pos1e4, _Pos1e4, _Pos1e4, _Pos1e4] = Field(
        (10, 10, 10, 0.5, 0.5, 0.5),
        description="Admittance inertia M_p of eq. (13) (diagonal).",
    )
    Lambda: tuple[_Upto1e4, _Upto1e4, _Upto1e4, _Upto1e4, _Upto1e4, _Upto1e4] = Field(
        (150, 150, 150, 20, 20, 20),
        description="Λ of eq. (15) (diagonal).",
    )
    dead_zone_force_N: float = Field(
        3.0, ge=0.0, le=50.0,
        description="Force dead zone (threshold subtracted above it) [N].",
    )
    dead_zone_moment_Nm: float = Field(
        1.0, ge=0.0, le=10.0,
        description="Moment dead zone (threshold subtracted above it) [N m].",
    )
    lowpass_cutoff_Hz: float = Field(
        20.0, gt=0.0, lt=500.0,
        description="Cut-off of the low-pass filter on the estimated wrench [Hz].",
    )
    max_force_N: float = Field(
        40.0, gt=0.0, le=150.0,
        description=(
            "Reflex: stop the insertion above this estimated force [N] (a safety limit: finite, at "
            "most 150 N, and it cannot be switched off)."
        ),
    )
    max_moment_Nm: float = Field(
        4.0, gt=0.0, le=20.0,
        description=(
            "Reflex: stop the insertion above this estimated moment [N m] (a safety limit: finite, "
            "at most 20 N m)."
        ),
    )
    hold_s: float = Field(
        0.5, ge=0.0, lt=10.0,
        description="Time spent at P2 after the trajectory before the motion ends [s].",
    )
    contact_speed_m_s: float = Field(
        0.001, ge=0.0, lt=0.05,
        description=(
            "Cap on the reference speed while the tip crosses the rim zone, where the chamfer "
            "meets the hole edge (0: no cap) [m/s]. Slow, because the force on a stiff rim grows "
            "with the approach speed faster than the observer can follow."
        ),
    )
    seat_speed_m_s: float = Field(
        0.00025, ge=0.0, lt=0.05,
        description=(
            "Cap on the reference speed in the seat zone, where the fingers land on the surface "
            "(0: no cap) [m/s]."
        ),
    )
    pause_force_N: tuple[_Upto150, _Upto150] = Field(
        (3.0, 10.0),
        description=(
            "The reference slows down linearly from the first to the second filtered estimated "
            "force and waits above it, so that it never runs away from a blocked peg (equal "
            "values: off) [N]. Starts at the force dead zone so the reference slows as soon as a "
            "rim contact is seen."
        ),
    )
    rim_zone_m: tuple[_Upto0_05, _Upto0_05] = Field(
        (0.002, 0.0015),
        description=(
            "Capped-speed zone around the rim: from this far above the hole's top surface to this "
            "far below it, along the axis [m]."
        ),
    )
    seat_zone_m: float = Field(
        0.0015, ge=0.0, lt=0.05,
        description="Capped-speed zone before the seat: from depth δ − this down to P2 [m].",
    )
    workspace_lateral_m: float = Field(
        0.01, gt=0.0, lt=0.1,
        description=(
            "Safety: stop when the tip is farther than this from the (estimated) hole axis [m]."
        ),
    )
    workspace_margin_m: float = Field(
        0.01, gt=0.0, lt=0.1,
        description=(
            "Safety: stop when the tip is this far above the start or below P2 along the axis [m]."
        ),
    )
    max_tilt_deg: float = Field(
        10.0, gt=0.0, lt=90.0,
        description=(
            "Safety: stop when the peg has tilted more than this from its start orientation [deg]."
        ),
    )
    max_duration_s: float = Field(
        120.0, gt=1.0, lt=600.0,
        description="Safety: stop an insertion that takes longer than this [s].",
    )
    max_uncertainty_fraction: float = Field(
        0.5, gt=0.0, le=10.0,
        description=(
            "A hole whose lateral 1-sigma uncertainty (holes.json) exceeds this fraction of the "
            "radial clearance (hole - peg diameter)/2 is refused, not inserted into (0.5: the "
            "2-sigma error stays inside the clearance)."
        ),
    )
    seat_tolerance_m: float = Field(
        0.0005, ge=0.0, lt=0.01,
        description=(
            "Success: the tip is at least δ − this below the hole's top surface, inside the hole "
            "[m]."
        ),
    )
    observer_subtract_friction: bool = Field(
        False,
        description=(
            "Subtract the model's Gaz friction in the observer (eq. 10's -F dq): only for torques "
            "measured on the MOTOR side. The Panda's tau_J is link-side: keep False."
        ),
    )
    at_P1_tolerance_m: float = Field(
        0.001, gt=0.0, lt=0.1,
        description=(
            "If the tip is farther than this from P1 when the insertion starts (e.g. resumed in a "
            "new process), move to P1 first [m]."
        ),
    )
    tare: bool = Field(
        True,
        description=(
            "Tare the observer in free space: the estimate before contact is the model error "
            "(link masses, load, a torque-sensor bias); it is fitted as a line along the hole "
            "axis over the free descent from P1 and subtracted from the estimate."
        ),
    )
    tare_hold_s: float = Field(
        0.15, ge=0.05, lt=5.0,
        description=(
            "The reference waits this long at P1 before the descent: the observer settles and "
            "the tare takes its first samples at rest [s]."
        ),
    )
    tare_above_m: float = Field(
        0.005, ge=0.0, lt=0.2,
        description=(
            "The tare samples the estimate only while the tip is at least this far above the "
            "(estimated) hole along its axis, where nothing can touch the peg [m]."
        ),
    )
    tare_contact_N: float = Field(
        2.0, gt=0.0, le=50.0,
        description=(
            "The tare stops sampling for good once the tared force exceeds this (something "
            "touched the peg before the rim) [N]."
        ),
    )
    tare_max_force_N: float = Field(
        25.0, gt=0.0, le=150.0,
        description=(
            "Stop the insertion (one line) when the free-space estimate at P1 exceeds this: the "
            "model or the torque sensors are too far off for a force-controlled insertion [N]."
        ),
    )
    withdraw_speed_m_s: float = Field(
        0.015, gt=0.0, le=0.1,
        description=(
            "Peak speed of the (admittance-controlled) withdrawal of the peg from a hole to P1, "
            "before the next hole of target_hole: all [m/s]."
        ),
    )

    @field_validator("pause_force_N")
    @classmethod
    def _pause_ordered(cls, v: tuple[float, float]) -> tuple[float, float]:
        if v[0] > v[1]:
            raise ValueError("the first force (slow-down start) must not exceed the second, "
                             f"got {list(v)}")
        return v


class LimitsConfig(Section):
    """Limits on what peghole reads from outside (no stage reads it: no stage key changes)."""

    image_max_pixels: int = Field(
        50_000_000, ge=1024, le=178_000_000,
        description=(
            "Largest image (width x height) `peghole detect` decodes; read from the file's header "
            "before decoding (a D435 frame is 0.9 Mpx; at most Pillow's own decompression-bomb "
            "ceiling of 179 Mpx)."
        ),
    )
    image_max_side_px: int = Field(
        16384, ge=32, le=65535,
        description="Largest image width or height `peghole detect` decodes [px].",
    )
    image_max_file_bytes: int = Field(
        256 * 1024 * 1024, ge=1024, le=1 << 34,
        description="Largest image file read [bytes].",
    )


class RecordingConfig(Section):
    enabled: bool = Field(True, description="Write RUN_DIR/recording.mcap.")
    chunk_size_bytes: int = Field(
        1024 * 1024, ge=1024, le=1 << 30,
        description=(
            "MCAP chunk size [bytes]; smaller chunks leave more of a cut recording readable."
        ),
    )


# ============================================================================ faults

_Prob = Annotated[float, Field(ge=0.0, le=1.0)]
_BiasNm = Annotated[float, Field(ge=-20.0, le=20.0)]


class CameraFaults(Section):
    """Camera faults the fault layer injects (`peghole_cli.faults`); each capture draws them."""

    drop_probability: _Prob = Field(
        0.0,
        description=("Probability that a capture times out, no frame arriving (librealsense's "
                     "\"Frame didn't arrive within 5000\")."),
    )
    stale_probability: _Prob = Field(
        0.0,
        description="Probability that a capture returns the previous frame, its old time stamp.",
    )
    occlude_probability: _Prob = Field(
        0.0,
        description="Probability that one view (left or right, drawn) of a capture is covered.",
    )
    occlude_fraction: float = Field(
        0.4, gt=0.0, le=1.0,
        description="Share of the image the cover takes, from a drawn edge.",
    )
    occlude_grey_level: int = Field(
        0, ge=0, le=255,
        description="Grey level of the cover (0 black, 255 white).",
    )
    hidden_holes: tuple[Annotated[int, Field(ge=0, le=7)], ...] = Field(
        (), max_length=8,
        description=("True holes (scene order) filled with the surrounding texture in every "
                     "view (simulated backends)."),
    )
    disconnect_after_captures: int = Field(
        0, ge=0, le=100_000,
        description="The camera disconnects after this many captures (0 = never).",
    )


class RobotFaults(Section):
    """Robot faults the fault layer injects (`peghole_cli.faults`)."""

    tau_bias_Nm: tuple[_BiasNm, _BiasNm, _BiasNm, _BiasNm, _BiasNm, _BiasNm, _BiasNm] = Field(
        (0.0,) * 7,
        description="Constant bias added to every measured joint torque tau_J [N m].",
    )
    tau_noise_Nm: float = Field(
        0.0, ge=0.0, le=5.0,
        description="Std of white noise added to tau_J in every state [N m].",
    )
    late_probability: _Prob = Field(
        0.0,
        description=("Probability that a control callback misses its period: the robot repeats "
                     "its last command, the next callback sees the longer period."),
    )
    lost_probability: _Prob = Field(
        0.0,
        description=("Probability that a command packet is lost: the callback ran, the robot "
                     "repeats its last command."),
    )
    max_missed_in_row: int = Field(
        20, ge=1, le=1000,
        description=("Periods in a row without a fresh command before the robot aborts with "
                     "communication_constraints_violation (the Panda: 20)."),
    )
    reflex_motion: int = Field(
        0, ge=0, le=100_000,
        description="A reflex aborts this motion (from 1, per backend session; 0 = none) ...",
    )
    reflex_at_s: float = Field(
        0.0, ge=0.0, le=3600.0,
        description="... this long into it [s] ...",
    )
    reflex_reason: Literal["cartesian_reflex", "joint_reflex", "force_control_safety_violation"] = (
        Field("cartesian_reflex", description="... with this libfranka reason.")
    )


class FaultsConfig(Section):
    """Faults injected at the backend boundary, below the recorder (issue 20; none by default).

    Every draw comes from a generator seeded by (``scene.seed``, ``faults.seed``): the same
    config gives the same faults.
    """

    seed: int = Field(
        0, ge=0, le=2**31 - 1,
        description="The fault stream, mixed with scene.seed.",
    )
    camera: CameraFaults = Field(default_factory=CameraFaults, description="Camera faults.")
    robot: RobotFaults = Field(default_factory=RobotFaults, description="Robot faults.")

    @property
    def active(self) -> bool:
        """Whether any fault is configured (the seed alone injects nothing)."""
        return self.camera != CameraFaults() or self.robot != RobotFaults()


class Config(Section):
    """The whole configuration of a run."""

    backend: SerializeAsAny[BackendSection] = Field(
        default_factory=lambda: _backend_section({}),
        description=("Which backend runs the pipeline: ``kind`` (a name `peghole backends` "
                     "lists) and that backend's own settings."),
    )

    @field_validator("backend", mode="before")
    @classmethod
    def _backend_by_kind(cls, value: Any) -> Any:
        return _backend_section(value)
    scene: SceneConfig = Field(
        default_factory=SceneConfig,
        description="The simulated world (ignored on hardware but for its nominal placement).",
    )
    camera: CameraConfig = Field(
        default_factory=CameraConfig,
        description="Stereo camera model and mount.",
    )
    robot: RobotConfig = Field(
        default_factory=RobotConfig,
        description="Robot description and load.",
    )
    calibrate: CalibrateConfig = Field(
        default_factory=CalibrateConfig,
        description="Stage calibrate.",
    )
    scan: ScanConfig = Field(default_factory=ScanConfig, description="Stage scan.")
    detect: DetectConfig = Field(default_factory=DetectConfig, description="Stage detect.")
    reconstruct: ReconstructConfig = Field(
        default_factory=ReconstructConfig,
        description="Stage reconstruct.",
    )
    localize: LocalizeConfig = Field(default_factory=LocalizeConfig, description="Stage localize.")
    approach: ApproachConfig = Field(default_factory=ApproachConfig, description="Stage approach.")
    insert: InsertConfig = Field(default_factory=InsertConfig, description="Stage insert.")
    recording: RecordingConfig = Field(
        default_factory=RecordingConfig,
        description="MCAP recording.",
    )
    limits: LimitsConfig = Field(
        default_factory=LimitsConfig,
        description="Limits on input images.",
    )
    faults: FaultsConfig = Field(
        default_factory=FaultsConfig,
        description="Faults injected at the backend boundary (tests of recovery; none by default).",
    )

    @model_validator(mode="after")
    def _target_hole_exists(self) -> Config:
        th, n = self.localize.target_hole, self.scene.workpiece.n_holes
        if isinstance(th, int) and th >= n:
            raise ValueError(f"localize.target_hole {th} does not exist: the workpiece has "
                             f"{n} holes (scene.workpiece.n_holes), ids 0-{n - 1}")
        return self

    def section_json(self, name: str) -> str:
        """Canonical JSON of one section (sorted keys), used in stage keys."""
        return json.dumps(getattr(self, name).model_dump(mode="json"), sort_keys=True)


# ============================================================================ loading


class _StrictLoader(yaml.SafeLoader):
    """PyYAML's SafeLoader for untrusted text: no aliases, bounded nesting, no duplicate keys.

    Aliases are refused outright (a config never needs them, and a few nested ones expand to
    gigabytes: "billion laughs"); nesting is capped before PyYAML's recursive composer hits
    Python's recursion limit; a key given twice is an error, not "the last one wins".
    """

    def __init__(self, stream):
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(
                None, None,
                f"alias *{_short(event.anchor)} (aliases and anchors are not allowed here)",
                event.start_mark)
        self._depth += 1
        try:
            if self._depth > MAX_YAML_DEPTH:
                raise yaml.composer.ComposerError(
                    None, None, f"nested deeper than {MAX_YAML_DEPTH} levels",
                    self.peek_event().start_mark)
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1

    def construct_mapping(self, node, deep=False):
        seen: dict = {}
        for key_node, _ in node.value:
            if not isinstance(key_node, yaml.ScalarNode):
                continue
            key = self.construct_object(key_node)
            try:
                first = seen.setdefault(key, key_node)
            except TypeError:
                continue
            if first is not key_node:
                raise yaml.constructor.ConstructorError(
                    None, None,
                    f"duplicate key {_short(key)} (first at line {first.start_mark.line + 1})",
                    key_node.start_mark)
        return super().construct_mapping(node, deep)


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother, _REPR.maxlong = 2, 40, 40, 40
_REPR.maxlist = _REPR.maxtuple = _REPR.maxdict = _REPR.maxset = 8


def _short(value: Any) -> str:
    """A repr bounded in length whatever ``value`` is (error messages never echo big inputs)."""
    try:
        return _REPR.repr(value)
    except Exception:  # noqa: BLE001 - a repr that fails is no reason to lose the error
        return f"<{type(value).__name__}>"


def _clip(text: object, limit: int = 200) -> str:
    text = " ".join(str(text).split())  # one line
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _yaml_problem(exc: Exception) -> str:
    """``at line L, column C: problem`` from any PyYAML error (not all of them carry a mark)."""
    mark = getattr(exc, "problem_mark", None)
    where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
    problem = getattr(exc, "problem", None) or getattr(exc, "reason", None) or str(exc)
    return f"{where}: {_clip(problem, 160)}"


def parse_yaml_text(text: str, source: str, *, max_bytes: int = MAX_CONFIG_BYTES) -> Any:
    """Parse untrusted YAML with `_StrictLoader`; any problem is a one-line `ConfigError`."""
    if len(text) > max_bytes or len(text.encode("utf-8", "surrogatepass")) > max_bytes:
        raise ConfigError(f"{source}: larger than {max_bytes // 1024} KiB; not a peghole config")
    try:
        return yaml.load(text, Loader=_StrictLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        raise ConfigError(f"{source}: malformed YAML{_yaml_problem(exc)}") from None
    except (ValueError, TypeError, OverflowError, RecursionError) as exc:
        # e.g. an integer of more than 4300 digits, a timestamp with month 13
        raise ConfigError(f"{source}: malformed YAML: {_clip(exc, 160)}") from None


def load_config_text(text: str, source: str) -> dict:
    """The YAML text of a config (a file's, or one stored in a recording) as a plain dict.

    Bounded (`MAX_CONFIG_BYTES`, `MAX_YAML_DEPTH`), no aliases, no duplicate keys; every
    problem is one `ConfigError` line naming ``source``.  Validate the result with
    `validate_config`.
    """
    loaded = parse_yaml_text(text, source)
    if loaded is None:
        return {}
    if not isinstance(loaded, dict):
        raise ConfigError(f"{source}: the top level must be a mapping of sections, "
                          f"got {type(loaded).__name__}")
    return loaded


_KEY_PATH = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(\.[A-Za-z_][A-Za-z0-9_]*)*")


def _set_path(data: dict, dotted: str, value: Any, origin: str) -> None:
    parts = dotted.split(".")
    if not all(parts):
        raise ConfigError(f"{origin}: bad key path {_short(dotted)}")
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
        raise ConfigError(f"--set {_short(text)}: expected KEY.PATH=VALUE")
    key, raw = text.split("=", 1)
    key = key.strip()
    if len(key) > 200 or not _KEY_PATH.fullmatch(key):
        raise ConfigError(f"--set {_short(key)}: bad key path (dotted names, e.g. scene.seed)")
    if len(raw) > MAX_OVERRIDE_BYTES:
        raise ConfigError(f"--set {key}: the value is longer than {MAX_OVERRIDE_BYTES // 1024} KiB")
    if not raw.strip():
        return key, ""
    try:
        value = parse_yaml_text(raw, f"--set {key}")
    except ConfigError as exc:
        raise ConfigError(f"{exc} (in the value {_short(raw)})") from None
    return key, value


def apply_overrides(data: dict, overrides: tuple[str, ...] | list[str] = ()) -> dict:
    """Apply ``--set KEY.PATH=VALUE`` strings to a config dict in place; returns it."""
    for ov in overrides:
        key, value = parse_override(ov)
        _set_path(data, key, value, "--set")
    return data


def _format_validation_error(exc: ValidationError, origin: str, limit: int = 3) -> str:
    """One line: the first few problems, each as ``key.path: problem (got <short repr>)``."""
    items = []
    errors = exc.errors()
    for err in errors[:limit]:
        loc = [_clip(p, 40) for p in err["loc"]]
        msg = _clip(err["msg"], 160)
        if err["type"] == "extra_forbidden":
            msg = "unknown key"
        inp = err.get("input")
        if err["type"] == "value_error":  # our own validators' messages name the value
            msg = msg.removeprefix("Value error, ")
        elif err["type"] != "missing" and not isinstance(inp, dict) and msg != "unknown key":
            msg += f" (got {_short(inp)})"
        # A whole-config check names its keys itself.
        items.append(f"{'.'.join(loc)}: {msg}" if loc else msg)
    more = f"; and {len(errors) - limit} more" if len(errors) > limit else ""
    return f"{origin}: " + "; ".join(items) + more


def validate_config(data: dict, source: str) -> Config:
    """`Config` from a dict, or a one-line `ConfigError` naming ``source`` and the key path."""
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(exc, source)) from None
    except RecursionError:
        raise ConfigError(f"{source}: nested too deeply") from None


def read_config_file(path: str | Path) -> str:
    """The text of a config file: a regular file of at most `MAX_CONFIG_BYTES`, UTF-8."""
    p = Path(path)
    try:
        st = os.stat(p)
    except FileNotFoundError:
        raise ConfigError(f"{p}: config file not found") from None
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
    if stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"{p}: is a directory, not a config file")
    if not stat.S_ISREG(st.st_mode):
        # A FIFO would block forever, /dev/zero never ends.
        raise ConfigError(f"{p}: not a regular file (a pipe or device); give a YAML file")
    if st.st_size > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: {st.st_size} bytes, larger than "
                          f"{MAX_CONFIG_BYTES // 1024} KiB; not a peghole config")
    try:
        with open(p, "rb") as f:
            raw = f.read(MAX_CONFIG_BYTES + 1)
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read ({exc.strerror})") from None
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{p}: larger than {MAX_CONFIG_BYTES // 1024} KiB; not a peghole config")
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start})") from None


def load_config(path: str | Path | None, overrides: tuple[str, ...] | list[str] = ()) -> Config:
    """Load a YAML config, apply ``--set`` overrides, validate. Raises `ConfigError`."""
    data: dict = {}
    origin = "<defaults>"
    if path is not None:
        origin = str(path)
        data = load_config_text(read_config_file(path), origin)
    apply_overrides(data, overrides)
    src = origin
    if overrides:
        keys = ", ".join(ov.split("=", 1)[0].strip() for ov in overrides)
        src = f"{origin} (with --set {_clip(keys, 120)})"
    return validate_config(data, src)


def dump_config(cfg: Config) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)


def config_schema() -> dict:
    """The JSON schema of a config file; ``backend`` is one of the registered backends' models
    (those whose config model can be imported here)."""
    from pydantic.json_schema import models_json_schema

    from peghole_cli import registry
    from peghole_cli.errors import UserError

    schema = Config.model_json_schema()
    models = {}
    for kind in registry.names():
        try:
            models[kind] = backend_model(kind)
        except UserError:  # a plugin that cannot be imported here
            continue
    _, extra = models_json_schema([(m, "validation") for m in models.values()],
                                  ref_template="#/$defs/{model}")
    defs = schema.setdefault("$defs", {})
    defs.update(extra.get("$defs", {}))
    defs.pop("BackendSection", None)
    ref = {kind: f"#/$defs/{m.__name__}" for kind, m in models.items()}
    schema["properties"]["backend"] = {
        "description": Config.model_fields["backend"].description,
        "discriminator": {"mapping": ref, "propertyName": "kind"},
        "oneOf": [{"$ref": r} for r in ref.values()],
        "title": "Backend",
    }
    return schema
