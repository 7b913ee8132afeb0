"""The camera views the arm visits: IK for each planned camera pose, the visiting order, and
the plans of the calibrate stage (views of the target) and the scan stage (views of the
workpiece, checked for coverage under the placement uncertainty before the robot moves).

The geometry of the views (where a camera should be, what it sees) is `vision.viewpoints`;
this module adds the robot.  Everything is planned on the NOMINAL world: no ground truth.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from peghole_cli.config import Config
from peghole_cli.control.ik import ik
from peghole_cli.control.model import PandaModel
from peghole_cli.errors import UserError
from peghole_cli.scene.target import make_target, placed_T_base_target
from peghole_cli.scene.tool import nominal_T_flange_camera, nominal_T_flange_pegtip
from peghole_cli.scene.workpiece import hole_positions, make_profile
from peghole_cli.scene.world import nominal_T_base_workpiece
from peghole_cli.vision import calibration as cal
from peghole_cli.vision.viewpoints import (
    PinholeView,
    calibration_viewpoints,
    displaced,
    footprint_overlap,
    look_at,
    scan_viewpoints,
)


@dataclass(frozen=True)
class ReachableViews:
    """IK solutions of a list of camera poses; ``index`` maps back to the input list."""

    index: list[int]
    q: list[np.ndarray]
    skipped: list[int]


def solve_views(model: PandaModel, T_base_cams: list[np.ndarray], T_flange_cam: np.ndarray,
                q_seed: np.ndarray, limit_margin_rad: float = 0.1) -> ReachableViews:
    """IK for each camera pose from the same seed (so solutions share one arm posture)."""
    idx, qs, skipped = [], [], []
    for i, T in enumerate(T_base_cams):
        sol = ik(model, T, q_seed, T_flange_cam, max_iterations=500,
                 limit_margin_rad=limit_margin_rad)
        if sol.converged:
            idx.append(i)
            qs.append(sol.q)
        else:
            skipped.append(i)
    return ReachableViews(idx, qs, skipped)


def order_greedy(q_start: np.ndarray, qs: list[np.ndarray],
                 weights: np.ndarray | None = None) -> list[int]:
    """Visit order: always the nearest remaining configuration (weighted max-norm, ~move time)."""
    w = np.ones(len(q_start)) if weights is None else np.asarray(weights, float)
    left = list(range(len(qs)))
    order, q = [], np.asarray(q_start, float)
    while left:
        j = min(left, key=lambda i: float(np.max(np.abs(qs[i] - q) * w)))
        order.append(j)
        left.remove(j)
        q = qs[j]
    return order


# ============================================================================ calibrate


def board_outline(target) -> np.ndarray:
    (x0, x1), (y0, y1) = target.x_range_m, target.y_range_m
    return np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])


def plan_calibration_views(config: Config, model: PandaModel, view: PinholeView,
                           q_start: np.ndarray):
    """Camera poses around the nominal target, their IK solutions and the visiting order."""
    sec = config.calibrate
    target = make_target(config.scene.target)
    T_base_board = placed_T_base_target(target)
    X = nominal_T_flange_camera(config.camera)
    x_hint = model.fk(q_start, X)[:3, 0]
    T_cams = calibration_viewpoints(T_base_board, board_outline(target), view, sec.n_views,
                                    sec.stand_off_m, sec.max_tilt_deg, x_hint,
                                    max_roll_deg=sec.max_roll_deg)
    # One seed for all views (the most frontal one's solution), so they share one arm posture.
    first = solve_views(model, T_cams[:1], X, q_start)
    seed = first.q[0] if first.q else q_start
    reach = solve_views(model, T_cams, X, seed)
    order = order_greedy(q_start, reach.q, 1.0 / model.dq_max_rad_s)
    return T_cams, reach, order


# ================================================================================= scan
#
# What a plan must do, for EVERY placement inside the declared uncertainty (nominal pose moved by
# up to ±uncertainty_xy_m in x and y and turned by up to ±uncertainty_yaw_deg):
#   - every point of the part's top surface is seen by both imagers of >= 1 view (reconstruct),
#   - every hole centre by both imagers of >= scan.min_hole_views views, each from within
#     scan.max_hole_incidence_deg of the hole axis (localize fuses >= 2 views; the detector
#     loses holes seen more obliquely than ~50°),
#   - contiguous views overlap by >= scan.min_overlap (the DIC merge chains view k to k + 1),
#   - every view has an IK solution inside the joint limits, with the links clear of the table,
#     the tool clear of the top of the part, and the joint-space moves between views clear too.
# Coverage is checked on the swept set: the CAD surface and hole centres moved to a grid of
# placements spanning the uncertainty box, merged on a voxel grid (`coverage_targets`).  The
# configured ring (scan.n_views, stand_off_m, tilt_deg, start_azimuth_deg) is tried first and
# kept when it covers; otherwise (scan.adapt) rings of more views, at larger stand-offs up to
# scan.max_stand_off_m, aimed at a circle around the centre instead of the centre, and the
# configured ring followed by such an outer ring, are tried in order of their number of views.


class ScanPlanError(UserError):
    """No acceptable scan plan for this configuration."""


@dataclass(frozen=True)
class Ring:
    """``n`` views; view k aims at the point ``aim_radius_m`` from the centre at azimuth
    phi_k = start + 360° k / n (about the vertical, from the base x axis) and sits
    ``stand_off_m`` from it, tilted by ``tilt_deg`` from the vertical towards phi_k (negative:
    back towards the centre).  ``aim_radius_m = 0`` is the paper's ring on the semi-sphere
    about the centre (`scan_viewpoints`)."""

    n: int
    stand_off_m: float
    tilt_deg: float
    start_azimuth_deg: float
    aim_radius_m: float = 0.0

    def viewpoints(self, centre: np.ndarray, x_axis: np.ndarray) -> list[np.ndarray]:
        if self.aim_radius_m == 0.0:
            return scan_viewpoints(centre, x_axis, self.n, self.stand_off_m, self.tilt_deg,
                                   self.start_azimuth_deg)
        t = np.deg2rad(self.tilt_deg)
        out = []
        for k in range(self.n):
            az = np.deg2rad(self.start_azimuth_deg) + 2.0 * np.pi * k / self.n
            u = np.array([np.cos(az), np.sin(az), 0.0])
            aim = centre + self.aim_radius_m * u
            d = np.sin(t) * u + np.array([0.0, 0.0, np.cos(t)])
            out.append(look_at(aim + self.stand_off_m * d, aim, x_axis))
        return out

    def describe(self) -> str:
        where = ("about the centre" if self.aim_radius_m == 0.0
                 else f"aimed {self.aim_radius_m * 1e3:.0f} mm around the centre")
        return (f"{self.n} views {where} at {self.stand_off_m:.2f} m, tilt {self.tilt_deg:g}°, "
                f"from azimuth {self.start_azimuth_deg:g}°")

    def as_dict(self) -> dict:
        return {"n": self.n, "stand_off_m": self.stand_off_m, "tilt_deg": self.tilt_deg,
                "start_azimuth_deg": self.start_azimuth_deg, "aim_radius_m": self.aim_radius_m}


@dataclass(frozen=True)
class ScanPlan:
    T_base_cams: list[np.ndarray]
    q: list[np.ndarray]
    aim_base_m: np.ndarray
    overlaps: list[float]
    worst_case_min_views: int
    """Least number of views (both imagers) in which any point of the swept surface (the
    nominal surface at every placement of the uncertainty grid) is seen."""
    hole_min_views: int = 0
    """Least number of views that see a hole centre (both imagers, within the incidence limit),
    over all holes and all placements of the uncertainty grid."""
    rings: tuple[Ring, ...] = ()
    adapted: bool = False
    """False: the configured ring; True: the planner searched for more or other views."""
    candidates: int = 0
    """Candidate plans whose coverage was evaluated."""
    planning_s: float = 0.0

    def summary(self) -> dict:
        return {"rings": [r.as_dict() for r in self.rings], "adapted": self.adapted,
                "n_views": len(self.q), "worst_case_min_views": self.worst_case_min_views,
                "hole_min_views": self.hole_min_views, "candidates": self.candidates,
                "planning_s": self.planning_s}


def nominal_surface_workpiece(config, n_s: int = 13, n_y: int = 5) -> np.ndarray:
    """(n_s * n_y, 3) points of the nominal part's top surface in its own frame (CAD, no truth)."""
    wcfg = config.scene.workpiece
    prof = make_profile(wcfg)
    s = np.linspace(0.0, prof.total_m, n_s)
    xz = prof.point(s)
    y = np.linspace(-wcfg.width_m / 2, wcfg.width_m / 2, n_y)
    X, Y = np.meshgrid(xz[:, 0], y)
    Z, _ = np.meshgrid(xz[:, 1], y)
    return np.column_stack([X.ravel(), Y.ravel(), Z.ravel()])


