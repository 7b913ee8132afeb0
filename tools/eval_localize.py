"""Per-hole localisation errors of run directories, localized again with the current code.

    .venv/bin/python tools/eval_localize.py RUN_DIR [RUN_DIR ...] [--set localize.KEY=VALUE ...]

Each RUN_DIR must hold calibrate/, scan/, detect/ and reconstruct/ of a simulated run (its
config.yaml gives the seed, hence the ground truth, used here for the errors only).  Prints one
line per hole (model id, true index, lateral error, 1-sigma, views, tilt, rim/rays gap) and the
summary: worst and mean lateral error and the share of holes within 2 sigma.
"""

from __future__ import annotations

import argparse
import json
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
        out.append({"run": run.name, "id": r["id"], "true": j, "lat_rays": lat_of["p_base_m_rays"],
                    "lat_rim": lat_of["p_base_m_rim"], "lat_tri": lat_of["p_base_m_triangulated"],
                    "lat": m["hole_lateral_error_mm"][k], "sigma": r["sigma_lateral_mm"],
                    "views": r["n_views"], "tilt": r["tilt_deg"], "gap": gap,
                    "scatter": r["rays_scatter_mm"],
                    "rim_sigma": r["rim_fit"]["sigma_mm"] if r["rim_fit"] else float("nan"),
                    "rim_frac": (r["rim_fit"]["n_edges"] / r["rim_fit"]["n_profiles"]
                                 if r["rim_fit"] else float("nan")),
                    "rim_rms_px": r["rim_fit"]["rms_px"] if r["rim_fit"] else float("nan"),
                    "uncertainty": r["uncertainty_mm"],
                    # the estimates themselves, for trying fusion rules offline (--json)
                    "p_rim": r.get("p_base_m_rim"), "p_rays": r["p_base_m_rays"],
                    "p": r["p_base_m"], "a": r["a_base"],
                    "p_true": None if j is None else gt.holes[j].T_base_hole[:3, 3],
                    "a_true": None if j is None else gt.holes[j].T_base_hole[:3, 2]})
    return out


def histogram_png(path: Path, lat: np.ndarray, sig: np.ndarray, n_runs: int) -> None:
    """Per-hole lateral errors next to their 1-sigma, and the errors in units of their sigma."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    bins = np.linspace(0.0, max(0.1, float(lat.max()), float(sig.max())) * 1.05, 31)
    a.hist(lat, bins, alpha=0.6, label="lateral error")
    a.hist(sig, bins, alpha=0.6, label="estimated 1-sigma")
    a.axvline(0.05, color="k", ls="--", lw=1, label="0.05 mm")
    a.set_xlabel("mm")
    a.set_ylabel("holes")
    a.set_title(f"{len(lat)} holes of {n_runs} placements: worst {lat.max():.3f} mm, "
                f"{np.mean(lat <= 0.05):.0%} <= 0.05 mm", fontsize=9)
    a.legend(fontsize=8)
    z = lat / sig
    b.hist(z, np.linspace(0.0, max(4.0, float(z.max()) * 1.05), 33))
    b.axvline(2.0, color="k", ls="--", lw=1)
    b.set_xlabel("lateral error / sigma")
    b.set_title(f"within 2 sigma: {np.mean(z <= 2):.1%}, within 3 sigma: {np.mean(z <= 3):.1%}",
                fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _plain(x):
    return np.asarray(x).tolist()


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--set", action="append", default=[])
    ap.add_argument("--json", type=Path, help="write every hole's row here")
    ap.add_argument("--png", type=Path, help="write the histograms of the errors and sigmas here")
    args = ap.parse_args(argv)
    runs = [r for r in args.runs if (r / "reconstruct" / "transforms.json").is_file()]
    rows = [row for run in runs for row in evaluate(run, args.set)]
    print(f"{'run':>10} {'id':>3} {'true':>4} {'lat_mm':>7} {'sig_mm':>7} {'views':>5} "
          f"{'tilt':>5} {'gap_mm':>6} {'rays':>6} {'rim':>6} {'tri':>6} {'cover':>5}")
    for r in rows:
        lat = float("nan") if r["lat"] is None else r["lat"]
        print(f"{r['run']:>10} {r['id']!s:>3} {r['true']!s:>4} {lat:7.4f} {r['sigma']:7.4f} "
              f"{r['views']:5d} {r['tilt']:5.1f} {r['gap']:6.3f} {r['lat_rays']:6.3f} "
              f"{r['lat_rim']:6.3f} {r['lat_tri']:6.3f} {r['rim_frac']:5.2f}")
    if args.json:
        args.json.write_text(json.dumps(rows, default=_plain, indent=1))
    lat = np.array([r["lat"] for r in rows if r["lat"] is not None])
    sig = np.array([r["sigma"] for r in rows if r["lat"] is not None])
    ids_ok = sum(r["id"] == r["true"] for r in rows)
    if args.png:
        histogram_png(args.png, lat, sig, len(runs))
    print(f"holes {len(lat)}  worst {lat.max():.4f} mm  mean {lat.mean():.4f} mm  "
          f"<=0.05 mm: {np.mean(lat <= 0.05):.0%}  within 2 sigma: {np.mean(lat <= 2 * sig):.0%}  "
          f"ids = true index: {ids_ok}/{len(rows)}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
