"""Hole identity: each localized hole gets the number of its hole on the workpiece's own model.

The model is design data (``scene.workpiece``: the sheet profile and its hole spots, numbered
0..n-1 in the workpiece frame W, `scene.workpiece.hole_positions`); the placement of W in the
base frame is unknown (nominal ± ``scene.placement`` uncertainty).  The localized pattern (centres
and axes) is registered to the model by a rigid transform:

1. hypotheses: every pair of localized holes matched to every pair of model holes whose centre
   distances agree within ``PAIR_TOLERANCE_M``, each solved by Kabsch on the two centres and two
   points along their axes (so the axes, which differ between the flat part, the bend and the
   tilted part, take part), plus the nominal placement itself;
2. each hypothesis scored by how many localized holes then lie within ``MATCH_TOLERANCE_M`` of a
   model hole with their axes within ``MATCH_AXIS_DEG`` (one-to-one), then by the distance of
   its placement from the nominal one (which breaks the tie of a symmetric pattern);
3. the best one refitted on its matches.

A missing hole only removes a match; a false detection stays without an id (``None``).  With a
single localized hole only the nominal placement can number it: the nearest model hole with an
agreeing axis.  Ground truth takes no part.
"""

from __future__ import annotations

from dataclasses import dataclass
from itertools import permutations

import numpy as np

from peghole_cli.config import SceneConfig
from peghole_cli.scene.workpiece import hole_positions, make_profile
from peghole_cli.scene.world import nominal_T_base_workpiece

PAIR_TOLERANCE_M = 0.004
"""Two localized holes may be two model holes if their distances agree within this (the
localisation is good to a fraction of a millimetre; the holes are centimetres apart)."""
MATCH_TOLERANCE_M = 0.005
"""A localized hole within this of a registered model hole is that hole."""
MATCH_AXIS_DEG = 12.0
"""... and its axis within this of the model hole's (flat and tilted parts differ by more)."""
AXIS_LEVER_M = 0.02
"""Points this far along the axes join the centres in the Kabsch fit (axis weight)."""
NOMINAL_MATCH_M = 0.12
"""Under the nominal placement (single-hole case) a model hole must be within this (the
placement uncertainty, ±40 mm and ±15° at about 0.1 m, leaves a true hole up to ~70 mm off)."""


@dataclass(frozen=True)
class HoleModel:
    """The workpiece's holes in its own frame W and the nominal placement of W."""

    p_W: np.ndarray  # (n, 3) hole centres on the top surface
    a_W: np.ndarray  # (n, 3) outward axes
    T_base_W_nominal: np.ndarray

    @classmethod
    def from_scene(cls, scene: SceneConfig) -> HoleModel:
        wc = scene.workpiece
        prof = make_profile(wc)
        T = np.array([prof.T_workpiece_surface(float(s), float(y))
                      for s, y in hole_positions(wc, prof)])
        return cls(T[:, :3, 3], T[:, :3, 2],
                   nominal_T_base_workpiece(scene.placement, scene.table_height_m))


@dataclass(frozen=True)
class Registration:
    """``ids[i]``: model number of localized hole i (None: no model hole there);
    ``T_base_W``: the fitted placement; ``rms_m``: centre residual of the matched holes."""

    ids: list[int | None]
    T_base_W: np.ndarray
    rms_m: float
    n_matched: int