def placement_grid(dxy_m: float, dyaw_deg: float, step_xy_m: float = 0.02,
                   step_yaw_deg: float = 5.0, max_half_steps: int = 12) -> np.ndarray:
    """(K, 3) placements (dx [m], dy [m], dyaw [deg]) on a grid spanning the uncertainty box,
    its faces and corners included; at most ``max_half_steps`` steps each side of the nominal
    per axis (a box wider than that gets coarser steps, so the planner stays quick)."""
    n_xy = 1 + 2 * min(max_half_steps, int(np.ceil(dxy_m / step_xy_m))) if dxy_m > 0 else 1
    n_yaw = 1 + 2 * min(max_half_steps, int(np.ceil(dyaw_deg / step_yaw_deg))) if dyaw_deg > 0 \
        else 1
    xy = np.linspace(-dxy_m, dxy_m, n_xy)
    yaw = np.linspace(-dyaw_deg, dyaw_deg, n_yaw)
    X, Y, A = np.meshgrid(xy, xy, yaw, indexing="ij")
    return np.column_stack([X.ravel(), Y.ravel(), A.ravel()])


@dataclass(frozen=True)
class CoverageTargets:
    """What a scan plan must see, in the base frame, over the whole placement uncertainty.

    ``surface``: the swept top surface (one point per voxel); ``holes``/``hole_axes``: hole
    centres and axes at every placement of the grid; ``*_placement``: for each point, a
    placement (dx, dy, dyaw_deg) that puts the part there (to say what a plan misses);
    ``hole_id``: which hole (1-based, the workpiece model's numbering)."""

    surface: np.ndarray
    surface_placement: np.ndarray
    holes: np.ndarray
    hole_axes: np.ndarray
    hole_placement: np.ndarray
    hole_id: np.ndarray

    def every(self, k_surface: int, k_holes: int) -> CoverageTargets:
        """A subset (every k-th target): a plan that misses one of these misses the full set,
        so the search screens candidates on the subset and checks only survivors in full."""
        s, h = slice(None, None, k_surface), slice(None, None, k_holes)
        return CoverageTargets(self.surface[s], self.surface_placement[s], self.holes[h],
                               self.hole_axes[h], self.hole_placement[h], self.hole_id[h])


