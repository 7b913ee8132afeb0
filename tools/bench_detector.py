"""Benchmark the hole detector on the held-out test split; JSON to .bench/detector.json.

    .venv/bin/python tools/bench_detector.py --data datasets/holes [--model builtin]

Figures (holes whose rim is wholly in view and unoccluded are the positives; detections of
holes partly out of view or occluded count neither way, as VOC's "difficult"):
  - AP50: area under the precision-recall curve (all points), IoU >= 0.5;
  - recall and precision at the operating score threshold;
  - centre error [px] of the matched detections at the operating threshold: against the
    projected true hole centre (the target) and against the centre of the projected rim ellipse
    (perspective moves the two apart by up to a few tenths of a pixel at grazing views; the
    detector measures the rim ellipse's centre, and localize corrects the perspective);
  - latency per frame (onnxruntime, ``--threads`` intra-op threads): network + decode + NMS, and
    with the centres; median and 95th percentile, per image size.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from peghole_cli.vision.detector import HoleDetector, box_iou  # noqa: E402
from peghole_cli.vision.hole_centre import hole_centre  # noqa: E402


def average_precision(scores: np.ndarray, tp: np.ndarray, n_pos: int) -> float:
    """VOC all-point AP: area under the monotone precision envelope."""
    if n_pos == 0:
        return float("nan")
    order = np.argsort(-scores, kind="stable")
    tp = tp[order].astype(float)
    ctp, cfp = np.cumsum(tp), np.cumsum(1 - tp)
    rec = ctp / n_pos
    prec = ctp / np.maximum(ctp + cfp, 1e-12)
    mrec = np.concatenate([[0.0], rec, [1.0]])
    mpre = np.concatenate([[1.0], prec, [0.0]])
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    i = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


def match(boxes: np.ndarray, scores: np.ndarray, holes: list[dict], iou_thr: float = 0.5):
    """Greedy by score: per detection, 1 = true positive, 0 = false, -1 = on an ignored hole."""
    full = [h for h in holes if h["status"] == "full"]
    other = [h for h in holes if h["status"] != "full"]
    gt = np.array([h["box_xyxy"] for h in full]).reshape(-1, 4)
    ig = np.array([h["box_xyxy"] for h in other]).reshape(-1, 4)
    order = np.argsort(-scores, kind="stable")
    used = np.zeros(len(gt), dtype=bool)
    flag = np.zeros(len(boxes), dtype=int)
    which = np.full(len(boxes), -1)
    iou = box_iou(boxes, gt) if len(gt) else np.zeros((len(boxes), 0))
    iou_ig = box_iou(boxes, ig) if len(ig) else np.zeros((len(boxes), 0))
    for d in order:
        j = int(np.argmax(iou[d])) if iou.shape[1] else -1
        if j >= 0 and iou[d, j] >= iou_thr and not used[j]:
            used[j], flag[d], which[d] = True, 1, j
        elif iou_ig.shape[1] and iou_ig[d].max() >= 0.3:
            flag[d] = -1
    return flag, which, full


TILT_BINS = ((0.0, 50.0), (50.0, 62.0), (62.0, 90.0))


def tilt_bin(tilt_deg: float) -> str:
    """The tilt class of a hole (degrees between the view ray and the hole axis)."""
    for lo, hi in TILT_BINS:
        if lo <= tilt_deg < hi:
            return f"{lo:02.0f}-{hi:02.0f}"
    return "other"


def pct(v, q):
    return float(np.percentile(v, q)) if len(v) else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", type=Path, default=ROOT / "datasets" / "holes")
    ap.add_argument("--model", default="builtin")
    ap.add_argument("--threshold", type=float, default=None,
                    help="Operating score threshold (default: DetectConfig's).")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--limit", type=int, default=0, help="Only the first N test images.")
    ap.add_argument("--split", default="test", choices=("test", "val"),
                    help="test: the held-out figures; val: the validation worlds, on which "
                         "--pick-recall chooses the operating threshold.")
    ap.add_argument("--pick-recall", type=float, default=None, metavar="R",
                    help="Also report the highest score threshold whose recall on this split "
                         "is >= R (run on --split val, then set detect.score_threshold).")
    ap.add_argument("--out", type=Path, default=ROOT / ".bench" / "detector.json")
    a = ap.parse_args(argv)
    from peghole_cli.config import DetectConfig

    dc = DetectConfig()
    thr = dc.score_threshold if a.threshold is None else a.threshold
    det = HoleDetector(a.model, score_threshold=thr, nms_iou=dc.nms_iou, threads=a.threads,
                       centre=dc.centre)
    split_dir = a.data / a.split
    index = json.loads((split_dir / "index.json").read_text())
    recs = index["images"][: a.limit or None]
    all_scores, all_flags, n_pos = [], [], 0
    raw_scores, raw_flags = [], []
    n_pos_size: dict[str, int] = {}
    hits_size: dict[str, int] = {}
    err_c: list[float] = []
    err_e: list[float] = []
    sig: list[float] = []
    err_o: list[float] = []
    n_cen_fail = 0
    lat: dict[str, list[float]] = {}
    lat_full: dict[str, list[float]] = {}
    n_fp_op = 0
    tilt_pos: dict[str, int] = {}
    tilt_hit: dict[str, int] = {}
    missed_tilts: list[float] = []
    err_by_tilt: dict[str, list[float]] = {}
    # Per hole interior of a randomized world (`scene.appearance`; "plain" = not randomized).
    kind_pos: dict[str, int] = {}
    kind_hit: dict[str, int] = {}
    kind_err: dict[str, list[float]] = {}
    for rec in recs:
        kind = rec.get("appearance", {}).get("hole_interior", "plain")
        img = cv2.imread(str(split_dir / rec["file"]), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise SystemExit(f"{split_dir / rec['file']}: cannot read the image")
        size = f"{rec['width']}x{rec['height']}"
        t0 = time.perf_counter()
        boxes_raw, scores_raw, _ = det.raw_detect(img, min_score=0.01)
        t1 = time.perf_counter()
        # The detector's output: boxes refined by the measured rims, with the hole centres.
        dets = det.detect(img, min_score=0.01)
        boxes = np.array([d.box_xyxy for d in dets]).reshape(-1, 4)
        scores = np.array([d.score for d in dets])
        flag, which, full = match(boxes, scores, rec["holes"])
        flag_raw, _, _ = match(boxes_raw, scores_raw, rec["holes"])
        n_pos += len(full)
        n_pos_size[size] = n_pos_size.get(size, 0) + len(full)
        keep = flag >= 0
        all_scores.append(scores[keep])
        all_flags.append(flag[keep])
        raw_scores.append(scores_raw[flag_raw >= 0])
        raw_flags.append(flag_raw[flag_raw >= 0])
        op = scores >= thr
        n_fp_op += int(np.sum(op & (flag == 0)))
        hits_size[size] = hits_size.get(size, 0) + int(np.sum(op & (flag == 1)))
        found = set(int(which[d]) for d in np.nonzero(op & (flag == 1))[0])
        for j, h in enumerate(full):
            tb = tilt_bin(h["tilt_deg"])
            tilt_pos[tb] = tilt_pos.get(tb, 0) + 1
            kind_pos[kind] = kind_pos.get(kind, 0) + 1
            if j in found:
                tilt_hit[tb] = tilt_hit.get(tb, 0) + 1
                kind_hit[kind] = kind_hit.get(kind, 0) + 1
            else:
                missed_tilts.append(float(h["tilt_deg"]))
        t2 = time.perf_counter()
        det.detect(img)  # timing at the operating threshold
        t2b = time.perf_counter()
        for d in np.nonzero(op)[0]:
            if flag[d] != 1:
                continue
            h = full[which[d]]
            if dets[d].centroid_xy is None:
                n_cen_fail += 1
                continue
            err_c.append(float(np.hypot(*(dets[d].centroid_xy - h["centre_xy"]))))
            err_by_tilt.setdefault(tilt_bin(h["tilt_deg"]), []).append(err_c[-1])
            kind_err.setdefault(kind, []).append(err_c[-1])
            err_e.append(float(np.hypot(*(dets[d].centroid_xy - h["ellipse_centre_xy"]))))
            sigma = dets[d].centroid_sigma_px
            if sigma is not None:
                sig.append(sigma)
        for h in full:  # the centre method alone, on the true boxes
            c = hole_centre(img, np.asarray(h["box_xyxy"]), dc.centre)
            if c is not None:
                err_o.append(float(np.hypot(*(c.centre_xy - h["centre_xy"]))))
        lat.setdefault(size, []).append((t1 - t0) * 1e3)
        lat_full.setdefault(size, []).append((t2b - t2) * 1e3)
    scores = np.concatenate(all_scores)
    flags = np.concatenate(all_flags)
    n_tp_op = int(np.sum((scores >= thr) & (flags == 1)))
    err_c_px, err_e_px = np.array(err_c), np.array(err_e)
    out = {
        "model": str(det.model_path), "dataset_sha256": det.meta.dataset_sha256,
        "model_sha256": hashlib.sha256(Path(det.model_path).read_bytes()).hexdigest(),
        "data": str(a.data),
        "test_images": len(recs), "test_world_seeds": index["seeds"], "positives": n_pos,
        "operating_threshold": thr, "nms_iou": dc.nms_iou,
        "AP50": round(average_precision(scores, flags == 1, n_pos), 5),
        "AP50_network_boxes": round(average_precision(np.concatenate(raw_scores),
                                                      np.concatenate(raw_flags) == 1, n_pos), 5),
        "recall": round(n_tp_op / max(n_pos, 1), 5),
        "precision": round(n_tp_op / max(n_tp_op + n_fp_op, 1), 5),
        "false_positives": n_fp_op,
        "recall_precision_at_threshold": {
            f"{t:.2f}": [round(int(np.sum((scores >= t) & (flags == 1))) / max(n_pos, 1), 5),
                         round(int(np.sum((scores >= t) & (flags == 1)))
                               / max(int(np.sum((scores >= t) & (flags >= 0))), 1), 5)]
            for t in (0.1, 0.2, 0.3, 0.4, 0.5)},
        "recall_by_size": {k: round(hits_size[k] / max(v, 1), 5) for k, v in n_pos_size.items()},
        "centre_error_px": {"mean": round(float(err_c_px.mean()), 4) if len(err_c_px) else None,
                            "median": pct(err_c_px, 50), "p95": pct(err_c_px, 95),
                            "max": round(float(err_c_px.max()), 4) if len(err_c_px) else None,
                            "n": len(err_c_px), "failed": n_cen_fail},
        "recall_by_tilt_deg": {k: round(tilt_hit.get(k, 0) / max(v, 1), 5)
                               for k, v in sorted(tilt_pos.items())},
        "positives_by_tilt_deg": dict(sorted(tilt_pos.items())),
        "missed": len(missed_tilts),
        "missed_tilt_deg_median": pct(missed_tilts, 50),
        "centre_error_by_tilt_deg": {k: {"mean": round(float(np.mean(v)), 4), "median": pct(v, 50),
                                         "p95": pct(v, 95), "n": len(v)}
                                     for k, v in sorted(err_by_tilt.items())},
        "by_hole_interior": {k: {"positives": v, "recall": round(kind_hit.get(k, 0) / max(v, 1), 5),
                                 "centre_error_mean_px": round(float(np.mean(kind_err[k])), 4)
                                 if kind_err.get(k) else None,
                                 "centre_error_p95_px": pct(kind_err.get(k, []), 95)}
                             for k, v in sorted(kind_pos.items())},
        "centre_error_vs_rim_ellipse_px": {
            "mean": round(float(err_e_px.mean()), 4) if len(err_e_px) else None,
            "p95": pct(err_e_px, 95)},
        "centre_error_on_true_boxes_px": {
            "mean": round(float(np.mean(err_o)), 4) if err_o else None,
            "p95": pct(err_o, 95), "n": len(err_o)},
        "centre_sigma_px_median": pct(sig, 50),
        "latency_ms": {k: {"detect_median": pct(v, 50), "detect_p95": pct(v, 95),
                           "with_centres_median": pct(lat_full[k], 50),
                           "n": len(v)} for k, v in lat.items()},
        "threads": a.threads,
        "split": a.split,
    }
    if a.pick_recall is not None:
        tp = np.sort(scores[flags == 1])[::-1]  # scores of the true detections, best first
        need = int(np.ceil(a.pick_recall * n_pos))
        picked = float(tp[need - 1]) if 0 < need <= len(tp) else None
        out["picked_threshold"] = {"recall_target": a.pick_recall, "threshold": picked,
                                   "precision": None if picked is None else round(
                                       int(np.sum((scores >= picked) & (flags == 1)))
                                       / max(int(np.sum((scores >= picked) & (flags >= 0))), 1), 5)}
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(out, indent=2) + "\n")
    print(json.dumps(out, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