def kabsch(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The rigid 4x4 T minimising sum |T src - dst|^2 (proper rotation)."""
    cs, cd = src.mean(0), dst.mean(0)
    U, _, Vt = np.linalg.svd((src - cs).T @ (dst - cd))
    D = np.diag([1.0, 1.0, float(np.sign(np.linalg.det(Vt.T @ U.T))) or 1.0])
    R = Vt.T @ D @ U.T
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, cd - R @ cs
    return T


def _with_axes(p: np.ndarray, a: np.ndarray) -> np.ndarray:
    return np.vstack([p, p + AXIS_LEVER_M * a])


def _match(T: np.ndarray, model: HoleModel, p: np.ndarray, a: np.ndarray, tol_m: float
           ) -> tuple[list[int | None], float]:
    """One-to-one nearest assignment under placement T; (ids, sum of matched distances)."""
    q = model.p_W @ T[:3, :3].T + T[:3, 3]
    b = model.a_W @ T[:3, :3].T
    cos_min = np.cos(np.deg2rad(MATCH_AXIS_DEG))
    cand = sorted((float(np.linalg.norm(p[i] - q[m])), i, m) for i in range(len(p))
                  for m in range(len(q)) if float(a[i] @ b[m]) >= cos_min)
    ids: list[int | None] = [None] * len(p)
    used: set[int] = set()
    total = 0.0
    for d, i, m in cand:
        if d <= tol_m and ids[i] is None and m not in used:
            ids[i], total = m, total + d
            used.add(m)
    return ids, total


def _placement_offset(T: np.ndarray, T_nom: np.ndarray) -> float:
    """How far a placement is from the nominal one: metres + metres per 0.1 m lever of rotation."""
    dT = np.linalg.solve(T_nom, T)
    ang = np.arccos(np.clip((np.trace(dT[:3, :3]) - 1.0) / 2.0, -1.0, 1.0))
    return float(np.linalg.norm(dT[:3, 3]) + 0.1 * ang)


def register(model: HoleModel, p_base: np.ndarray, a_base: np.ndarray) -> Registration:
    """Number the localized holes (``p_base`` (k, 3) centres, ``a_base`` (k, 3) unit axes)."""
    p = np.asarray(p_base, float).reshape(-1, 3)
    a = np.asarray(a_base, float).reshape(-1, 3)
    T_nom = model.T_base_W_nominal
    if len(p) == 0:
        return Registration([], T_nom, float("nan"), 0)
    hyps = [(T_nom, NOMINAL_MATCH_M, 1)]
    d_loc = np.linalg.norm(p[:, None] - p[None], axis=2)
    d_mod = np.linalg.norm(model.p_W[:, None] - model.p_W[None], axis=2)
    for i, j in permutations(range(len(p)), 2):
        if i > j:
            continue
        for m, n in permutations(range(len(model.p_W)), 2):
            if abs(d_loc[i, j] - d_mod[m, n]) <= PAIR_TOLERANCE_M:
                src = _with_axes(model.p_W[[m, n]], model.a_W[[m, n]])
                hyps.append((kabsch(src, _with_axes(p[[i, j]], a[[i, j]])), MATCH_TOLERANCE_M, 0))
    best = None
    for T, tol, nominal in hyps:  # the nominal placement's loose matching only as a last resort
        ids, dist = _match(T, model, p, a, tol)
        n_ok = sum(i is not None for i in ids)
        key = (-n_ok, nominal, round(_placement_offset(T, T_nom), 3), dist)
        if best is None or key < best[0]:
            best = (key, T, ids)
    assert best is not None
    _, T, ids = best
    matched = [(i, m) for i, m in enumerate(ids) if m is not None]
    if len(matched) >= 2:  # refit on every match, then number again with the refined placement
        li, mi = [i for i, _ in matched], [m for _, m in matched]
        T_fit = kabsch(_with_axes(model.p_W[mi], model.a_W[mi]), _with_axes(p[li], a[li]))
        ids_fit, _ = _match(T_fit, model, p, a, MATCH_TOLERANCE_M)
        if sum(i is not None for i in ids_fit) >= len(matched):
            T, ids = T_fit, ids_fit
            matched = [(i, m) for i, m in enumerate(ids) if m is not None]
    q = model.p_W @ T[:3, :3].T + T[:3, 3]
    res = [float(np.linalg.norm(p[i] - q[m])) for i, m in matched]
    rms = float(np.sqrt(np.mean(np.square(res)))) if res else float("nan")
    return Registration(ids, T, rms, len(matched))