def _voxel_unique(p: np.ndarray, voxel_m: float) -> np.ndarray:
    keys = np.floor(p / voxel_m).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(first)


def coverage_targets(config, surface_step_m: float = 0.01, voxel_m: float = 0.006
                     ) -> CoverageTargets:
    """The CAD surface (every ``surface_step_m``, edges included) and hole frames moved to
    every placement of `placement_grid` (nominal world only: no truth)."""
    pl = config.scene.placement
    wcfg = config.scene.workpiece
    prof = make_profile(wcfg)
    T_nom = nominal_T_base_workpiece(pl, config.scene.table_height_m)
    n_s = 1 + int(np.ceil(prof.total_m / surface_step_m))
    n_y = 1 + int(np.ceil(wcfg.width_m / surface_step_m))
    s = np.linspace(0.0, prof.total_m, n_s)
    xz = prof.point(s)
    y = np.linspace(-wcfg.width_m / 2, wcfg.width_m / 2, n_y)
    p_w = np.column_stack([np.repeat(xz[:, 0], n_y), np.tile(y, n_s), np.repeat(xz[:, 1], n_y)])
    T_holes = [prof.T_workpiece_surface(sh, yh) for sh, yh in hole_positions(wcfg, prof)]
    # Coarser placement steps for the surface (its points are 10 mm apart anyway, and the
    # swept set's boundary comes from the box's faces), finer ones for the few hole centres.
    grid_s = placement_grid(pl.uncertainty_xy_m, pl.uncertainty_yaw_deg, 0.04, 7.5)
    grid_h = placement_grid(pl.uncertainty_xy_m, pl.uncertainty_yaw_deg, 0.01, 2.5)
    surf, surf_pl = [], []
    for dx, dy, da in grid_s:
        surf.append(cal.transform(displaced(T_nom, dx, dy, np.deg2rad(da)), p_w))
        surf_pl.append(np.tile((dx, dy, da), (len(p_w), 1)))
    surface, surface_pl = np.concatenate(surf), np.concatenate(surf_pl)
    keep = _voxel_unique(surface, voxel_m)
    holes, axes, hole_pl, ids = [], [], [], []
    for dx, dy, da in grid_h:
        T = displaced(T_nom, dx, dy, np.deg2rad(da))
        for j, T_wh in enumerate(T_holes):
            T_bh = T @ T_wh
            holes.append(T_bh[:3, 3])
            axes.append(T_bh[:3, 2])
            hole_pl.append((dx, dy, da))
            ids.append(j + 1)
    return CoverageTargets(surface[keep], surface_pl[keep], np.array(holes), np.array(axes),
                           np.array(hole_pl), np.array(ids))


