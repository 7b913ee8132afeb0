"""The target of the approach and the insertion: the estimated hole frame Σh and the peg tip Σp.

``localize/holes.json`` (written by the localize stage; base frame = the robot base Σ, SI units,
matrices row-major)::

    {
      "target": 0,                         # index of the hole to insert into (into "holes")
      "holes": [
        {
          "index": 0,
          "p_base_m": [x, y, z],           # hole centre O_h on the top surface
          "a_base": [ax, ay, az],          # unit OUTWARD hole axis a_h (the surface normal)
          "T_base_hole": [[...], ...],     # optional 4x4 Σh: origin O_h, z = a_h; x = the
                                           #   direction in which the surface curves, if known
                                           #   (the fingers are turned perpendicular to it);
                                           #   else built from p and a (`geometry.frame_from_axis`)
          "uncertainty_mm": 0.3,           # optional: 1-sigma position uncertainty
          "diameter_m": 0.0124             # optional
        }, ...
      ],
      "T_flange_pegtip": [[...], ...]      # optional 4x4 Σp in the flange frame used for the
                                           #   localisation; default: the nominal peg tip
    }
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from peghole_cli.config import PegConfig
from peghole_cli.errors import InputError
from peghole_cli.geometry import frame_from_axis
from peghole_cli.scene.tool import nominal_T_flange_pegtip

HOLES_FILE = "holes.json"


@dataclass(frozen=True)
class Target:
    """The hole to insert into (its index in holes.json, Σh) and the peg tip Σp to use."""

    index: int
    T_base_hole: np.ndarray
    T_flange_pegtip: np.ndarray

    def P1(self, delta1_m: float) -> np.ndarray:
        """P1 = O_h + Δ1 a_h (§III-C)."""
        return self.T_base_hole[:3, 3] + delta1_m * self.T_base_hole[:3, 2]

    @property
    def a_insert(self) -> np.ndarray:
        """The insertion direction -a_h."""
        return -self.T_base_hole[:3, 2]


def parse_holes(doc: dict) -> tuple[int, np.ndarray, np.ndarray | None]:
    """(target index, T_base_hole of the target (4x4, z = outward axis), T_flange_pegtip | None)."""
    try:
        holes = doc["holes"]
        target = int(doc.get("target", 0))
        hole = next(h for h in holes if int(h["index"]) == target)
    except (KeyError, TypeError, ValueError, StopIteration):
        raise InputError("holes.json: needs 'holes' (list with 'index', 'p_base_m', 'a_base') "
                         "and a 'target' that is one of their indices") from None
    p = np.asarray(hole["p_base_m"], dtype=float)
    a = np.asarray(hole["a_base"], dtype=float)
    if p.shape != (3,) or a.shape != (3,) or not np.isfinite(p).all() or np.linalg.norm(a) < 1e-9:
        raise InputError(f"holes.json: hole {target}: bad p_base_m or a_base")
    a = a / np.linalg.norm(a)
    if "T_base_hole" in hole:
        T = np.asarray(hole["T_base_hole"], dtype=float)
        if T.shape != (4, 4) or abs(T[:3, 2] @ a - 1.0) > 1e-6:
            raise InputError(f"holes.json: hole {target}: T_base_hole must be 4x4 with z = a_base")
        T = T.copy()
        T[:3, 3] = p
    else:
        T = frame_from_axis(p, a)
    T_fp = doc.get("T_flange_pegtip")
    return target, T, (np.asarray(T_fp, dtype=float) if T_fp is not None else None)


def load_target(localize_dir: Path, peg: PegConfig) -> Target:
    """The target of ``localize_dir/holes.json``; Σp the nominal peg tip unless it names one."""
    path = Path(localize_dir) / HOLES_FILE
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read the localized holes ({exc})") from None
    target, T_h, T_fp = parse_holes(doc)
    return Target(target, T_h, nominal_T_flange_pegtip(peg) if T_fp is None else T_fp)
