"""Benchmark of the stereo 3D-DIC engine (peghole_cli.dic), with pyvale side by side.

Synthetic 1280 x 720 speckle pairs rendered analytically (speckles moved, never the image
interpolated), noise sigma = 2 grey levels, 5 px grid, 21 x 21 subsets.  Prints and writes to
JSON (default .bench/dic.json):

- correlate points/s end to end (prefilter, initial guess and IC-GN included; JIT warmed up),
- pyvale (C++/OpenMP) on the same pair in its own virtual environment, and the ratio,
- bias / std of the displacement over a 0-1 px shift sweep, valid fraction,
- correlate points/s with the row-chain engine of before (``propagation="chains"``), same run,
- stereo reconstruction points/s end to end (image normalisation, feature guess, reliability-
  guided IC-GN with the epipolar check, triangulation) of one full-frame pair on the parallel
  D435-like rig, and of a converging rig (25 degrees between the axes), judged against the
  exact matches (valid fraction of the points whose match is in the right image, false
  matches > 1 px),
- pyvale's stereo (``calculate_3d``, its default multi-window reliability-guided engine) on the
  same full-frame parallel-rig pair, and the ratio (a parallel rig: no Euler-angle convention),
- 3-D RMS error on a rendered plane and cylinder at 300 mm with the D435-like rig,
- merge error over 4 synthetic views.

Usage:  python tools/bench_dic.py [--threads 2] [--json .bench/dic.json] [--no-pyvale]

pyvale stays out of the project's dependencies: the bench creates .bench/pyvale-venv on first
use (pip install numpy scipy matplotlib pandas numba opencv-python-headless imageio pyyaml
netCDF4==1.7.5 pyvista vtk sympy, then --no-deps pyvale==2026.10.2 riley-raster==2026.10.1).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from peghole_cli.dic import (  # noqa: E402
    correlate,
    grid_points,
    merge_views,
    reconstruct_pair,
    synth,  # noqa: E402
)
from peghole_cli.geometry import rot_y  # noqa: E402

H, W = 720, 1280
PYVALE_VENV = ROOT / ".bench" / "pyvale-venv"
PYVALE_DEPS = ["numpy", "scipy", "matplotlib", "pandas", "numba", "opencv-python-headless",
               "imageio", "pyyaml", "netCDF4==1.7.5", "pyvista", "vtk", "sympy"]  # fmt: skip
PYVALE_PKGS = ["pyvale==2026.10.2", "riley-raster==2026.10.1"]

PYVALE_RUNNER = r"""
import sys, time, json, pathlib
import numpy as np
import pyvale.dic as dic
d = pathlib.Path(sys.argv[1]); threads = int(sys.argv[2])
import cv2
ref = cv2.imread(str(d / "ref.bmp"), cv2.IMREAD_GRAYSCALE)
h, w = ref.shape
roi = np.zeros((h, w), bool); roi[10:h - 10, 10:w - 10] = True
out = d / "out"; out.mkdir(exist_ok=True)
t = time.perf_counter()
dic.calculate_2d(str(d / "ref.bmp"), [d / "def.bmp"], roi, [w // 2, h // 2], subset_size=21,
                 subset_step=5, num_threads=threads, method="SINGLEWINDOW_RG",
                 max_displacement=8, output_basepath=str(out), print_level=0)
print("PYVALE_JSON" + json.dumps({"seconds": time.perf_counter() - t}))
"""


PYVALE_STEREO_RUNNER = r"""
import sys, time, json, pathlib
import numpy as np, cv2
import pyvale.dic as dic
from pyvale.calib.calibdataclass import Calib, CamIntrinsics
d = pathlib.Path(sys.argv[1]); threads = int(sys.argv[2]); f = float(sys.argv[3])
base_mm = float(sys.argv[4]); disp = int(sys.argv[5])
L = cv2.imread(str(d / "L.bmp"), cv2.IMREAD_GRAYSCALE)
R = cv2.imread(str(d / "R.bmp"), cv2.IMREAD_GRAYSCALE)
h, w = L.shape
cam = CamIntrinsics(fx=f, fy=f, fs=0.0, cx=(w - 1) / 2, cy=(h - 1) / 2, distortion=np.zeros(5))
# a parallel rig: no rotation, so no Euler-angle convention to get wrong; camera 1 at +x
cal = Calib(cam0=cam, cam1=cam, translation=np.array([base_mm, 0.0, 0.0]), rotation=np.zeros(3))
roi = np.zeros((h, w), bool); roi[10:h - 10, 10:w - 10] = True
out = d / "out3d"; out.mkdir(exist_ok=True)
t = time.perf_counter()
dic.calculate_3d([L, R], [L, R], roi, cal, [w // 2, h // 2], subset_size=21, subset_step=5,
                 num_threads=threads, epi_search_distance=disp, max_displacement=disp,
                 output_basepath=str(out), print_level=0)
print("PYVALE_JSON" + json.dumps({"seconds": time.perf_counter() - t}))
"""


def bench_pyvale_stereo(left, right, rig, threads, truth_fn):
    """pyvale's stereo (calculate_3d, its default multi-window reliability-guided engine) on
    the full-frame pair of the parallel rig; valid = its stereo_converged flag."""
    py, how = ensure_pyvale()
    if py is None:
        return {"available": False, "why": how}
    f = float(rig.left.fx)
    base_mm = float(np.linalg.norm(rig.right_from_left.t_to_from_m) * 1e3)
    with tempfile.TemporaryDirectory(prefix="pyvale3d_") as d:
        d = Path(d)
        cv2.imwrite(str(d / "L.bmp"), left)
        cv2.imwrite(str(d / "R.bmp"), right)
        (d / "run.py").write_text(PYVALE_STEREO_RUNNER)
        p = subprocess.run([str(py), str(d / "run.py"), str(d), str(threads), str(f), str(base_mm),
                            "200"], capture_output=True, text=True, timeout=1800)  # fmt: skip
        if p.returncode != 0:
            tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
            return {"available": False, "why": "pyvale stereo failed: " + " | ".join(tail)}
        line = [x for x in p.stdout.splitlines() if x.startswith("PYVALE_JSON")][-1]
        secs = json.loads(line[len("PYVALE_JSON") :])["seconds"]
        t = np.genfromtxt(next((d / "out3d").glob("*.csv")), delimiter=",", names=True)
    conv = t["stereo_converged"] == 1
    uvl = np.column_stack([t["subset_x"], t["subset_y"]])
    uvr = uvl + np.column_stack([t["stereo_disp_u_px"], t["stereo_disp_v_px"]])
    err = np.linalg.norm(uvr - truth_fn(uvl), axis=1)
    return {"available": True, "points": int(len(t)), "seconds": secs,
            "points_per_s": len(t) / secs, "valid_fraction": float(conv.mean()),
            "median_error_px": float(np.nanmedian(err[conv])),
            "false_match_fraction": float(np.mean(~(err[conv] <= 1.0)))}  # fmt: skip


def speckle_pattern(seed=1):
    return synth.make_pattern((0, 0, W, H), radius=2.5, edge_sigma=0.7, black=15, white=240,
                              seed=seed)  # fmt: skip


def shifted(pat, sx, sy, seed):
    return synth.render_2d(pat, (H, W), lambda x, y: (x - sx, y - sy), noise_sigma=2.0, seed=seed)


def best_time(fn, repeats=3):
    fn()  # warm-up (JIT compile, caches)
    times = []
    out = None
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return min(times), float(np.median(times)), out


def bench_correlate(threads):
    pat = speckle_pattern()
    ref = synth.render_2d(pat, (H, W), noise_sigma=2.0, seed=1)
    shift = (3.5, -2.25)
    tgt = shifted(pat, *shift, seed=2)
    pts = grid_points((H, W), step=5, subset=21)
    t_best, t_med, r = best_time(lambda: correlate(ref, tgt, pts, num_threads=threads))
    err = r.displacement[r.valid] - shift
    return ref, tgt, shift, {
        "points": int(len(pts)),
        "seconds_best": t_best,
        "seconds_median": t_med,
        "points_per_s": len(pts) / t_best,
        "points_per_s_median": len(pts) / t_med,
        "valid_fraction": r.valid_fraction,
        "mean_iterations": float(r.iterations.mean()),
        "bias_px": err.mean(0).tolist(),
        "std_px": err.std(0).tolist(),
    }


def bench_chains(ref, tgt, threads):
    pts = grid_points((H, W), step=5, subset=21)
    t_best, t_med, r = best_time(lambda: correlate(ref, tgt, pts, num_threads=threads,
                                                   propagation="chains"))  # fmt: skip
    return {"points_per_s": len(pts) / t_best, "points_per_s_median": len(pts) / t_med,
            "valid_fraction": r.valid_fraction}  # fmt: skip


def bench_converging(threads):
    """A converging rig (25 degrees) on a plane turned 5 degrees: throughput end to end and
    the matches against the exact ones of the render."""
    from tests import dic_synth as S

    rig, T = synth.converging_rig(25.0, 0.3, width=1280, height=960, f_px=1600.0)
    R = _rot_y(5)
    plane = synth.Plane(np.array([0.0, 0, 0.3]), R @ [0, 0, -1.0], R @ [1.0, 0, 0], (0.2, 0.2))
    pat = synth.make_pattern((-150, -150, 150, 150), radius=0.4, edge_sigma=0.1, black=15,
                             white=240, seed=3)  # fmt: skip
    left, right, mask = S.render_stereo(plane, rig, T, seed=1, pat=pat)
    tb, tm, pc = best_time(lambda: reconstruct_pair(left, right, rig, mask=mask,
                                                    num_threads=threads), repeats=2)  # fmt: skip
    truth = S.true_right(plane, rig, T, pc.uv_left)
    m = 15
    inside = ((truth[:, 0] > m) & (truth[:, 0] < right.shape[1] - 1 - m) & (truth[:, 1] > m)
              & (truth[:, 1] < right.shape[0] - 1 - m) & (pc.reason != 3))  # fmt: skip
    err = np.linalg.norm(pc.uv_right - truth, axis=1)
    d = plane.distance(pc.xyz[pc.valid] @ T[:3, :3].T + T[:3, 3])
    disp = pc.uv_right[pc.valid, 0] - pc.uv_left[pc.valid, 0]
    return {
        "image": [1280, 960], "points": len(pc), "seconds_best": tb, "points_per_s": len(pc) / tb,
        "points_per_s_median": len(pc) / tm, "guess_s": pc.stats["time_guess_s"],
        "seeds": pc.stats["seeds"], "feature_matches": pc.stats.get("feature_matches"),
        "disparity_range_px": [float(disp.min()), float(disp.max())],
        "valid_fraction_of_matchable": float(pc.valid[inside].mean()),
        "false_match_fraction": float(np.mean(~(err[pc.valid] <= 1.0))),
        "median_error_px": float(np.median(err[pc.valid])),
        "rms_mm": float(np.sqrt(np.mean(d**2)) * 1e3), "reasons": pc.stats["reasons"],
    }  # fmt: skip


def bench_sweep(threads):
    pat = speckle_pattern(seed=5)
    ref = synth.render_2d(pat, (H, W), noise_sigma=2.0, seed=11)
    pts = grid_points((H, W), step=5, subset=21)
    rows = []
    for s in np.round(np.arange(0.0, 1.0001, 0.1), 3):
        tgt = shifted(pat, s, 0.5 * s, seed=int(100 + 10 * s))
        r = correlate(ref, tgt, pts, num_threads=threads)
        e = r.displacement[r.valid] - [s, 0.5 * s]
        rows.append({"shift_x": float(s), "shift_y": float(0.5 * s), "bias": e.mean(0).tolist(),
                     "std": e.std(0).tolist(), "valid_fraction": r.valid_fraction})  # fmt: skip
    return {
        "rows": rows,
        "max_abs_bias_px": float(max(np.abs(r["bias"]).max() for r in rows)),
        "max_std_px": float(max(np.max(r["std"]) for r in rows)),
        "min_valid_fraction": float(min(r["valid_fraction"] for r in rows)),
    }


def ensure_pyvale() -> tuple[Path | None, str]:
    py = PYVALE_VENV / "bin" / "python"
    if py.exists():
        probe = subprocess.run([str(py), "-c", "import pyvale.dic"], capture_output=True)
        ok = probe.returncode == 0
        if ok:
            return py, "existing venv"
        return None, f"{PYVALE_VENV} exists but cannot import pyvale.dic (an unfinished install?)"
    try:
        subprocess.run([sys.executable, "-m", "venv", str(PYVALE_VENV)], check=True)
        pip = [str(py), "-m", "pip", "install", "-q"]
        subprocess.run(pip + PYVALE_DEPS, check=True, timeout=1800)
        subprocess.run(pip + ["--no-deps"] + PYVALE_PKGS, check=True, timeout=600)
    except Exception as e:  # noqa: BLE001 - any failure means "no baseline", said plainly
        return None, f"could not create the pyvale venv: {e}"
    return py, "created venv"


def bench_pyvale(ref, tgt, shift, threads):
    py, how = ensure_pyvale()
    if py is None:
        return {"available": False, "why": how}
    with tempfile.TemporaryDirectory(prefix="pyvale_") as d:
        d = Path(d)
        cv2.imwrite(str(d / "ref.bmp"), ref)
        cv2.imwrite(str(d / "def.bmp"), tgt)
        (d / "run.py").write_text(PYVALE_RUNNER)
        runs = []
        for _ in range(2):  # the second run is the one timed (file caches warm)
            p = subprocess.run([str(py), str(d / "run.py"), str(d), str(threads)],
                               capture_output=True, text=True, timeout=900)  # fmt: skip
            if p.returncode != 0:
                tail = (p.stderr or p.stdout).strip().splitlines()[-3:]
                return {"available": False, "why": "pyvale failed: " + " | ".join(tail)}
            line = [x for x in p.stdout.splitlines() if x.startswith("PYVALE_JSON")][-1]
            runs.append(json.loads(line[len("PYVALE_JSON") :])["seconds"])
        csv = next((d / "out").glob("*.csv"))
        lines = csv.read_text().splitlines()
    names = [h.strip().strip('"') for h in lines[0].rstrip(",").split(",")]
    table = np.array([[float(x) for x in ln.rstrip(",").split(",")] for ln in lines[1:] if ln])
    data = {k: table[:, i] for i, k in enumerate(names)}
    n = len(table)
    conv = data["converged"] == 1
    e = np.column_stack([data["disp_u"], data["disp_v"]])[conv] - shift
    return {
        "available": True,
        "venv": how,
        "points": int(n),
        "seconds": min(runs),
        "points_per_s": n / min(runs),
        "valid_fraction_of_output": float(conv.mean()),
        "bias_px": e.mean(0).tolist(),
        "std_px": e.std(0).tolist(),
    }


def _rig_pose_right(rig, T_world_left):
    return T_world_left @ np.linalg.inv(rig.right_from_left.T)


def _rot_y(deg):
    return rot_y(np.radians(deg))


def _surface_pattern():
    # ~1.1 mm discs (4-5 px at 300 mm with f = 640 px), 0.3 mm edge blur
    return synth.make_pattern((-400, -400, 400, 400), radius=1.1, edge_sigma=0.3, black=15,
                              white=240, seed=3)  # fmt: skip


def _render(surface, rig, T, pat, seed):
    left, mask = synth.render_view(surface, pat, rig.left, T, seed=seed, return_mask=True)
    right = synth.render_view(surface, pat, rig.right, _rig_pose_right(rig, T), seed=seed + 1)
    return left, right, mask


def bench_stereo(threads, pyvale=False):
    from tests import dic_synth as S

    rig = synth.d435_like_rig()
    pat = _surface_pattern()
    R = _rot_y(15)
    # full-frame plane: every grid point textured (throughput)
    big = synth.Plane(np.array([0.0, 0, 0.3]), R @ [0, 0, -1.0], R @ [1.0, 0, 0], (0.5, 0.3))
    left, right, mask = _render(big, rig, np.eye(4), pat, 1)
    out = {}
    for shape in ("quadratic", "affine"):
        tb, tm, pc = best_time(lambda s=shape: reconstruct_pair(left, right, rig, shape=s,
                                                                 num_threads=threads))  # noqa
        d = big.distance(pc.xyz[pc.valid])
        out[f"fullframe_{shape}"] = {
            "points": len(pc), "seconds_best": tb, "points_per_s": len(pc) / tb,
            "points_per_s_median": len(pc) / tm, "valid_fraction": float(pc.valid.mean()),
            "rms_mm": float(np.sqrt(np.mean(d**2)) * 1e3),
        }  # fmt: skip
        e = np.linalg.norm(pc.uv_right - S.true_right(big, rig, np.eye(4), pc.uv_left), axis=1)
        out[f"fullframe_{shape}"].update(median_error_px=float(np.median(e[pc.valid])),
                                         false_match_fraction=float(np.mean(~(e[pc.valid] <= 1))),
                                         guess=pc.stats["guess"])  # fmt: skip
    if pyvale:
        out["pyvale_stereo"] = bench_pyvale_stereo(
            left, right, rig, threads, lambda uv: S.true_right(big, rig, np.eye(4), uv))
    # the workpiece-sized patches (250 x 160 mm) of the accuracy targets, at 300 mm
    R20 = _rot_y(20)
    scenes = {
        "plane": synth.Plane(np.array([0.02, 0, 0.3]), R20 @ [0, 0, -1.0], R20 @ [1.0, 0, 0],
                             (0.125, 0.08)),
        "cylinder_r80mm": synth.Cylinder(np.array([0.02, 0, 0.38]), np.array([0, 1.0, 0]), 0.08,
                                         np.array([0, 0, -1.0]), (0.125, 0.08)),
    }  # fmt: skip
    for name, surf in scenes.items():
        left, right, mask = _render(surf, rig, np.eye(4), pat, 5)
        for shape in ("quadratic", "affine"):
            pc = reconstruct_pair(left, right, rig, shape=shape, mask=mask, num_threads=threads)
            d = surf.distance(pc.xyz[pc.valid])
            out[f"{name}_{shape}"] = {
                "valid_points": int(pc.valid.sum()),
                "valid_fraction_of_unmasked": float(pc.valid.sum() / max(1, _unmasked(pc, mask))),
                "rms_mm": float(np.sqrt(np.mean(d**2)) * 1e3),
                "mean_mm": float(d.mean() * 1e3),
            }
    return out


def _unmasked(pc, mask):
    u = pc.uv_left.astype(int)
    M = 10
    integral = np.pad((~mask).astype(np.int64).cumsum(0).cumsum(1), ((1, 0), (1, 0)))
    x0, x1, y0, y1 = u[:, 0] - M - 1, u[:, 0] + M + 2, u[:, 1] - M - 1, u[:, 1] + M + 2
    x0, y0 = np.clip(x0, 0, W), np.clip(y0, 0, H)
    x1, y1 = np.clip(x1, 0, W), np.clip(y1, 0, H)
    bad = integral[y1, x1] - integral[y0, x1] - integral[y1, x0] + integral[y0, x0]
    return int((bad == 0).sum())


def bench_merge(threads):
    from scipy.spatial.transform import Rotation

    rig = synth.d435_like_rig()
    pat = _surface_pattern()
    surf = synth.Cylinder(np.array([0.0, 0, 0.15]), np.array([0, 1.0, 0]), 0.15,
                          np.array([0, 0, -1.0]), (0.125, 0.08))  # fmt: skip
    poses = []
    for ang in (-12.0, -4.0, 4.0, 12.0):  # 4 views on an arc, 300 mm stand-off
        T = np.eye(4)
        T[:3, :3] = _rot_y(ang)
        T[:3, 3] = T[:3, :3] @ [0.0, 0.0, -0.3]
        poses.append(T)
    lefts, clouds = [], []
    for k, T in enumerate(poses):
        left, right, mask = _render(surf, rig, T, pat, 20 + 2 * k)
        lefts.append(left)
        clouds.append(reconstruct_pair(left, right, rig, mask=mask, num_threads=threads))
    t = time.perf_counter()
    mr = merge_views(lefts, clouds, num_threads=threads)
    dt = time.perf_counter() - t
    errs = []
    for k in range(1, len(poses)):
        E = np.linalg.inv(np.linalg.inv(poses[0]) @ poses[k]) @ mr.T_first_view[k]
        errs.append({
            "view": k,
            "rotation_error_deg": float(np.degrees(np.linalg.norm(
                Rotation.from_matrix(E[:3, :3]).as_rotvec()))),
            "translation_error_mm": float(np.linalg.norm(E[:3, 3]) * 1e3),
        })  # fmt: skip
    return {
        "views": len(poses),
        "merge_error_mean_mm": mr.error_mean_mm,
        "merge_error_std_mm": mr.error_std_mm,
        "pairs": [{"n": p.n_matches, "mean_mm": p.error_mean_mm, "std_mm": p.error_std_mm}
                  for p in mr.pairs],  # fmt: skip
        "transform_errors": errs,
        "seconds": dt,
    }


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--json", default=str(ROOT / ".bench" / "dic.json"))
    ap.add_argument("--no-pyvale", action="store_true")
    args = ap.parse_args(argv)
    res = {"threads": args.threads, "cpu_count": os.cpu_count()}

    ref, tgt, shift, res["correlate"] = bench_correlate(args.threads)
    c = res["correlate"]
    print(f"correlate: {c['points']} points, {c['points_per_s']:,.0f} points/s (best of 3; "
          f"median {c['points_per_s_median']:,.0f}), valid {100 * c['valid_fraction']:.2f} %, "
          f"{c['mean_iterations']:.2f} IC-GN iterations/point")  # fmt: skip
    if args.no_pyvale:
        res["pyvale"] = {"available": False, "why": "--no-pyvale"}
    else:
        res["pyvale"] = bench_pyvale(ref, tgt, shift, args.threads)
    p = res["pyvale"]
    if p["available"]:
        res["ratio_vs_pyvale"] = c["points_per_s"] / p["points_per_s"]
        print(f"pyvale:    {p['points']} points, {p['points_per_s']:,.0f} points/s "
              f"(same pair, {args.threads} threads) -> peghole / pyvale = "
              f"{res['ratio_vs_pyvale']:.2f}x; pyvale bias {np.round(p['bias_px'], 4)} px, "
              f"std {np.round(p['std_px'], 4)} px")  # fmt: skip
    else:
        print(f"pyvale:    NOT RUN -- {p['why']}")

    res["chains"] = bench_chains(ref, tgt, args.threads)
    print(f"correlate, row-chain engine of before (same run): "
          f"{res['chains']['points_per_s']:,.0f} points/s, valid "
          f"{100 * res['chains']['valid_fraction']:.2f} % -> reliability-guided / chains = "
          f"{c['points_per_s'] / res['chains']['points_per_s']:.2f}x")  # fmt: skip

    res["sweep"] = bench_sweep(args.threads)
    s = res["sweep"]
    print(f"shift sweep 0-1 px (sigma = 2 GL): max |bias| {s['max_abs_bias_px']:.4f} px, "
          f"max std {s['max_std_px']:.4f} px, min valid {100 * s['min_valid_fraction']:.2f} %")
    for r in s["rows"]:
        print(f"  shift ({r['shift_x']:.2f}, {r['shift_y']:.2f}): bias "
              f"({r['bias'][0]:+.4f}, {r['bias'][1]:+.4f}) std ({r['std'][0]:.4f}, "
              f"{r['std'][1]:.4f}) valid {100 * r['valid_fraction']:.2f} %")  # fmt: skip

    res["stereo"] = bench_stereo(args.threads, pyvale=not args.no_pyvale)
    ps = res["stereo"].pop("pyvale_stereo", {"available": False, "why": "--no-pyvale"})
    res["pyvale_stereo"] = ps
    if ps["available"]:
        ours = res["stereo"]["fullframe_affine"]
        res["ratio_vs_pyvale_stereo"] = ours["points_per_s"] / ps["points_per_s"]
        print(f"pyvale stereo (calculate_3d, same full-frame pair, {args.threads} threads): "
              f"{ps['points_per_s']:,.0f} points/s, valid {100 * ps['valid_fraction']:.2f} %, "
              f"median error {ps['median_error_px']:.4f} px -> peghole affine / pyvale = "
              f"{res['ratio_vs_pyvale_stereo']:.1f}x")  # fmt: skip
    else:
        print(f"pyvale stereo: NOT RUN -- {ps['why']}")
    for k, v in res["stereo"].items():
        extra = (f", {v['points_per_s']:,.0f} points/s end to end (guess included), valid "
                 f"{100 * v['valid_fraction']:.2f} %" if "points_per_s" in v else "")
        print(f"stereo {k}: RMS {v['rms_mm']:.4f} mm{extra}")

    res["converging"] = cv = bench_converging(args.threads)
    print(f"stereo converging rig 25 deg, {cv['image'][0]}x{cv['image'][1]}: "
          f"{cv['points_per_s']:,.0f} points/s end to end (guess {cv['guess_s']:.2f} s of "
          f"{cv['seconds_best']:.2f} s; {cv['seeds']} seeds, {cv['feature_matches']} feature "
          "matches), disparity "
          f"{cv['disparity_range_px'][0]:.0f}..{cv['disparity_range_px'][1]:.0f}"
          f" px, valid {100 * cv['valid_fraction_of_matchable']:.2f} % of the matchable points, "
          f"false {100 * cv['false_match_fraction']:.3f} %, median error "
          f"{cv['median_error_px']:.4f} px, RMS {cv['rms_mm']:.4f} mm")  # fmt: skip

    res["merge"] = bench_merge(args.threads)
    m = res["merge"]
    print(f"merge ({m['views']} views): {m['merge_error_mean_mm']:.4f} +- "
          f"{m['merge_error_std_mm']:.4f} mm; transform errors "
          + ", ".join(f"{e['rotation_error_deg']:.4f} deg / {e['translation_error_mm']:.3f} mm"
                      for e in m["transform_errors"]))  # fmt: skip

    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(res, indent=2))
    print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
