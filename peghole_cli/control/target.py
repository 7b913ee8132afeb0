"""The targets of the approach and the insertion: estimated hole frames Σh and the peg tip Σp.

``localize/holes.json`` (written by the localize stage; base frame = the robot base Σ, SI units,
matrices row-major)::

    {
      "target": 0,                         # index of the best hole (into "holes")
      "holes": [
        {
          "index": 0,                      # position in this list's (detection) order
          "id": 2,                         # the hole's number on the workpiece model (what
                                           #   `localize.target_hole: N` names); null: no model
                                           #   hole; no "id" key at all: the index stands for it
          "p_base_m": [x, y, z],           # hole centre O_h on the top surface
          "a_base": [ax, ay, az],          # unit OUTWARD hole axis a_h (the surface normal)
          "T_base_hole": [[...], ...],     # optional 4x4 Σh: origin O_h, z = a_h; x = the
                                           #   direction in which the surface curves, if known
                                           #   (the fingers are turned perpendicular to it);
                                           #   else built from p and a (`geometry.frame_from_axis`)
          "sigma_lateral_mm": 0.02,        # optional: 1-sigma uncertainty across the axis
          "uncertainty_mm": 0.03,          # optional: 1-sigma position uncertainty (used where
                                           #   sigma_lateral_mm is missing)
          "diameter_m": 0.0124             # optional
        }, ...
      ],
      "T_flange_pegtip": [[...], ...]      # optional 4x4 Σp in the flange frame used for the
                                           #   localisation; default: the nominal peg tip
    }

Which holes are inserted into is ``localize.target_hole``: ``"best"`` (holes.json's ``target``),
a hole id, or ``"all"`` (every hole with an id, in the order of their ids).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from peghole_cli.config import PegConfig
from peghole_cli.errors import InputError
from peghole_cli.geometry import frame_from_axis
from peghole_cli.scene.tool import nominal_T_flange_pegtip

HOLES_FILE = "holes.json"

TargetChoice = int | str
"""`LocalizeConfig.target_hole`: a hole id, ``"best"`` or ``"all"``."""


@dataclass(frozen=True)
class Target:
    """A hole to insert into: its index in holes.json, its id, Σh, the peg tip Σp to use, and
    what the localization says of its precision (None: not stated)."""

    index: int
    hole_id: int
    T_base_hole: np.ndarray
    T_flange_pegtip: np.ndarray
    sigma_lateral_mm: float | None = None
    diameter_m: float | None = None

    def P1(self, delta1_m: float) -> np.ndarray:
        """P1 = O_h + Δ1 a_h (§III-C)."""
        return self.T_base_hole[:3, 3] + delta1_m * self.T_base_hole[:3, 2]

    @property
    def a_insert(self) -> np.ndarray:
        """The insertion direction -a_h."""
        return -self.T_base_hole[:3, 2]


def hole_id(hole: dict) -> int:
    """A holes.json entry's id: ``id`` (the workpiece model's number), else its ``index``."""
    return int(hole["id"] if hole.get("id") is not None else hole["index"])


def _numbered(holes: list[dict]) -> list[tuple[int, dict]]:
    """(id, entry) of the holes a user can name: with ids (localize numbers the holes on the
    workpiece model), those that have one (``id: null`` is a hole that is no model hole);
    without (an older holes.json), every hole by its index."""
    try:
        if any("id" in h for h in holes):
            return [(int(h["id"]), h) for h in holes if h.get("id") is not None]
        return [(int(h["index"]), h) for h in holes]
    except (TypeError, ValueError):
        raise InputError("holes.json: a hole's 'id' is not an integer") from None


def _hole_frame(hole: dict) -> np.ndarray:
    label = hole.get("id", hole.get("index"))
    p = np.asarray(hole["p_base_m"], dtype=float)
    a = np.asarray(hole["a_base"], dtype=float)
    if p.shape != (3,) or a.shape != (3,) or not np.isfinite(p).all() or np.linalg.norm(a) < 1e-9:
        raise InputError(f"holes.json: hole {label}: bad p_base_m or a_base")
    a = a / np.linalg.norm(a)
    if "T_base_hole" not in hole:
        return frame_from_axis(p, a)
    T = np.asarray(hole["T_base_hole"], dtype=float)
    if T.shape != (4, 4) or abs(T[:3, 2] @ a - 1.0) > 1e-6:
        raise InputError(f"holes.json: hole {label}: T_base_hole must be 4x4 with z = a_base")
    T = T.copy()
    T[:3, 3] = p
    return T


def _optional_float(hole: dict, *names: str) -> float | None:
    for name in names:
        v = hole.get(name)
        if v is not None:
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise InputError(f"holes.json: hole {hole.get('index')}: {name} must be a "
                                 f"number, got {v!r}") from None
            if not math.isfinite(f) or f < 0:
                raise InputError(f"holes.json: hole {hole.get('index')}: {name} must be a "
                                 f"finite number >= 0, got {v!r}")
            return f
    return None


def _entries(doc: dict) -> tuple[list[dict], int]:
    try:
        holes = list(doc["holes"])
        target = int(doc.get("target", 0))
        for h in holes:
            int(h["index"])
    except (KeyError, TypeError, ValueError):
        raise InputError("holes.json: needs 'holes' (list with 'index', 'p_base_m', 'a_base') "
                         "and a 'target' that is one of their indices") from None
    if not any(int(h["index"]) == target for h in holes):
        raise InputError("holes.json: needs 'holes' (list with 'index', 'p_base_m', 'a_base') "
                         "and a 'target' that is one of their indices")
    return holes, target


def parse_holes(doc: dict) -> tuple[int, np.ndarray, np.ndarray | None]:
    """(target index, T_base_hole of the target (4x4, z = outward axis), T_flange_pegtip | None)."""
    holes, target = _entries(doc)
    hole = next(h for h in holes if int(h["index"]) == target)
    T_fp = doc.get("T_flange_pegtip")
    return target, _hole_frame(hole), (np.asarray(T_fp, dtype=float) if T_fp is not None else None)


def requested_holes(doc: dict, choice: TargetChoice) -> list[dict]:
    """The holes.json entries to insert into, in order: the best (``target``), the one whose id
    is ``choice``, or every hole by id (``"all"``)."""
    holes, target = _entries(doc)
    if choice == "best":
        return [next(h for h in holes if int(h["index"]) == target)]
    numbered = _numbered(holes)
    ids = [i for i, _ in numbered]
    if len(set(ids)) != len(ids):
        raise InputError(f"holes.json: hole ids {ids} are not unique")
    if choice == "all":
        if not numbered:
            raise InputError("holes.json: no hole has an id (none matched the workpiece model)")
        return [h for _, h in sorted(numbered, key=lambda t: t[0])]
    if isinstance(choice, str) and not choice.isdigit():
        raise InputError(f"localize.target_hole={choice!r}: a hole id, 'best' or 'all'")
    want = int(choice)
    if want not in ids:
        raise InputError(f"localize.target_hole={want}: holes.json has holes {sorted(ids)} only "
                         "(see localize/overlays for their numbers)")
    return [numbered[ids.index(want)][1]]


def load_targets(localize_dir: Path, peg: PegConfig, choice: TargetChoice = "best"
                 ) -> list[Target]:
    """The requested targets of ``localize_dir/holes.json`` (see `requested_holes`); Σp the
    nominal peg tip unless holes.json names one."""
    path = Path(localize_dir) / HOLES_FILE
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read the localized holes ({exc})") from None
    if not isinstance(doc, dict):
        raise InputError(f"{path}: not a holes.json document (a JSON object)")
    T_fp_doc = doc.get("T_flange_pegtip")
    T_fp = nominal_T_flange_pegtip(peg) if T_fp_doc is None else np.asarray(T_fp_doc, float)
    if T_fp.shape != (4, 4):
        raise InputError(f"{path}: T_flange_pegtip must be 4x4")
    return [Target(int(h["index"]), hole_id(h), _hole_frame(h), T_fp,
                   _optional_float(h, "sigma_lateral_mm", "uncertainty_mm"),
                   _optional_float(h, "diameter_m"))
            for h in requested_holes(doc, choice)]


def load_target(localize_dir: Path, peg: PegConfig) -> Target:
    """The best target of ``localize_dir/holes.json`` (holes.json's ``target``)."""
    return load_targets(localize_dir, peg, "best")[0]


def refusal(target: Target, peg_diameter_m: float, hole_diameter_m: float,
            max_fraction: float) -> str:
    """Why ``target`` is not precise enough to insert into ("" if it is): its lateral
    uncertainty above ``max_fraction`` of the radial clearance (D_hole - d_peg)/2.  A hole whose
    uncertainty is not stated is not refused."""
    d_hole = target.diameter_m if target.diameter_m else hole_diameter_m
    clearance_mm = 0.5 * (d_hole - peg_diameter_m) * 1e3
    sigma = target.sigma_lateral_mm
    if clearance_mm <= 0:
        return f"no clearance (hole {d_hole * 1e3:.2f} mm, peg {peg_diameter_m * 1e3:.2f} mm)"
    bound = max_fraction * clearance_mm
    if sigma is None or sigma <= bound:
        return ""
    return (f"lateral uncertainty {sigma:.3f} mm exceeds {bound:.3f} mm ({max_fraction:g} of "
            f"the {clearance_mm:.3f} mm radial clearance)")