@dataclass(frozen=True)
class Coverage:
    surface_views: np.ndarray
    """(N,) in how many views each surface target is seen (both imagers)."""
    hole_views: np.ndarray
    """(M,) in how many views each hole target is seen (both imagers, incidence limit)."""


def view_coverage(view: PinholeView, T_cam: np.ndarray, targets: CoverageTargets,
                  margin_px: float, max_incidence_deg: float) -> tuple[np.ndarray, np.ndarray]:
    """What one view sees of ``targets``: (surface bool (N,), holes bool (M,))."""
    surf = view.stereo_inside(T_cam, targets.surface, margin_px)
    to_cam = T_cam[:3, 3] - targets.holes
    cos_inc = np.einsum("ij,ij->i", to_cam, targets.hole_axes) / np.linalg.norm(to_cam, axis=1)
    holes = (view.stereo_inside(T_cam, targets.holes, margin_px)
             & (cos_inc >= np.cos(np.deg2rad(max_incidence_deg))))
    return surf, holes


def coverage(view: PinholeView, T_cams: list[np.ndarray], targets: CoverageTargets,
             margin_px: float, max_incidence_deg: float) -> Coverage:
    s = np.zeros(len(targets.surface), int)
    h = np.zeros(len(targets.holes), int)
    for T in T_cams:
        a, b = view_coverage(view, T, targets, margin_px, max_incidence_deg)
        s += a
        h += b
    return Coverage(s, h)


# ------------------------------------------------------------------------------ reach

SHOULDER_Z_M = 0.333
"""Height of the Panda's shoulder (joint 2 axis) above its base [m]."""
PANDA_REACH_M = 0.855
"""Franka's datasheet reach: the flange's farthest distance from the shoulder [m]."""
_ARM_FRAMES = ("panda_link3", "panda_link4", "panda_link5", "panda_link6", "panda_link7",
               "panda_link8", "panda_hand")
_TOOL_FRAMES = ("panda_leftfinger", "panda_rightfinger")


@dataclass(frozen=True)
class ViewReach:
    q: np.ndarray | None
    problem: str = ""
    """"" (reached), "reach", "joint limits" or "clearance"."""
    detail: str = ""


