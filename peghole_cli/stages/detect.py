"""Stage detect (paper §III-A): the ONNX hole detector on every scan image, then per box a binary
mask, an Otsu threshold and the sub-pixel hole centre.

Reads ``scan/views.json`` when the scan stage wrote one (any list of views whose entries name
``left``/``right`` image files), else globs ``scan/*_left.png`` / ``*_right.png``.  Writes
``detections.json`` (per image: boxes xyxy, scores, centroids, centroid sigma), a mask PNG per
detection (``masks/<image>_<k>.png``, the ROI the centroid came from, with its origin) and an
overlay PNG per image (``overlays/<image>``).

The centroids are the centres of the fitted rim ellipses (`vision.hole_centre`, tuned by
``detect.centre``); the localize stage removes their perspective offset with the hole normal of
the reconstructed surface (``localize.hole_diameter_m``), so this stage needs no calibration.
"""

from __future__ import annotations

import hashlib
import time
from pathlib import Path

import cv2
import numpy as np

from peghole_cli.artefacts import scan_images
from peghole_cli.errors import StageInputMissing
from peghole_cli.stages.context import StageContext
from peghole_cli.viz.plots_vision import overlay

__all__ = ["VERSION", "key_extra", "overlay", "run"]

VERSION = "2"


def key_extra(config) -> str:
    from peghole_cli.vision.detector import resolve_model

    return hashlib.sha256(resolve_model(config.detect.model).read_bytes()).hexdigest()


def run(ctx: StageContext) -> dict:
    from peghole_cli.vision.detector import HoleDetector, read_image

    cfg = ctx.config.detect
    scan_dir = ctx.input_dir("scan")
    images = scan_images(scan_dir)
    if not images:
        raise StageInputMissing(f"detect: no scan images in {scan_dir} (views.json or *_left.png)")
    det = HoleDetector(cfg.model, score_threshold=cfg.score_threshold, nms_iou=cfg.nms_iou,
                       threads=cfg.threads, centre=cfg.centre)
    (ctx.out_dir / "masks").mkdir(exist_ok=True)
    (ctx.out_dir / "overlays").mkdir(exist_ok=True)
    records, n_det, ms = [], 0, []
    for view, side, path in ctx.progress(images, "images"):
        gray = read_image(path)
        t0 = time.perf_counter()
        dets = det.detect(gray)
        ms.append((time.perf_counter() - t0) * 1e3)
        rel = str(path.relative_to(scan_dir))
        stem = Path(rel).stem
        entries = []
        for k, d in enumerate(dets):
            e = d.to_json()
            if d.mask is not None:
                mfile = f"masks/{stem}_{k}.png"
                cv2.imwrite(str(ctx.out_dir / mfile), d.mask)
                e["mask"] = {"file": mfile, "origin_xy": list(d.mask_origin_xy)}
            entries.append(e)
        cv2.imwrite(str(ctx.out_dir / "overlays" / f"{stem}.png"), overlay(gray, dets))
        records.append({"view": view, "side": side, "image": rel, "width": gray.shape[1],
                        "height": gray.shape[0], "detections": entries})
        n_det += len(dets)
    ctx.write_json("detections.json", {
        "model": str(det.model_path.name), "model_sha256": key_extra(ctx.config),
        "score_threshold": cfg.score_threshold, "nms_iou": cfg.nms_iou,
        "pixel_convention": "x right, y down, pixel centres at integer coordinates",
        "images": records})
    return {"n_detections": n_det, "n_images": len(images),
            "ms_per_image": round(float(np.mean(ms)), 2) if ms else 0.0}
