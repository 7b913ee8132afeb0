"""The one robot description shared by the controller's model (pinocchio) and the MuJoCo plant.

Kinematics and meshes come from the Panda URDF shipped with pybullet (``pybullet_data``), resolved
at run time from the installed package.  The link inertias are REPLACED by the identified
parameters of Gaz et al. 2019 (``assets/panda_gaz2019.yaml``; link frames there = link1..link7
frames of the URDF, CoM in the link frame, barycentric inertia), the gripper fingers are fixed,
closed on the peg, and the load (gripper + camera support + peg, `RobotConfig.load_*`) is the
inertia of the flange link ``panda_link8``.  The hand and finger links carry no inertia of their
own: the load stands for them.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from dataclasses import dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from peghole_cli.config import Perturbation, RobotConfig
from peghole_cli.limits import reference_data

ARM_LINKS = tuple(f"panda_link{i}" for i in range(1, 8))
FLANGE_LINK = "panda_link8"
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
MASSLESS_LINKS = ("panda_hand", "panda_leftfinger", "panda_rightfinger", "panda_grasptarget")


@lru_cache(maxsize=1)
def panda_urdf_path() -> Path:
    """``pybullet_data/franka_panda/panda.urdf`` of the installed pybullet."""
    import pybullet_data

    path = Path(pybullet_data.getDataPath()) / "franka_panda" / "panda.urdf"
    if not path.exists():
        raise FileNotFoundError(f"{path}: the Panda URDF of pybullet_data is missing")
    return path


@dataclass(frozen=True)
class PandaDynamics:
    """Dynamic parameters of links 1..7 (Gaz 2019), the flange load and the joint friction.

    Attributes:
      mass_kg: (7,) link masses.
      com_link_m: (7, 3) centres of mass in the link frames.
      inertia_kgm2: (7, 6) barycentric inertias [Ixx, Ixy, Ixz, Iyy, Iyz, Izz].
      load_mass_kg, load_com_flange_m, load_inertia_kgm2: the load on the flange (diagonal
        barycentric inertia along the flange axes).
      phi1_Nm, phi2_s_per_rad, phi3_rad_per_s: (7,) Gaz sigmoid friction parameters.
    """

    mass_kg: np.ndarray
    com_link_m: np.ndarray
    inertia_kgm2: np.ndarray
    load_mass_kg: float
    load_com_flange_m: np.ndarray
    load_inertia_kgm2: np.ndarray
    phi1_Nm: np.ndarray
    phi2_s_per_rad: np.ndarray
    phi3_rad_per_s: np.ndarray


def nominal_dynamics(robot: RobotConfig) -> PandaDynamics:
    """The identified parameters of the reference YAML plus the configured load."""
    ref = reference_data()
    links = ref["links"]
    fr = ref["friction"]
    return PandaDynamics(
        mass_kg=np.array([lk["mass_kg"] for lk in links], dtype=float),
        com_link_m=np.array([lk["com_m"] for lk in links], dtype=float),
        inertia_kgm2=np.array([lk["inertia_kgm2"] for lk in links], dtype=float),
        load_mass_kg=float(robot.load_mass_kg),
        load_com_flange_m=np.array(robot.load_com_m, dtype=float),
        load_inertia_kgm2=np.array(robot.load_inertia_kgm2, dtype=float),
        phi1_Nm=np.array(fr["phi1_Nm"], dtype=float),
        phi2_s_per_rad=np.array(fr["phi2_s_per_rad"], dtype=float),
        phi3_rad_per_s=np.array(fr["phi3_rad_per_s"], dtype=float),
    )


def perturbed_dynamics(dyn: PandaDynamics, pert: Perturbation,
                       rng: np.random.Generator) -> PandaDynamics:
    """The plant's parameters: link masses (and inertias) and friction scaled by random factors,
    the load's mass off by a fixed and a random amount.

    ``distribution: normal``: factors ``1 + N(0, rel)``; ``uniform``: ``1 + U(-rel, rel)``; the
    mass factors clipped to [0.5, 1.5], the friction's to [0, 2]; the load gets
    ``load_mass_kg`` plus ``load_mass_spread_kg`` times a unit draw of the same kind (at least
    0.05 kg stays).  The draws come in a fixed order (7 masses, 7 frictions, then the load), so
    the draws after them (the camera mount, `scene.world`) do not depend on the values.
    """
    if not pert.enabled:
        return dyn

    def unit(n: int) -> np.ndarray:
        if pert.distribution == "uniform":
            return rng.uniform(-1.0, 1.0, n)
        return rng.standard_normal(n)

    s_mass = np.clip(1.0 + pert.link_mass_rel * unit(7), 0.5, 1.5)
    s_fric = np.clip(1.0 + pert.friction_rel * unit(7), 0.0, 2.0)
    load = dyn.load_mass_kg + pert.load_mass_kg
    if pert.load_mass_spread_kg > 0.0:
        load += pert.load_mass_spread_kg * float(unit(1)[0])
    return replace(
        dyn,
        mass_kg=dyn.mass_kg * s_mass,
        inertia_kgm2=dyn.inertia_kgm2 * s_mass[:, None],
        load_mass_kg=max(0.05, load),
        phi1_Nm=dyn.phi1_Nm * s_fric,
    )


def _inertial(mass: float, com: np.ndarray, inertia6: np.ndarray) -> ET.Element:
    el = ET.Element("inertial")
    ET.SubElement(el, "origin", xyz=" ".join(f"{c:.9g}" for c in com), rpy="0 0 0")
    ET.SubElement(el, "mass", value=f"{mass:.9g}")
    names = ("ixx", "ixy", "ixz", "iyy", "iyz", "izz")
    ET.SubElement(el, "inertia", {n: f"{v:.9g}" for n, v in zip(names, inertia6)})
    return el


def _set_inertial(link: ET.Element, inertial: ET.Element | None) -> None:
    for old in link.findall("inertial"):
        link.remove(old)
    if inertial is not None:
        link.insert(0, inertial)


def _find(parent: ET.Element, path: str) -> ET.Element:
    el = parent.find(path)
    if el is None:
        raise ValueError(f"the robot description has no {path}")
    return el


def _close_fingers(root: ET.Element, half_opening_m: float) -> None:
    """Turn the finger slides into fixed joints, closed on the peg (inner faces at ±half)."""
    for name, sign in (("panda_finger_joint1", 1.0), ("panda_finger_joint2", -1.0)):
        joint = _find(root, f"joint[@name='{name}']")
        joint.set("type", "fixed")
        for tag in ("axis", "limit", "mimic"):
            for el in joint.findall(tag):
                joint.remove(el)
        _find(joint, "origin").set("xyz", f"0 {sign * half_opening_m:.9g} 0.0584")


def _absolute_meshes(root: ET.Element, base: Path) -> None:
    for mesh in root.iter("mesh"):
        fn = mesh.get("filename", "")
        if fn.startswith("package://"):
            mesh.set("filename", str(base / fn[len("package://"):]))


def panda_urdf(dyn: PandaDynamics, finger_half_opening_m: float) -> str:
    """The Gaz-parameterised Panda URDF (absolute mesh paths) for pinocchio and MuJoCo.

    Carries a ``<mujoco><compiler .../></mujoco>`` element (ignored by pinocchio) so that MuJoCo
    keeps visual geoms and the fixed flange/hand bodies the scene attaches the tool to.
    """
    src = panda_urdf_path()
    root = ET.fromstring(src.read_text())
    links = {lk.get("name"): lk for lk in root.findall("link")}
    for i, name in enumerate(ARM_LINKS):
        _set_inertial(links[name],
                      _inertial(dyn.mass_kg[i], dyn.com_link_m[i], dyn.inertia_kgm2[i]))
    Ix, Iy, Iz = dyn.load_inertia_kgm2
    _set_inertial(links[FLANGE_LINK],
                  _inertial(dyn.load_mass_kg, dyn.load_com_flange_m,
                            np.array([Ix, 0, 0, Iy, 0, Iz])))
    for name in MASSLESS_LINKS:
        _set_inertial(links[name], None)
    _close_fingers(root, finger_half_opening_m)
    _absolute_meshes(root, src.parent)
    mj = ET.SubElement(root, "mujoco")
    ET.SubElement(mj, "compiler", discardvisual="false", fusestatic="false",
                  inertiafromgeom="false", balanceinertia="false", strippath="false")
    return ET.tostring(root, encoding="unicode")
