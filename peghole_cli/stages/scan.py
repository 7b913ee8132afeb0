"""Stage scan (paper §III): stereo pairs from viewpoints on a semi-sphere over the workpiece.

The viewpoints are planned around the NOMINAL workpiece pose (``scene.placement`` on the table)
with the CALIBRATED camera mount of the calibrate stage, and checked before the robot moves:
every point of the nominal part, moved to any corner of the placement uncertainty, must be seen
by both imagers of at least one view, and contiguous views must overlap by ``scan.min_overlap``.

Artefacts: ``view_NN_left.png`` / ``view_NN_right.png``, ``views.json`` (per view: files, q,
``T_base_flange`` = O_T_EE, the camera pose it implies, the planned one, capture time; the first
view's flange pose is ``A_p*`` of eq. (4)) and ``plan.json``.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

from peghole_cli.control.model import PandaModel
from peghole_cli.control.motion import move_joints
from peghole_cli.errors import UserError
from peghole_cli.scene.workpiece import make_profile
from peghole_cli.scene.world import nominal_T_base_workpiece
from peghole_cli.stages.calibrate import hold
from peghole_cli.vision import calibration as cal
from peghole_cli.vision.viewpoints import (
    PinholeView,
    displaced,
    footprint_overlap,
    placement_extremes,
    scan_viewpoints,
    solve_views,
    visibility,
)

VERSION = "2"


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


def run(ctx) -> dict:
    cfg, sec = ctx.config, ctx.section
    t_start = time.perf_counter()
    calib = cal.load_calibration(ctx.read_json("calibrate", "calibration.json"))
    X = calib["T_flange_camera"]
    w, h = calib["image_size"]
    view = PinholeView(calib["K_left"], int(w), int(h), cal.inv(calib["T_right_left"]))
    model = PandaModel.from_config(cfg)
    backend = ctx.backend
    robot, camera = backend.robot, backend.camera
    q_start = robot.read_once().q
    plan = plan_scan(cfg, model, view, X, np.asarray(cfg.robot.q_home_rad))
    ctx.write_json("plan.json", {
        "aim_base_m": plan.aim_base_m, "T_flange_camera": X,
        "contiguous_overlap": plan.overlaps, "worst_case_min_views": plan.worst_case_min_views,
        "views": [{"T_base_camera": T, "T_base_flange": T @ cal.inv(X), "q": q}
                  for T, q in zip(plan.T_base_cams, plan.q)],
        "q_start": q_start,
    })

    views = []
    for i in ctx.progress(range(len(plan.q)), "views"):
        move_joints(robot, plan.q[i], speed_scale=sec.speed_scale)
        hold(robot, sec.settle_s)
        state = robot.read_once()
        frame = camera.capture()
        names = (f"view_{i:02d}_left.png", f"view_{i:02d}_right.png")
        for name, img in zip(names, (frame.left, frame.right)):
            if not cv2.imwrite(str(ctx.out_dir / name), img):
                raise OSError(f"cannot write {ctx.out_dir / name}")
        views.append({"index": i, "left": names[0], "right": names[1], "q": state.q,
                      "T_base_flange": state.O_T_EE, "T_base_camera": state.O_T_EE @ X,
                      "T_base_camera_planned": plan.T_base_cams[i],
                      "capture_time_ns": int(frame.time_ns)})
    ctx.write_json("views.json", {"T_flange_camera": X, "A_p_star": views[0]["T_base_flange"],
                                  "views": views})

    metrics = {"n_views": len(views), "worst_case_min_views": plan.worst_case_min_views,
               "contiguous_overlap_min": min(plan.overlaps) if plan.overlaps else 1.0,
               "time_total_s": time.perf_counter() - t_start}
    gt = ctx.ground_truth()
    if gt is not None:
        metrics.update(ground_truth_metrics(gt, view, views, sec.image_margin_px))
    return metrics


def ground_truth_metrics(gt, view: PinholeView, views: list[dict], margin_px: float) -> dict:
    """In how many captured views each true hole centre lies inside both images (metrics only)."""
    p_holes = np.array([hole.T_base_hole[:3, 3] for hole in gt.holes])
    T_cams = [np.asarray(v["T_base_flange"]) @ gt.T_flange_camera for v in views]
    counts = visibility(view, T_cams, p_holes, margin_px).sum(axis=0)
    return {"hole_views": [int(c) for c in counts], "hole_views_min": int(counts.min())}
