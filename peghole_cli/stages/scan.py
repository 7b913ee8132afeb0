"""Stage scan (paper §III): stereo pairs from viewpoints on a semi-sphere over the workpiece.

The viewpoints are planned around the NOMINAL workpiece pose (``scene.placement`` on the table)
with the CALIBRATED camera mount of the calibrate stage, and checked before the robot moves
(`planning.views.plan_scan`): for every placement inside the declared uncertainty, every point of
the part's top surface seen by both imagers of at least one view and every hole centre by
``scan.min_hole_views`` views, contiguous views overlapping by ``scan.min_overlap``, each view
reachable with the arm clear of the table and the part.  The configured ring is kept when it
passes; otherwise the planner searches more views, larger stand-offs and off-centre or second
rings, and refuses (exit 2, one line naming what limits it) when no reachable plan passes.

Artefacts: ``view_NN_left.png`` / ``view_NN_right.png``, ``views.json`` (per view: files, q,
``T_base_flange`` = O_T_EE, the camera pose it implies, the planned one, capture time; the first
view's flange pose is ``A_p*`` of eq. (4)) and ``plan.json`` (with ``planner``: the rings and
figures of a searched plan, only when the configured ring did not pass).
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from peghole_cli.artefacts import load_rig
from peghole_cli.control.model import PandaModel
from peghole_cli.planning.capture import capture_at
from peghole_cli.planning.views import plan_scan
from peghole_cli.stages.context import StageContext
from peghole_cli.vision import calibration as cal
from peghole_cli.vision.viewpoints import PinholeView, visibility

VERSION = "3"


def run(ctx: StageContext) -> dict:
    cfg = ctx.config
    sec = cfg.scan
    t_start = time.perf_counter()
    rig, X = load_rig(ctx.input_dir("calibrate"))
    w, h = rig.size
    view = PinholeView(rig.K_left, int(w), int(h), cal.inv(rig.T_right_left))
    model = PandaModel.from_config(cfg)
    backend = ctx.backend
    robot, camera = backend.robot, backend.camera
    q_start = robot.read_once().q
    plan = plan_scan(cfg, model, view, X, np.asarray(cfg.robot.q_home_rad))
    plan_json = {
        "aim_base_m": plan.aim_base_m, "T_flange_camera": X,
        "contiguous_overlap": plan.overlaps, "worst_case_min_views": plan.worst_case_min_views,
        "views": [{"T_base_camera": T, "T_base_flange": T @ cal.inv(X), "q": q}
                  for T, q in zip(plan.T_base_cams, plan.q, strict=False)],
        "q_start": q_start,
    }
    if plan.adapted:
        # Only a searched plan says how it was found, so a configured ring's plan.json (the
        # default run's, the committed recordings') stays what it was.
        plan_json["planner"] = {k: v for k, v in plan.summary().items() if k != "planning_s"}
    ctx.write_json("plan.json", plan_json)

    views = []
    for i in ctx.progress(range(len(plan.q)), "views"):
        state, frame = capture_at(robot, camera, plan.q[i], speed_scale=sec.speed_scale,
                                  settle_s=sec.settle_s)
        names = (f"view_{i:02d}_left.png", f"view_{i:02d}_right.png")
        for name, img in zip(names, (frame.left, frame.right), strict=False):
            if not cv2.imwrite(str(ctx.out_dir / name), img):
                raise OSError(f"cannot write {ctx.out_dir / name}")
        views.append({"index": i, "left": names[0], "right": names[1], "q": state.q,
                      "T_base_flange": state.O_T_EE, "T_base_camera": state.O_T_EE @ X,
                      "T_base_camera_planned": plan.T_base_cams[i],
                      "capture_time_ns": int(frame.time_ns)})
    ctx.write_json("views.json", {"T_flange_camera": X, "A_p_star": views[0]["T_base_flange"],
                                  "views": views})

    metrics = {"n_views": len(views), "worst_case_min_views": plan.worst_case_min_views,
               "plan_hole_min_views": plan.hole_min_views, "plan_adapted": plan.adapted,
               "plan_candidates": plan.candidates, "plan_s": plan.planning_s,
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
