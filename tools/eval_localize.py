"""Per-hole localisation errors of run directories, localized again with the current code.

    .venv/bin/python tools/eval_localize.py RUN_DIR [RUN_DIR ...] [--set localize.KEY=VALUE ...]

Each RUN_DIR must hold calibrate/, scan/, detect/ and reconstruct/ of a simulated run (its
config.yaml gives the seed, hence the ground truth, used here for the errors only).  Prints one
line per hole (model id, true index, lateral error, 1-sigma, views, tilt, rim/rays gap) and the
summary: worst and mean lateral error and the share of holes within 2 sigma.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from peghole_cli.artefacts import (
    detections_of,
    load_detections,
    load_reconstruction,
    load_rig,
    load_views,
)
from peghole_cli.config import load_config
from peghole_cli.scene.world import build_scene
from peghole_cli.vision.hole_ids import HoleModel
from peghole_cli.vision.hole_metrics import ground_truth_metrics
from peghole_cli.vision.holes import localize_holes


def evaluate(run: Path, overrides: list[str]) -> list[dict]:
    config = load_config(run / "config.yaml", overrides)
    rig, X = load_rig(run / "calibrate")
    views = load_views(run / "scan")
    dets = load_detections(run / "detect", run / "scan")
    rec = load_reconstruction(run / "reconstruct")
    per_view = [(detections_of(dets, v.left), detections_of(dets, v.right)) for v in views]
    found = localize_holes(rig, X, views, per_view, rec, config.localize, lambda m: None,
                           HoleModel.from_scene(config.scene))
    gt = build_scene(config).ground_truth(True)
    m = ground_truth_metrics(gt, found.records, views[0].T_base_flange)
    out = []
    for k, r in enumerate(found.records):
        gap = (np.linalg.norm(np.asarray(r["p_base_m_rim"]) - np.asarray(r["p_base_m_rays"]))
               * 1e3 if r.get("p_base_m_rim") is not None else float("nan"))
        j = m["hole_true_index"][k]
        lat_of = {}
        for key in ("p_base_m_rays", "p_base_m_rim", "p_base_m_triangulated"):
            if j is None or r.get(key) is None:
                lat_of[key] = float("nan")
                continue
            e = np.asarray(r[key]) - gt.holes[j].T_base_hole[:3, 3]
            a = gt.holes[j].T_base_hole[:3, 2]
            lat_of[key] = float(np.linalg.norm(e - a * (e @ a)) * 1e3)
        rv = []
        for v, c in sorted(r.get("p_base_m_rim_views", {}).items()):
            if j is not None:
                e = np.asarray(c) - gt.holes[j].T_base_hole[:3, 3]
                ax = gt.holes[j].T_base_hole[:3, 2]
                rv.append(f"{v}:{np.linalg.norm(e - ax * (e @ ax)) * 1e3:.3f}")
        out.append({"run": run.name, "id": r["id"], "true": j, "lat_rays": lat_of["p_base_m_rays"],
                    "rim_views": " ".join(rv),
                    "lat_rim": lat_of["p_base_m_rim"], "lat_tri": lat_of["p_base_m_triangulated"],
                    "lat": m["hole_lateral_error_mm"][k], "sigma": r["sigma_lateral_mm"],
                    "views": r["n_views"], "tilt": r["tilt_deg"], "gap": gap})
    return out


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--set", action="append", default=[])
    args = ap.parse_args(argv)
    runs = [r for r in args.runs if (r / "reconstruct" / "transforms.json").is_file()]
    rows = [row for run in runs for row in evaluate(run, args.set)]
    print(f"{'run':>10} {'id':>3} {'true':>4} {'lat_mm':>7} {'sig_mm':>7} {'views':>5} "
          f"{'tilt':>5} {'gap_mm':>6} {'rays':>6} {'rim':>6} {'tri':>6}")
    for r in rows:
        lat = float("nan") if r["lat"] is None else r["lat"]
        print(f"{r['run']:>10} {r['id']!s:>3} {r['true']!s:>4} {lat:7.4f} {r['sigma']:7.4f} "
              f"{r['views']:5d} {r['tilt']:5.1f} {r['gap']:6.3f} {r['lat_rays']:6.3f} "
              f"{r['lat_rim']:6.3f} {r['lat_tri']:6.3f}  {r['rim_views']}")
    lat = np.array([r["lat"] for r in rows if r["lat"] is not None])
    sig = np.array([r["sigma"] for r in rows if r["lat"] is not None])
    ids_ok = sum(r["id"] == r["true"] for r in rows)
    print(f"holes {len(lat)}  worst {lat.max():.4f} mm  mean {lat.mean():.4f} mm  "
          f"<=0.05 mm: {np.mean(lat <= 0.05):.0%}  within 2 sigma: {np.mean(lat <= 2 * sig):.0%}  "
          f"ids = true index: {ids_ok}/{len(rows)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
