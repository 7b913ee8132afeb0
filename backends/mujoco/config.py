"""The MuJoCo backend's config section (``backend: {kind: mujoco, ...}``), beside its code.

The registry (`peghole_cli.registry`) imports this module to validate a ``backend`` section of
this kind without importing mujoco.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from peghole_cli.config import BackendSection, Perturbation, Upto1e5x7, Upto1e6x7, Upto10


class MujocoBackendConfig(BackendSection):
    kind: Literal["mujoco"] = "mujoco"
    timestep_s: float = Field(
        0.001, gt=0.0, le=0.001,
        description="Physics time step [s]; the 1 ms control period is an integer number of steps.",
    )
    velocity_gain_Nm_s_per_rad: Upto1e5x7 = Field(
        (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0),
        description="Gains of the emulated internal joint-velocity loop of the Panda [N m s/rad].",
    )
    position_gain_Nm_per_rad: Upto1e6x7 = Field(
        (3000.0, 3000.0, 3000.0, 3000.0, 1250.0, 750.0, 250.0),
        description=(
            "Gains on the integral of the joint-velocity error (the commanded velocity integrated "
            "from the motion start) of the emulated internal loop [N m/rad]; 0 gives a pure "
            "velocity loop."
        ),
    )
    armature_kgm2: tuple[Upto10, Upto10, Upto10, Upto10, Upto10, Upto10, Upto10] = Field(
        (0.1, 0.1, 0.1, 0.1, 0.05, 0.05, 0.05),
        description=(
            "Reflected rotor inertia of each joint in the plant (motor side of the torque sensor) "
            "[kg m^2]."
        ),
    )
    tau_J_includes_friction: bool = Field(
        False,
        description=(
            "Report tau_J with the Gaz joint friction inside it (friction on the link side of the "
            "torque sensor); default: friction is on the motor side, so tau_J = M ddq + C dq + g - "
            "J^T h."
        ),
    )
    reflex_contact_force_N: float = Field(
        150.0, gt=0.0, le=1000.0,
        description=(
            "Cartesian reflex: abort a motion when the true contact force on the tool exceeds this "
            "[N] (a safety limit: it cannot be switched off)."
        ),
    )
    perturbation: Perturbation = Field(
        default_factory=Perturbation,
        description="Plant/model mismatch.",
    )
    render_gl: Literal["egl", "osmesa", "glfw"] = Field(
        "egl",
        description="MuJoCo OpenGL backend for offscreen rendering (MUJOCO_GL).",
    )
