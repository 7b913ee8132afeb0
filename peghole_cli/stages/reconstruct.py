"""Stage reconstruct (paper §III-B): 3D-DIC of every scan view, merged into view 0's frame, meshed.

Reads the calibration, the scan views and their detections (the holes are masked out of the
DIC); the algorithm is `peghole_cli.dic.reconstruct.reconstruct_scan`.

Artefacts: ``view_XX.ply`` (view XX's left camera frame), ``merged.ply`` (view 0's left camera
frame, with the view of each point), ``mesh.ply`` (same frame, per-vertex normals) and
``mesh_face_normals.npy``, ``transforms.json`` (``T_cam0_camk`` per view, per-pair merge errors,
and ``T_base_camera0`` = eq. (4) for tools that show the clouds in the base frame).
"""

from __future__ import annotations

import time

import numpy as np

from peghole_cli.artefacts import load_detections, load_rig, load_views, write_cloud_ply
from peghole_cli.dic import write_mesh_ply
from peghole_cli.dic.metrics import ground_truth_metrics
from peghole_cli.dic.reconstruct import reconstruct_scan
from peghole_cli.errors import UserError
from peghole_cli.ply import write_ply
from peghole_cli.stages.context import StageContext
from peghole_cli.vision.localize import T_base_camera0

VERSION = "2"  # 2: reliability-guided DIC with feature seeds and an epipolar check


def run(ctx: StageContext) -> dict:
    t_start = time.perf_counter()
    scan_dir = ctx.input_dir("scan")
    rig, X = load_rig(ctx.input_dir("calibrate"))
    views = load_views(scan_dir)
    dets = load_detections(ctx.input_dir("detect"), scan_dir)
    rec = reconstruct_scan(views, dets, rig, X, ctx.config.reconstruct, ctx.log, ctx.progress)

    for k, cloud in enumerate(rec.clouds):
        write_cloud_ply(ctx.out_dir / f"view_{k:02d}.ply", cloud)
    xyz = rec.xyz
    write_ply(ctx.out_dir / "merged.ply", {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                                           "zncc": rec.zncc.astype(np.float32),
                                           "view": rec.view})
    write_mesh_ply(ctx.out_dir / "mesh.ply", rec.mesh)
    np.save(ctx.out_dir / "mesh_face_normals.npy", rec.mesh.face_normals.astype(np.float32))
    ctx.write_json("transforms.json",
                   rec.transforms(T_base_camera0(views[0].T_base_flange, X)))

    metrics = {**rec.metrics(), "time_total_s": time.perf_counter() - t_start}
    try:
        gt = ctx.ground_truth()
    except UserError:  # run from artefacts alone: no backend, no ground truth
        gt = None
    if gt is not None:
        metrics.update(ground_truth_metrics(ctx.config, gt, views, rec.clouds, xyz))
    return metrics
