"""The camera views the arm visits: IK for each planned camera pose, the visiting order, and
the plans of the calibrate stage (views of the target) and the scan stage (views of the
workpiece, checked for coverage under the placement uncertainty before the robot moves).

The geometry of the views (where a camera should be, what it sees) is `vision.viewpoints`;
this module adds the robot.  Everything is planned on the NOMINAL world: no ground truth.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole_cli.config import Config
from peghole_cli.control.ik import ik
from peghole_cli.control.model import PandaModel
from peghole_cli.errors import UserError
from peghole_cli.scene.target import make_target, placed_T_base_target
from peghole_cli.scene.tool import nominal_T_flange_camera
from peghole_cli.scene.workpiece import make_profile
from peghole_cli.scene.world import nominal_T_base_workpiece
from peghole_cli.vision import calibration as cal
from peghole_cli.vision.viewpoints import (
    PinholeView,
    calibration_viewpoints,
    displaced,
    footprint_overlap,
    placement_extremes,
    scan_viewpoints,
    visibility,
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


class ScanPlanError(UserError):
    """No acceptable scan plan for this configuration."""


@dataclass(frozen=True)
class ScanPlan:
    T_base_cams: list[np.ndarray]
    q: list[np.ndarray]
    aim_base_m: np.ndarray
    overlaps: list[float]
    worst_case_min_views: int
    """Least number of views (both imagers) in which any nominal surface point is seen, over all
    corners of the placement uncertainty."""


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


def worst_case_points(config) -> np.ndarray:
    """The nominal surface at every corner of the placement uncertainty, base frame."""
    pl = config.scene.placement
    T_nom = nominal_T_base_workpiece(pl, config.scene.table_height_m)
    p_w = nominal_surface_workpiece(config)
    pts = []
    for dx, dy, da in placement_extremes(pl.uncertainty_xy_m, pl.uncertainty_xy_m,
                                         np.deg2rad(pl.uncertainty_yaw_deg)):
        pts.append(cal.transform(displaced(T_nom, dx, dy, da), p_w))
    return np.concatenate(pts)


def plan_scan(config, model: PandaModel, view: PinholeView, T_flange_cam: np.ndarray,
              q_seed: np.ndarray) -> ScanPlan:
    """Viewpoints, their IK solutions and the coverage figures; raises `ScanPlanError`."""
    sec = config.scan
    pl = config.scene.placement
    T_nom = nominal_T_base_workpiece(pl, config.scene.table_height_m)
    p_w = nominal_surface_workpiece(config)
    lo, hi = p_w.min(axis=0), p_w.max(axis=0)
    aim = cal.transform(T_nom, (0.5 * (lo + hi))[None])[0]
    best = None
    # The image's long side goes along the part's long side; of the two senses, the one the
    # arm reaches with the least joint travel from the seed.
    for sign in (1.0, -1.0):
        T_cams = scan_viewpoints(aim, sign * T_nom[:3, 0], sec.n_views, sec.stand_off_m,
                                 sec.tilt_deg, sec.start_azimuth_deg)
        reach = solve_views(model, T_cams, T_flange_cam, q_seed)
        if reach.skipped:
            continue
        travel = max(float(np.max(np.abs(q - q_seed))) for q in reach.q)
        if best is None or travel < best[0] - 1e-9:
            best = (travel, T_cams, reach.q)
    if best is None:
        raise ScanPlanError(
            f"scan: no viewpoint set at stand-off {sec.stand_off_m} m, tilt {sec.tilt_deg}° over "
            f"the nominal workpiece at {list(pl.nominal_xyz_m)} is reachable; change "
            f"scan.stand_off_m / scan.tilt_deg or scene.placement.nominal_xyz_m")
    _, T_cams, qs = best
    vis = visibility(view, T_cams, worst_case_points(config), sec.image_margin_px)
    seen = vis.sum(axis=0)
    overlaps = [footprint_overlap(view, T_cams[i], T_cams[i + 1], float(aim[2]))
                for i in range(len(T_cams) - 1)]
    if seen.min() < 1:
        raise ScanPlanError(
            f"scan: the plan misses part of the workpiece for some placements inside the "
            f"uncertainty ({int((seen < 1).sum())} of {seen.size} worst-case surface points "
            f"unseen with a {sec.image_margin_px} px image margin); raise scan.stand_off_m or "
            f"scan.n_views")
    if overlaps and min(overlaps) < sec.min_overlap:
        raise ScanPlanError(
            f"scan: contiguous views overlap by only {min(overlaps):.0%} (< scan.min_overlap "
            f"{sec.min_overlap:.0%}); lower scan.tilt_deg or raise scan.n_views")
    return ScanPlan(T_cams, qs, aim, overlaps, int(seen.min()))