class Reacher:
    """IK of camera poses with the arm's clearance to the table and the part checked."""

    def __init__(self, config, model: PandaModel, T_flange_cam: np.ndarray):
        sec = config.scan
        self.model = model
        self.X = T_flange_cam
        self.T_flange_pegtip = nominal_T_flange_pegtip(config.scene.peg)
        self.table_z = float(config.scene.table_height_m)
        prof = make_profile(config.scene.workpiece)
        top = float(np.max(prof.point(np.linspace(0.0, prof.total_m, 50))[:, 1]))
        self.part_top_z = self.table_z + top
        self.link_clearance = sec.table_clearance_m
        self.tool_clearance = sec.tool_clearance_m
        names = [f.name for f in model.model.frames]
        self._arm_ids = [names.index(n) for n in _ARM_FRAMES if n in names]
        self._tool_ids = [names.index(n) for n in _TOOL_FRAMES if n in names]
        self._cache: dict[tuple, ViewReach] = {}

    def clearance_problem(self, q: np.ndarray) -> str:
        """Why ``q`` is too close to the table or the part, or ""."""
        m = self.model
        m.fk_flange(q)  # updates every frame of m.data
        arm_z = min(float(m.data.oMf[i].translation[2]) for i in self._arm_ids)
        T_f = m.data.oMf[m.flange_id].homogeneous
        tool = [float(m.data.oMf[i].translation[2]) for i in self._tool_ids]
        tool += [float((T_f @ self.T_flange_pegtip)[2, 3]), float((T_f @ self.X)[2, 3])]
        if arm_z < self.table_z + self.link_clearance:
            return (f"a link {arm_z - self.table_z:.3f} m above the table (scan.table_clearance_m "
                    f"{self.link_clearance} m)")
        if min(tool) < self.part_top_z + self.tool_clearance:
            return (f"the tool {min(tool) - self.part_top_z:.3f} m above the top of the part "
                    f"(scan.tool_clearance_m {self.tool_clearance} m)")
        return ""

    def solve(self, T_cam: np.ndarray, seeds: list[np.ndarray]) -> ViewReach:
        """IK from each seed in turn (cached: candidate plans share views)."""
        key = (T_cam.round(9).tobytes(), tuple(q.tobytes() for q in seeds))
        if key not in self._cache:
            self._cache[key] = self._solve(T_cam, seeds)
        return self._cache[key]

    def out_of_reach(self, T_cam: np.ndarray) -> str:
        """Why the flange cannot get to where ``T_cam`` needs it, or "" (no IK: decided from
        the shoulder distance, so a far-away part costs no IK per candidate view)."""
        p_flange = (T_cam @ cal.inv(self.X))[:3, 3]
        r = float(np.linalg.norm(p_flange - np.array([0.0, 0.0, SHOULDER_Z_M])))
        if r > PANDA_REACH_M:
            return f"the flange would be {r:.2f} m from the shoulder (the Panda reaches " \
                   f"{PANDA_REACH_M} m)"
        return ""

    def _solve(self, T_cam: np.ndarray, seeds: list[np.ndarray]) -> ViewReach:
        far = self.out_of_reach(T_cam)
        if far:
            return ViewReach(None, "reach", far)
        for seed in seeds:
            sol = ik(self.model, T_cam, seed, self.X, max_iterations=500, limit_margin_rad=0.1)
            if sol.converged:
                why = self.clearance_problem(sol.q)
                if why:
                    return ViewReach(None, "clearance", why)
                return ViewReach(sol.q)
        return ViewReach(None, "joint limits", "no IK solution inside the joint limits "
                                               "(0.1 rad margin)")

    def path_problem(self, q_a: np.ndarray, q_b: np.ndarray) -> str:
        """Clearance along the joint-space move from ``q_a`` to ``q_b`` (what `move_joints`
        follows), sampled."""
        for s in (0.25, 0.5, 0.75):
            why = self.clearance_problem((1.0 - s) * q_a + s * q_b)
            if why:
                return f"on the move between two views, {why}"
        return ""


@dataclass(frozen=True)
class _Reached:
    q: list[np.ndarray]
    travel: float
    problems: list[tuple[int, ViewReach]]


