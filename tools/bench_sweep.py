"""Throughput of `peghole sweep` on this machine: trials per hour with 1 and 2 workers, on the
local executor and on Ray, with the calibration shared and not.

    python tools/bench_sweep.py [--trials 4] [--until scan] [--out .bench/sweep.json]

Every case is a fresh sweep (`peghole sweep` in a subprocess, into a temporary folder) of the
same small cell (320 x 180 images, 4 calibration views; the figures are for the orchestration
and its scaling, not for the full-size pipeline, whose trial is ~20x longer).  Trials per hour
are counted from the executor's start (worker spawn or Ray start included) to the last result;
"wall" adds the planning and preflight of the command.  Scaling efficiency = (2-worker rate /
1-worker rate) / 2, measured in the same run.  Sharing: the same four placements of one cell
(``--cell-seed 0``) with one shared calibration against a calibration per trial.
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

ROOT = Path(__file__).resolve().parents[1]

TINY = """\
backend: {kind: mujoco}
camera: {width_px: 320, height_px: 180, fx_px: 160, fy_px: 160, noise_sigma_gl: 0.0}
scene:
  target: {square_m: 0.02}
  workpiece: {texture_px: 1024}
calibrate: {n_views: 4, min_views: 4, speed_scale: 1.0, settle_s: 0.02}
scan: {speed_scale: 1.0, settle_s: 0.05, image_margin_px: 5.0}
"""


def sweep(cfg: Path, out: Path, trials: int, until: str, extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "peghole_cli.cli", "sweep", "-c", str(cfg), "--trials",
           str(trials), "--until", until, "--out", str(out), *extra]
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode not in (0, 1):
        raise SystemExit(f"{' '.join(cmd)} failed:\n{proc.stderr[-2000:]}")
    s = json.loads((out / "summary.json").read_text())
    return {"args": extra, "n": s["n_trials"], "n_success": s["n_success"],
            "elapsed_s": s["elapsed_s"], "trials_per_hour": s["trials_per_hour"],
            "wall_s": round(wall, 1), "wall_trials_per_hour": round(3600 * trials / wall, 1),
            "calibrations_shared": s["calibrations_shared"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=4)
    ap.add_argument("--until", default="scan")
    ap.add_argument("--no-ray", action="store_true")
    ap.add_argument("--sharing-config", type=Path, default=None,
                    help="config of the two sharing cases (default: the small cell); with "
                         "configs/default.yaml the 30-view calibration weighs as in a real sweep")
    ap.add_argument("--only-sharing", action="store_true", help="run only the sharing cases")
    ap.add_argument("--out", type=Path, default=ROOT / ".bench" / "sweep.json")
    args = ap.parse_args()
    try:
        import ray  # noqa: F401
        have_ray = not args.no_ray
    except ImportError:
        have_ray = False
    # N placements (seeds 0..N-1) of one cell: one calibration for all of them when shared.
    same_cell = ["--cell-seed", "0"]
    scaling = {} if args.only_sharing else {
        "local_1w": ["--workers", "1"],
        "local_2w": ["--workers", "2"],
        **({"ray_1w": ["--executor", "ray", "--workers", "1"],
            "ray_2w": ["--executor", "ray", "--workers", "2"]} if have_ray else {}),
    }
    sharing = {
        "own_calibration_2w": [*same_cell, "--workers", "2", "--no-share-calibration"],
        "shared_calibration_2w": [*same_cell, "--workers", "2"],
    }
    res = {}
    with tempfile.TemporaryDirectory(prefix="bench_sweep_") as tmp:
        tiny = Path(tmp) / "tiny.yaml"
        tiny.write_text(TINY)
        share_cfg = args.sharing_config.resolve() if args.sharing_config else tiny
        for name, extra in {**scaling, **sharing}.items():
            cfg = share_cfg if name in sharing else tiny
            r = res[name] = sweep(cfg, Path(tmp) / name, args.trials, args.until, extra)
            print(f"{name:<24} {r['trials_per_hour']:>8.1f} trials/h  "
                  f"({r['n_success']}/{r['n']} ok, {r['elapsed_s']:.0f} s; "
                  f"wall {r['wall_s']:.0f} s = {r['wall_trials_per_hour']:.1f}/h)",
                  flush=True)
    fig = {}
    for ex in ("local", "ray"):
        if f"{ex}_1w" in res and f"{ex}_2w" in res:
            fig[f"{ex}_scaling_efficiency_2w"] = round(
                res[f"{ex}_2w"]["trials_per_hour"] / res[f"{ex}_1w"]["trials_per_hour"] / 2, 3)
    if have_ray and "ray_2w" in res:
        fig["ray_vs_local_2w"] = round(
            res["ray_2w"]["trials_per_hour"] / res["local_2w"]["trials_per_hour"], 3)
    fig["shared_vs_own_calibration_2w"] = round(
        res["shared_calibration_2w"]["trials_per_hour"]
        / res["own_calibration_2w"]["trials_per_hour"], 3)
    for k, v in fig.items():
        print(f"{k:<32} {v:.3f}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"trials": args.trials, "until": args.until, "cases": res,
                                    "sharing_config": str(args.sharing_config or "small cell"),
                                    "figures": fig, "cpus": os.cpu_count(),
                                    "load_avg_at_end": os.getloadavg()}, indent=2) + "\n")
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
