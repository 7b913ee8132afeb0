"""Stage localize (paper §III-B and eqs. 4-5): hole centres and axes in the robot base frame.

Reads the calibration, the scan views, their detections and the reconstruction; the algorithm
is `peghole_cli.vision.holes.localize_holes` (centroid rays cut with the fitted surface, fused
with a model-based multi-view rim fit).

Artefact ``holes.json``::

    {"target": i, "target_hole": i, "frame": "base",
     "T_base_camera0": 4x4, "holes": [{"index", "p_base_m", "a_base", "T_base_hole" (4x4,
     row-major, z = a_h), "uncertainty_mm", "axis_uncertainty_deg", "n_views", "tilt_deg",
     "p_cam0_m", "a_cam0", "p_base_m_triangulated", "p_base_m_rays", "p_base_m_rim" (null
     without a rim fit), "rim_fit": null or
     {"rms_px", "sigma_mm", "n_edges", "n_profiles", "n_images", "moved_mm"},
     "observations": [...]}, ...]}
"""

from __future__ import annotations

import time

from peghole_cli.artefacts import (
    HOLES_FILE,
    detections_of,
    load_detections,
    load_reconstruction,
    load_rig,
    load_views,
)
from peghole_cli.errors import UserError
from peghole_cli.stages.context import StageContext
from peghole_cli.vision.hole_metrics import ground_truth_metrics
from peghole_cli.vision.holes import localize_holes

VERSION = "3"


def run(ctx: StageContext) -> dict:
    t_start = time.perf_counter()
    scan_dir = ctx.input_dir("scan")
    rig, X = load_rig(ctx.input_dir("calibrate"))
    views = load_views(scan_dir)
    dets = load_detections(ctx.input_dir("detect"), scan_dir)
    rec = load_reconstruction(ctx.input_dir("reconstruct"))
    per_view = [(detections_of(dets, v.left), detections_of(dets, v.right)) for v in views]
    found = localize_holes(rig, X, views, per_view, rec, ctx.config.localize, ctx.log)
    ctx.write_json(HOLES_FILE, found.document())
    metrics = {**found.metrics(), "time_total_s": time.perf_counter() - t_start}
    try:
        gt = ctx.ground_truth()
    except UserError:  # run from artefacts alone: no backend, no ground truth
        gt = None
    if gt is not None:
        metrics.update(ground_truth_metrics(gt, found.records, views[0].T_base_flange))
    return metrics