def _reach_all(reacher: Reacher, T_cams: list[np.ndarray], q_seed: np.ndarray,
               first_only: bool = False) -> _Reached:
    """IK of every view: from the seed (the views then share the seed's arm posture), else from
    the previous view's solution; then the moves between consecutive views.  ``first_only``:
    stop at the first view that fails (the search only needs to know that one does)."""
    qs: list[np.ndarray] = []
    problems: list[tuple[int, ViewReach]] = []
    for i, T in enumerate(T_cams):
        seeds = [q_seed] + ([qs[-1]] if qs else [])
        r = reacher.solve(T, seeds)
        if r.q is None:
            problems.append((i, r))
            if first_only:
                break
        else:
            qs.append(r.q)
    if not problems:
        for i in range(len(qs) - 1):
            why = reacher.path_problem(qs[i], qs[i + 1])
            if why:
                problems.append((i, ViewReach(None, "clearance", why)))
                break
    travel = max((float(np.max(np.abs(q - q_seed))) for q in qs), default=0.0)
    return _Reached(qs, travel, problems)


# ----------------------------------------------------------------------------- search


def _candidates(sec) -> list[tuple[Ring, ...]]:
    """Ring plans the planner tries after the configured ring, cheapest first: fewer views,
    then a stand-off nearer the configured one, then one ring before two, then aim points
    nearer the centre."""
    s0, t0, a0 = sec.stand_off_m, sec.tilt_deg, sec.start_azimuth_deg
    s_max = max(sec.max_stand_off_m, s0)
    stand_offs = [round(float(s), 4) for s in np.arange(s0, s_max + 1e-9, 0.05)]
    if stand_offs[-1] < s_max - 1e-9:
        stand_offs.append(round(float(s_max), 4))
    radii = (0.04, 0.08, 0.12, 0.16, 0.20)
    tilts = (t0, -t0) if t0 > 0 else (0.0,)
    n1 = sec.n_views
    out: list[tuple[tuple, tuple[Ring, ...]]] = []
    for si, s in enumerate(stand_offs):
        # One ring: scan.n_views is the least it has (the planner adds views, never drops them).
        for n in range(n1, sec.max_views + 1):
            starts = (a0, a0 + 180.0 / n)
            for ai, a in enumerate(starts):
                out.append(((n, si, 0, 0, 0, ai), (Ring(n, s, t0, a),)))
                for ri, rho in enumerate(radii):
                    for ti, t in enumerate(tilts):
                        out.append(((n, si, 0, ri + 1, ti, ai), (Ring(n, s, t, a, rho),)))
        # Two rings: the configured ring (at this stand-off) and an outer one of >= 3 views.
        for n in range(3, sec.max_views - n1 + 1):
            starts = (a0, a0 + 180.0 / n)
            for ai, a in enumerate(starts):
                for ri, rho in enumerate(radii):
                    for ti, t in enumerate(tilts):
                        rings = (Ring(n1, s, t0, a0), Ring(n, s, t, a, rho))
                        out.append(((n1 + n, si, 1, ri + 1, ti, ai), rings))
    out.sort(key=lambda c: c[0])
    configured = (Ring(sec.n_views, s0, t0, a0),)
    return [c for _, c in out if c != configured]


def _chain(ring_views: list[list[np.ndarray]], view: PinholeView, plane_z: float
           ) -> list[np.ndarray]:
    """The views of the rings in visiting order: ring after ring, each later ring entered at
    the view that overlaps most with the last view so far (the merge chains k to k + 1)."""
    out: list[np.ndarray] = []
    for T in ring_views:
        if out:
            k = int(np.argmax([footprint_overlap(view, out[-1], Tk, plane_z) for Tk in T]))
            T = T[k:] + T[:k]
        out += T
    return out


@dataclass
class _Best:
    """The candidate that came closest, for the refusal message."""

    score: tuple = (-1.0, -1.0)
    rings: tuple[Ring, ...] = ()
    T_cams: list = field(default_factory=list)


