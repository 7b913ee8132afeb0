"""Stage localize (paper §III-B and eqs. 4-5): hole centres and axes in the robot base frame.

Reads the calibration, the scan views, their detections and the reconstruction; the algorithm
is `peghole_cli.vision.holes.localize_holes` (centroid rays cut with the fitted surface, fused
with a model-based multi-view rim fit).

Artefact ``holes.json``::

    {"target": i, "target_hole": i, "target_id": id, "frame": "base",
     "T_base_camera0": 4x4, "holes": [{"id" (the hole's number on the workpiece model, or
     null; `vision.hole_ids`), "index", "p_base_m", "sigma_lateral_mm" (1-sigma of the centre
     across the axis), "a_base", "T_base_hole" (4x4, row-major, z = a_h), "uncertainty_mm",
     "axis_uncertainty_deg", "n_views", "tilt_deg",
     "p_cam0_m", "a_cam0", "p_base_m_triangulated", "p_base_m_rays", "p_base_m_rim" (null
     without a rim fit), "rays_scatter_mm" (rms of the views' ray points across the axis),
     "rim_fit": null or
     {"rms_px", "sigma_mm", "n_edges", "n_profiles", "n_images", "moved_mm"},
     "observations": [...]}, ...]}
"""

from __future__ import annotations

import time
from pathlib import Path

import cv2

from peghole_cli.artefacts import (
    HOLES_FILE,
    ScanView,
    detections_of,
    load_detections,
    load_reconstruction,
    load_rig,
    load_views,
    read_gray,
)
from peghole_cli.errors import UserError
from peghole_cli.stages.context import StageContext
from peghole_cli.vision.hole_ids import HoleModel
from peghole_cli.vision.hole_metrics import ground_truth_metrics
from peghole_cli.vision.holes import localize_holes
from peghole_cli.viz.plots_vision import numbered_overlay

VERSION = "5"


def run(ctx: StageContext) -> dict:
    t_start = time.perf_counter()
    scan_dir = ctx.input_dir("scan")
    rig, X = load_rig(ctx.input_dir("calibrate"))
    views = load_views(scan_dir)
    dets = load_detections(ctx.input_dir("detect"), scan_dir)
    rec = load_reconstruction(ctx.input_dir("reconstruct"))
    per_view = [(detections_of(dets, v.left), detections_of(dets, v.right)) for v in views]
    found = localize_holes(rig, X, views, per_view, rec, ctx.config.localize, ctx.log,
                           HoleModel.from_scene(ctx.config.scene))
    ctx.write_json(HOLES_FILE, found.document())
    write_overlays(ctx.out_dir / "overlays", views, found.records)
    metrics = {**found.metrics(), "time_total_s": time.perf_counter() - t_start}
    try:
        gt = ctx.ground_truth()
    except UserError:  # run from artefacts alone: no backend, no ground truth
        gt = None
    if gt is not None:
        metrics.update(ground_truth_metrics(gt, found.records, views[0].T_base_flange))
    return metrics


def write_overlays(out: Path, views: list[ScanView], records: list[dict]) -> None:
    """``overlays/view_KK_<side>.png``: every image a hole was seen in, the holes numbered by
    their model ids (the numbers ``localize.target_hole`` takes)."""
    out.mkdir(exist_ok=True)
    marks: dict[tuple[int, str], list] = {}
    for r in records:
        for o in r["observations"]:
            marks.setdefault((o["view"], o["side"]), []).append((r["id"], o["centroid_xy"]))
    for (k, side), m in sorted(marks.items()):
        gray = read_gray(views[k].left if side == "left" else views[k].right)
        cv2.imwrite(str(out / f"view_{k:02d}_{side}.png"), numbered_overlay(gray, m))
