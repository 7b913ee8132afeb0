"""The libfranka_stub backend's config section (``backend: {kind: libfranka_stub, ...}``).

The registry (`peghole_cli.registry`) imports this module to validate a ``backend`` section of
this kind without importing panda-python or librealsense.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field

from peghole_cli.config import BackendSection, Vec3, Vec6, Vec7


class LibfrankaStubConfig(BackendSection):
    """A real Panda (libfranka 0.9.2 through panda-python) + D435, or the same cell emulated."""

    kind: Literal["libfranka_stub"] = "libfranka_stub"
    driver: Literal["panda_py", "fci_emulator"] = Field(
        "panda_py",
        description=(
            "'panda_py': a real Panda at robot_ip through panda-python's bundled libfranka 0.9.2 "
            "(pip install 'peghole[panda]'); 'fci_emulator': the same libfranka client against the "
            "FCI emulator on a loopback address, which peghole starts and stops itself (the MuJoCo "
            "cell behind it)."
        ),
    )
    camera: Literal["realsense", "realsense_file", "emulated"] = Field(
        "realsense",
        description=(
            "'realsense': a D435 through pyrealsense2 (IR 1 = left, IR 2 = right, Y8, emitter "
            "off); 'realsense_file': a RealSense recording (.bag/.db3) played back through the "
            "same driver; 'emulated': the emulator's rendered frames fed through a librealsense "
            "software_device (driver fci_emulator only)."
        ),
    )
    robot_ip: str = Field(
        "172.16.0.2", min_length=1, max_length=253,
        description=(
            "Address of the Panda's control box (FCI); with driver fci_emulator 'auto' picks a "
            "free loopback address."
        ),
    )
    camera_serial: str | None = Field(
        None, max_length=64,
        description="Serial number of the D435 to open; the first one found if unset.",
    )
    camera_file: str | None = Field(
        None, max_length=4096,
        description="RealSense recording to play back (camera: realsense_file).",
    )
    camera_fps: Literal[6, 15, 30, 60, 90] = Field(
        30,
        description="IR stream rate of the D435 [Hz].",
    )
    realtime: Literal["enforce", "ignore"] = Field(
        "enforce",
        description=(
            "libfranka's RealtimeConfig: 'enforce' refuses to control without a real-time kernel "
            "(use on the robot's PC); 'ignore' for the emulator."
        ),
    )
    limit_rate: bool = Field(
        True,
        description=(
            "libfranka's rate limiter on the commands (0.9.2's default). It keeps the command "
            "consistent with the robot's dq_d/ddq_d when the client missed a period and the robot "
            "extrapolated (a jerk-limited controller alone then trips "
            "joint_motion_generator_acceleration_discontinuity). Off: every command is checked "
            "against the robot's dq_d/ddq_d before it is sent."
        ),
    )
    cutoff_frequency_Hz: float = Field(
        1000.0, ge=10.0, le=1000.0,
        description=(
            "libfranka's low-pass cutoff on the commands; 1000 Hz (kMaxCutoffFrequency) switches "
            "it off. 0.9.2's default of 100 Hz lags the commanded velocity by ~1.6 ms."
        ),
    )
    joint_impedance_Nm_per_rad: Vec7 = Field(
        (3000.0, 3000.0, 3000.0, 2500.0, 2500.0, 2000.0, 2000.0),
        description=(
            "Stiffness of the robot's internal joint impedance controller (setJointImpedance) [N "
            "m/rad]."
        ),
    )
    lower_torque_thresholds_Nm: Vec7 = Field(
        (20.0,) * 7,
        description="setCollisionBehavior: contact torque thresholds per joint [N m].",
    )
    upper_torque_thresholds_Nm: Vec7 = Field(
        (40.0,) * 7,
        description="setCollisionBehavior: collision (reflex) torque thresholds per joint [N m].",
    )
    lower_force_thresholds_N: Vec6 = Field(
        (20.0,) * 6,
        description=(
            "setCollisionBehavior: contact force/moment thresholds (x y z [N], rx ry rz [N m])."
        ),
    )
    upper_force_thresholds_N: Vec6 = Field(
        (40.0,) * 6,
        description="setCollisionBehavior: collision (cartesian_reflex) force/moment thresholds.",
    )
    load_mass_kg: float = Field(
        0.9, ge=0.0, le=3.0,
        description=(
            "setLoad: what the hand carries beyond the hand itself (peg, camera and mount) [kg]."
        ),
    )
    load_com_m: Vec3 = Field(
        (0.0, 0.0, 0.06),
        description="setLoad: its centre of mass in the flange frame [m].",
    )
    load_inertia_kgm2: tuple[float, float, float, float, float, float, float, float, float] = Field(
        (0.002, 0.0, 0.0, 0.0, 0.002, 0.0, 0.0, 0.0, 0.001),
        description="setLoad: its inertia about the centre of mass, row-major 3x3 [kg m^2].",
    )
    auto_recover: bool = Field(
        False,
        description=(
            "After a reflex, run automatic_error_recovery without asking. Off: the operator "
            "confirms on the terminal (a run without a terminal stops)."
        ),
    )
    emulator_startup_s: float = Field(
        180.0, gt=1.0, le=900.0,
        description=(
            "driver fci_emulator: how long to wait for the emulator to build its world and listen "
            "[s]."
        ),
    )
    emulator_latency_ms: float = Field(
        0.0, ge=0.0, le=100.0,
        description="Emulator fault: each command becomes usable this long after it arrived [ms].",
    )
    emulator_loss: float = Field(
        0.0, ge=0.0, le=1.0,
        description="Emulator fault: probability of dropping each command.",
    )
    emulator_stall_ms: float = Field(
        0.0, ge=0.0, le=10000.0,
        description=(
            "Emulator fault: commands are lost for this long (25 ms -> "
            "communication_constraints_violation) ..."
        ),
    )
    emulator_stall_motion: int = Field(
        0, ge=0, le=100000,
        description="... in this motion (counted from 1; 0 = none) ...",
    )
    emulator_stall_at_s: float = Field(
        0.0, ge=0.0, le=3600.0,
        description="... from this time into it [s].",
    )
    emulator_reflex: str = Field(
        "", max_length=80,
        description="Emulator fault: a libfranka error name (e.g. cartesian_reflex) raised ...",
    )
    emulator_reflex_motion: int = Field(
        0, ge=0, le=100000,
        description="... in this motion (0 = none) ...",
    )
    emulator_reflex_at_s: float = Field(
        0.0, ge=0.0, le=3600.0,
        description="... at this time into it [s].",
    )
    emulator_kill_motion: int = Field(
        0, ge=0, le=100000,
        description=(
            "Emulator fault: the emulator process dies (SIGKILL) in this motion (0 = never) ..."
        ),
    )
    emulator_kill_at_s: float = Field(
        0.0, ge=0.0, le=3600.0,
        description="... at this time into it [s].",
    )
    emulator_grace_ms: float = Field(
        0.0, ge=0.0, le=20.0,
        description=(
            "Emulator: how long a period may wait for a late answer before it counts as lost (the "
            "emulated robot's clock slows instead). 0 = the Panda's behaviour; a machine without a "
            "real-time kernel needs a few ms."
        ),
    )