def _placement_span(pl_rows: np.ndarray) -> str:
    lo, hi = pl_rows.min(axis=0), pl_rows.max(axis=0)
    return (f"x {lo[0] * 1e3:+.0f}…{hi[0] * 1e3:+.0f} mm, y {lo[1] * 1e3:+.0f}…"
            f"{hi[1] * 1e3:+.0f} mm, yaw {lo[2]:+.0f}…{hi[2]:+.0f}°")


def _misses(cov: Coverage, targets: CoverageTargets, min_hole_views: int) -> str:
    """Which part of the uncertainty box a plan leaves uncovered."""
    parts = []
    bad_h = cov.hole_views < min_hole_views
    if bad_h.any():
        ids = sorted({int(i) for i in targets.hole_id[bad_h]})
        parts.append(f"holes {ids} seen in fewer than {min_hole_views} views for placements "
                     f"moved {_placement_span(targets.hole_placement[bad_h])} "
                     f"({bad_h.mean():.0%} of the hole positions)")
    bad_s = cov.surface_views < 1
    if bad_s.any():
        parts.append(f"{bad_s.mean():.1%} of the swept surface unseen (placements moved "
                     f"{_placement_span(targets.surface_placement[bad_s])})")
    return "; ".join(parts)


def plan_scan(config, model: PandaModel, view: PinholeView, T_flange_cam: np.ndarray,
              q_seed: np.ndarray) -> ScanPlan:
    """Viewpoints, their IK solutions and the coverage figures; raises `ScanPlanError`.

    The configured ring first; when it does not cover the placement uncertainty (or is not
    reachable) and ``scan.adapt`` is on, the candidate plans of `_candidates` in order; the
    first that covers and is reachable is the plan.  Refuses with one message that says which
    part of the uncertainty no reachable plan covers and what limited it."""
    t0 = time.perf_counter()
    sec = config.scan
    pl = config.scene.placement
    T_nom = nominal_T_base_workpiece(pl, config.scene.table_height_m)
    p_w = nominal_surface_workpiece(config)
    lo, hi = p_w.min(axis=0), p_w.max(axis=0)
    aim = cal.transform(T_nom, (0.5 * (lo + hi))[None])[0]
    plane_z = float(aim[2])
    targets = coverage_targets(config)
    screen = targets.every(3, 3)
    reacher = Reacher(config, model, T_flange_cam)
    q_seed = np.asarray(q_seed, float)
    configured = (Ring(sec.n_views, sec.stand_off_m, sec.tilt_deg, sec.start_azimuth_deg),)
    plans = [configured] + (_candidates(sec) if sec.adapt else [])
    best = _Best()
    blocked: list[tuple[tuple[Ring, ...], list[tuple[int, ViewReach]], list]] = []
    short_overlap: tuple[tuple[Ring, ...], float] | None = None
    cache: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}

    def sees_all(T_cams: list[np.ndarray], tg: CoverageTargets, memo: bool) -> Coverage:
        surf = np.zeros(len(tg.surface), int)
        hole = np.zeros(len(tg.holes), int)
        for T in T_cams:
            key = T.round(9).tobytes()
            if memo and key in cache:
                a, b = cache[key]
            else:
                a, b = view_coverage(view, T, tg, sec.image_margin_px, sec.max_hole_incidence_deg)
                if memo:
                    cache[key] = (a, b)
            surf += a
            hole += b
        return Coverage(surf, hole)

    def covers(cov: Coverage) -> bool:
        return bool((cov.hole_views >= sec.min_hole_views).all() and (cov.surface_views >= 1).all())

    n_eval = 0
    for rings in plans:
        chosen = None
        # The image's long side goes along the part's long side; of the two senses, the one the
        # arm reaches with the least joint travel from the seed.
        for sign in (1.0, -1.0):
            x_axis = sign * T_nom[:3, 0]
            ring_views = [r.viewpoints(aim, x_axis) for r in rings]
            far = any(reacher.out_of_reach(T) for Ts in ring_views for T in Ts)
            if far and blocked:
                continue  # one covering plan out of reach is all the refusal names
            n_eval += 1
            T_cams = _chain(ring_views, view, plane_z)
            cov = sees_all(T_cams, screen, memo=True)
            score = (float(np.mean(cov.hole_views >= sec.min_hole_views)),
                     float(np.mean(cov.surface_views >= 1)))
            if score > best.score:
                best = _Best(score, rings, T_cams)
            if not covers(cov) or not covers(sees_all(T_cams, targets, memo=False)):
                continue
            if far:
                blocked.append((rings, _reach_all(reacher, T_cams, q_seed).problems, T_cams))
                continue
            overlaps = [footprint_overlap(view, T_cams[i], T_cams[i + 1], plane_z)
                        for i in range(len(T_cams) - 1)]
            if overlaps and min(overlaps) < sec.min_overlap:
                if short_overlap is None:
                    short_overlap = (rings, min(overlaps))
                continue
            reach = _reach_all(reacher, T_cams, q_seed, first_only=True)
            if reach.problems:
                if not blocked:
                    blocked.append((rings, _reach_all(reacher, T_cams, q_seed).problems, T_cams))
                continue
            if chosen is None or reach.travel < chosen[0] - 1e-9:
                chosen = (reach.travel, T_cams, reach.q, overlaps)
        if chosen is not None:
            _, T_cams, qs, overlaps = chosen
            cov = sees_all(T_cams, targets, memo=False)
            return ScanPlan(T_cams, qs, aim, overlaps, int(cov.surface_views.min()),
                            int(cov.hole_views.min()), rings, rings != configured, n_eval,
                            time.perf_counter() - t0)
    raise ScanPlanError(_refusal(config, view, best, blocked, short_overlap, targets))


