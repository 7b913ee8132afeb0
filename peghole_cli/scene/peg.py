"""The peg (paper Fig. 2): a steel cylinder with a 45° tip chamfer, rigidly held by the fingers."""

from __future__ import annotations

import numpy as np

from peghole_cli.config import PegConfig

N_SIDES = 64


def peg_vertices_pegtip(peg: PegConfig, n_sides: int = N_SIDES) -> np.ndarray:
    """Vertices of the peg's convex hull in Σp (tip face centre at the origin, axis along -z).

    The polygon's flat sides are at the nominal radius (vertices slightly outside) so that the
    collision peg is never thinner than the real one.
    """
    r = 0.5 * peg.diameter_m / np.cos(np.pi / n_sides)
    c = peg.chamfer_m / np.cos(np.pi / n_sides)
    ang = 2 * np.pi * (np.arange(n_sides) + 0.5) / n_sides
    ring = np.column_stack([np.cos(ang), np.sin(ang)])
    top = -(peg.length_m + peg.grasp_depth_m)
    rings = [(r - c, 0.0), (r, -peg.chamfer_m), (r, top)]
    return np.concatenate([np.column_stack([ring * rr, np.full(n_sides, z)]) for rr, z in rings])
