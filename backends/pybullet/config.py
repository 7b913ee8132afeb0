"""The pybullet backend's config section (``backend: {kind: pybullet, ...}``), beside its code.

The registry (`peghole_cli.registry`) imports this module to validate a ``backend`` section of
this kind without importing pybullet.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from peghole_cli.config import BackendSection, Perturbation, Upto1e5x7, Upto1e6x7


class PybulletBackendConfig(BackendSection):
    kind: Literal["pybullet"] = "pybullet"
    timestep_s: float = Field(
        0.001, gt=0.0, le=0.001,
        description="Physics time step [s]; the 1 ms control period is an integer number of steps.",
    )
    velocity_gain_Nm_s_per_rad: Upto1e5x7 = Field(
        (600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0),
        description=(
            "Gains of the emulated internal joint-velocity loop of the Panda [N m s/rad] "
            "(evaluated implicitly: pybullet has no rotor inertia)."
        ),
    )
    position_gain_Nm_per_rad: Upto1e6x7 = Field(
        (3000.0, 3000.0, 3000.0, 3000.0, 1250.0, 750.0, 250.0),
        description=(
            "Gains on the integral of the joint-velocity error of the emulated internal loop "
            "[N m/rad]; 0 gives a pure velocity loop."
        ),
    )
    reflex_contact_force_N: float = Field(
        150.0, gt=0.0, le=1000.0,
        description=(
            "Cartesian reflex: abort a motion when the true contact force on the peg exceeds this "
            "[N] (a safety limit: it cannot be switched off)."
        ),
    )
    perturbation: Perturbation = Field(
        default_factory=Perturbation,
        description="Plant/model mismatch.",
    )
    renderer: Literal["auto", "egl", "tiny"] = Field(
        "auto",
        description=(
            "Camera renderer: 'egl' pybullet's EGL renderer plugin (OpenGL offscreen; an error if "
            "it does not load), 'tiny' TinyRenderer (CPU, ~10x slower), 'auto' EGL where it loads, "
            "else TinyRenderer with a note."
        ),
    )