def _refusal(config, view: PinholeView, best: _Best, blocked, short_overlap,
             targets: CoverageTargets) -> str:
    sec = config.scan
    pl = config.scene.placement
    box = (f"the placement uncertainty (±{pl.uncertainty_xy_m * 1e3:.0f} mm, "
           f"±{pl.uncertainty_yaw_deg:g}° about {list(pl.nominal_xyz_m)[:2]} m)")
    how = (f"scan.n_views {sec.n_views} at scan.stand_off_m {sec.stand_off_m}" if not sec.adapt
           else f"up to scan.max_views {sec.max_views} views at stand-offs up to "
                f"scan.max_stand_off_m {max(sec.max_stand_off_m, sec.stand_off_m)} m")
    if blocked:
        # Plans that see everything exist; say what keeps the first of them off the arm.
        rings, problems, T_cams = blocked[0]
        kinds = sorted({p.problem for _, p in problems})
        i, first = problems[0]
        ok = [T for j, T in enumerate(T_cams) if j not in {k for k, _ in problems}]
        lost = ""
        if ok:
            lost = _misses(coverage(view, ok, targets, sec.image_margin_px,
                                    sec.max_hole_incidence_deg), targets, sec.min_hole_views)
            lost = f"; without them {lost or 'the views no longer overlap'}"
        return (f"scan: no reachable plan covers {box}: the plans that would see it all (the "
                f"first: {' + '.join(r.describe() for r in rings)}) are limited by "
                f"{' and '.join(kinds)} ({len(problems)} of {len(T_cams)} views; view {i}: "
                f"{first.detail}){lost}. Reduce the uncertainty or move "
                f"scene.placement.nominal_xyz_m where the arm reaches over it")
    if short_overlap is not None:
        rings, ov = short_overlap
        return (f"scan: no plan covers {box} with contiguous views overlapping by "
                f"scan.min_overlap {sec.min_overlap:.0%} (the first that sees it all, "
                f"{' + '.join(r.describe() for r in rings)}, overlaps by only {ov:.0%}); "
                f"lower scan.min_overlap or raise scan.max_views")
    cov = coverage(view, best.T_cams, targets, sec.image_margin_px, sec.max_hole_incidence_deg)
    return (f"scan: no plan of {how} covers {box} — the camera's field of view is the limit: "
            f"the best ({' + '.join(r.describe() for r in best.rings)}) leaves "
            f"{_misses(cov, targets, sec.min_hole_views)}. Raise scan.max_views or "
            f"scan.max_stand_off_m, or reduce the uncertainty")
