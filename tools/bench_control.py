"""Benchmark of the insertion control on the MuJoCo backend: success over seeded placements, peak
true contact forces, observer error against the simulator's contact wrench, and the controller's
compute time per 1 ms period.

    python tools/bench_control.py [--seeds 20] [--lateral-mm 0] [--out .bench/control.json]
                                  [--set insert.KEY=VALUE ...]

Each seed is a new random workpiece placement; the target hole cycles through the holes (seed mod
n_holes).  Hole frames come from ground truth (perfect localisation) plus an optional lateral
error, so this measures the control alone.  Compute time is reported as wall time (includes
preemption by other processes on a shared machine) and as the thread's CPU time.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import backends.mujoco  # noqa: E402,F401  (MUJOCO_GL before mujoco)
from peghole_cli.config import Config  # noqa: E402
from peghole_cli.stages.context import Progress, StageContext  # noqa: E402

SMALL_CAMERA = {"width_px": 128, "height_px": 96, "fx_px": 64.0, "fy_px": 64.0}


def holes_doc(gt, target: int, lateral_m: float) -> dict:
    holes = []
    for i, h in enumerate(gt.holes):
        T = h.T_base_hole.copy()
        T[:3, 3] += lateral_m * T[:3, 0]
        holes.append({"index": i, "p_base_m": T[:3, 3].tolist(), "a_base": T[:3, 2].tolist(),
                      "T_base_hole": T.tolist()})
    return {"target": target, "holes": holes}


def one(seed: int, lateral_m: float, workdir: Path, overrides: tuple[str, ...] = ()) -> dict:
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.config import _set_path, parse_override
    from peghole_cli.stages import approach, insert

    data: dict = {"scene": {"seed": seed}, "camera": dict(SMALL_CAMERA)}
    for text in overrides:
        _set_path(data, *parse_override(text), "--set")
    cfg = Config.model_validate(data)
    b = MujocoBackend(cfg)
    gt = b.ground_truth()
    target = seed % len(gt.holes)
    root = workdir / f"seed{seed}"
    (root / "localize").mkdir(parents=True)
    (root / "localize" / "holes.json").write_text(json.dumps(holes_doc(gt, target, lateral_m)))

    def ctx(name):
        (root / name).mkdir()
        return StageContext(name, cfg, root / name, {"localize": root / "localize",
                                                      "approach": root / "approach"},
                            lambda: b, Progress(quiet=True))

    t0 = time.perf_counter()
    m_app = approach.run(ctx("approach"))
    m_ins = insert.run(ctx("insert"))
    b.close()
    return {"seed": seed, "hole": target, "wall_s": time.perf_counter() - t0,
            "approach": m_app, "insert": m_ins}


def summarise(runs: list[dict]) -> dict:
    ins = [r["insert"] for r in runs]

    def stat(key):
        v = np.array([m.get(key, np.nan) for m in ins], dtype=float)
        return {"max": float(np.nanmax(v)), "mean": float(np.nanmean(v))}

    return {
        "n": len(runs),
        "successes": int(sum(bool(m["success"]) for m in ins)),
        "max_force_N": stat("max_force_N"),
        "max_tool_force_N": stat("max_tool_force_N"),
        "max_moment_Nm": stat("max_moment_Nm"),
        "observer_rms_error_N": stat("observer_rms_error_N"),
        "observer_rms_error_N_vs_eq11": stat("observer_rms_error_N_vs_eq11"),
        "observer_rms_error_Nm": stat("observer_rms_error_Nm"),
        "duration_s": stat("duration_s"),
        "approach_alignment_error_sq": float(max(r["approach"]["alignment_error_sq"]
                                                 for r in runs)),
        "approach_position_error_mm": float(max(r["approach"]["position_error_mm"] for r in runs)),
        # Per-run percentiles of the controller's compute per 1 ms period (wall and CPU time).
        "control_step_us_p50": stat("control_step_us_p50"),
        "control_step_us_p99": stat("control_step_us_p99"),
        "control_step_us_max": stat("control_step_us_max"),
        "control_step_cpu_us_p50": stat("control_step_cpu_us_p50"),
        "control_step_cpu_us_p99": stat("control_step_cpu_us_p99"),
        "approach_control_step_us_p99": {
            "max": float(max(r["approach"]["control_step_us_p99"] for r in runs)),
            "mean": float(np.mean([r["approach"]["control_step_us_p99"] for r in runs]))},
    }


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first-seed", type=int, default=0)
    ap.add_argument("--lateral-mm", type=float, default=0.0)
    ap.add_argument("--out", default=str(ROOT / ".bench" / "control.json"))
    ap.add_argument("--set", action="append", default=[], metavar="KEY.PATH=VALUE",
                    help="config override, e.g. --set insert.K_o=[10,10,10,10,15,15,15] "
                         "(repeatable)")
    args = ap.parse_args()
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for seed in range(args.first_seed, args.first_seed + args.seeds):
            r = one(seed, args.lateral_mm * 1e-3, Path(tmp), tuple(args.set))
            m = r["insert"]
            print(f"seed {seed:3d} hole {r['hole']}: success={m['success']!s:5} "
                  f"depth={m['insertion_depth_mm']:6.2f} mm  "
                  f"F_peg={m.get('max_force_N', 0):6.2f} N  "
                  f"F_tool={m.get('max_tool_force_N', 0):6.2f} N  "
                  f"obs_rms={m.get('observer_rms_error_N', 0):.2f} N "
                  f"(vs eq.11 {m.get('observer_rms_error_N_vs_eq11', 0):.3f})  "
                  f"T={m['duration_s']:.1f} s  {m['reflex']}", flush=True)
            runs.append(r)
    summary = summarise(runs)
    summary["lateral_error_mm"] = args.lateral_mm
    summary["overrides"] = list(args.set)
    per_run = [{"seed": r["seed"], "hole": r["hole"], "insert": r["insert"],
                "approach": r["approach"]} for r in runs]
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    doc = {"summary": summary, "runs": per_run}
    out.write_text(json.dumps(doc, indent=2, default=float) + "\n")
    print(json.dumps(summary, indent=2))
    return 0 if summary["successes"] == summary["n"] else 1


if __name__ == "__main__":
    sys.exit(main())
