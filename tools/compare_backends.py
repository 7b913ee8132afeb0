"""The same seeded placements on two simulators, side by side.

    python tools/compare_backends.py [--seeds 20] [--first 0] [--backends mujoco,pybullet]
                                     [-c configs/default.yaml] [--set key=value ...]
                                     [--run-root runs/compare] [--out .bench/compare_backends]
                                     [--report]

Each (seed, backend) is an ordinary ``peghole run`` (vision included, nothing from ground truth
but the metrics) in ``RUN_ROOT/<backend>/seed_XX``, a finished one kept (rerunning the command
resumes: the pipeline skips what is done); the seeds run in
order, every backend on a seed before the next seed, so a cut-short comparison still pairs its
runs.  After each run it rewrites ``OUT.json`` (every row) and ``OUT.md`` (per seed: success,
target hole position / axis error, merge error, peak true peg force, observer RMS error, wall time;
then the totals and the median wall time per stage).  ``--report`` runs nothing and writes the
table of the run dirs already there (e.g. after one process per backend).
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
STAGES = ("calibrate", "scan", "detect", "reconstruct", "localize", "approach", "insert")


def fmt(v, spec: str) -> str:
    return format(v, spec) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def _at(values, i):
    """The target hole's entry of a per-hole metric."""
    if isinstance(values, list):
        return values[i] if isinstance(i, int) and 0 <= i < len(values) else None
    return values


def row_of(run_dir: Path) -> dict:
    """The comparison's metrics of one finished (or failed) run dir."""
    out: dict = {"stage_s": {}}
    summary = run_dir / "summary.json"
    if summary.exists():
        stages = json.loads(summary.read_text())["stages"]
        loc, rec, ins = (stages.get(s, {}) for s in ("localize", "reconstruct", "insert"))
        t = loc.get("target_hole")
        out.update({
            "target_hole": t,
            "hole_position_error_mm": _at(loc.get("hole_position_error_mm"), t),
            "hole_lateral_error_mm": _at(loc.get("hole_lateral_error_mm"), t),
            "hole_axis_error_deg": _at(loc.get("hole_axis_error_deg"), t),
            "merge_error_mm_mean": rec.get("merge_error_mm_mean"),
            "success": ins.get("success"),
            "insertion_depth_mm": ins.get("insertion_depth_mm"),
            "max_force_N": ins.get("max_force_N"),
            "observer_rms_error_N": ins.get("observer_rms_error_N"),
        })
    for st in STAGES:
        manifest = run_dir / st / "manifest.json"
        if manifest.exists():
            out["stage_s"][st] = json.loads(manifest.read_text()).get("duration_s")
    return out


def run_one(seed: int, backend: str, args) -> dict:
    run_dir = args.run_root / backend / f"seed_{seed:02d}"
    cmd = [sys.executable, "-m", "peghole_cli.cli", "run", "-c", args.config, "--run-dir",
           str(run_dir), "--set", f"scene.seed={seed}", "--set", f"backend.kind={backend}"]
    for ov in args.overrides:
        cmd += ["--set", ov]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    row: dict = {"seed": seed, "backend": backend, "exit_code": proc.returncode,
                 "wall_s": round(time.perf_counter() - t0, 1)}
    row.update(row_of(run_dir))
    row["wall_s_stages"] = round(sum(v for v in row["stage_s"].values() if v), 1)
    if proc.returncode not in (0, 1):
        row["error"] = (proc.stderr.strip().splitlines() or ["?"])[-1]
    return row


def _median(values) -> float | None:
    v = [x for x in values if isinstance(x, (int, float))]
    return float(np.median(v)) if v else None


def _max(values) -> float | None:
    v = [x for x in values if isinstance(x, (int, float))]
    return float(max(v)) if v else None


def totals(rows: list[dict], backend: str) -> dict:
    mine = [r for r in rows if r["backend"] == backend]
    return {
        "n": len(mine),
        "success": sum(1 for r in mine if r.get("success") is True),
        "hole_position_error_mm_median": _median(r.get("hole_position_error_mm") for r in mine),
        "hole_position_error_mm_max": _max(r.get("hole_position_error_mm") for r in mine),
        "hole_axis_error_deg_max": _max(r.get("hole_axis_error_deg") for r in mine),
        "merge_error_mm_median": _median(r.get("merge_error_mm_mean") for r in mine),
        "merge_error_mm_max": _max(r.get("merge_error_mm_mean") for r in mine),
        "max_force_N_max": _max(r.get("max_force_N") for r in mine),
        "observer_rms_error_N_median": _median(r.get("observer_rms_error_N") for r in mine),
        "observer_rms_error_N_max": _max(r.get("observer_rms_error_N") for r in mine),
        "wall_s_median": _median(r.get("wall_s_stages") for r in mine),
        "stage_s_median": {st: _median(r.get("stage_s", {}).get(st) for r in mine)
                           for st in STAGES},
    }


COLUMNS = (("success", "ok", "s"), ("hole_position_error_mm", "hole pos mm", ".3f"),
           ("hole_axis_error_deg", "axis °", ".3f"), ("merge_error_mm_mean", "merge mm", ".3f"),
           ("max_force_N", "peak F N", ".2f"), ("observer_rms_error_N", "obs RMS N", ".2f"),
           ("insertion_depth_mm", "depth mm", ".2f"), ("wall_s_stages", "stages s", ".0f"))


def _cell(v, spec: str) -> str:
    if v is None:
        return "–"
    return str(v) if spec == "s" else fmt(v, spec)


def markdown(rows: list[dict], backends: list[str]) -> str:
    head = ["seed"] + [f"{name} ({b})" for key, name, _ in COLUMNS for b in backends]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for seed in sorted({r["seed"] for r in rows}):
        by = {r["backend"]: r for r in rows if r["seed"] == seed}
        cells = [str(seed)]
        for key, _, spec in COLUMNS:
            cells += [_cell(by.get(b, {}).get(key), spec) for b in backends]
        lines.append("| " + " | ".join(cells) + " |")
    lines += ["", "| | " + " | ".join(backends) + " |", "|---|" + "---|" * len(backends)]
    tot = {b: totals(rows, b) for b in backends}
    for key, name, spec in (
            ("success", "seated", "d"),
            ("hole_position_error_mm_median", "target hole error, median mm", ".3f"),
            ("hole_position_error_mm_max", "target hole error, max mm", ".3f"),
            ("hole_axis_error_deg_max", "target axis error, max °", ".3f"),
            ("merge_error_mm_median", "merge error, median mm", ".3f"),
            ("merge_error_mm_max", "merge error, max mm", ".3f"),
            ("max_force_N_max", "peak true peg force, max N", ".2f"),
            ("observer_rms_error_N_median", "observer RMS, median N", ".2f"),
            ("observer_rms_error_N_max", "observer RMS, max N", ".2f"),
            ("wall_s_median", "wall time per run (stages), median s", ".1f")):
        cells = []
        for b in backends:
            v = tot[b][key]
            cells.append(f"{v}/{tot[b]['n']}" if key == "success" else _cell(v, spec))
        lines.append(f"| {name} | " + " | ".join(cells) + " |")
    for st in STAGES:
        lines.append(f"| {st} median s | " + " | ".join(
            _cell(tot[b]["stage_s_median"][st], ".1f") for b in backends) + " |")
    return "\n".join(lines) + "\n"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("--backends", default="mujoco,pybullet")
    ap.add_argument("-c", "--config", default="configs/default.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--run-root", type=Path, default=ROOT / "runs" / "compare")
    ap.add_argument("--out", type=Path, default=ROOT / ".bench" / "compare_backends")
    ap.add_argument("--report", action="store_true", help="only tabulate existing run dirs")
    args = ap.parse_args()
    backends = [b.strip() for b in args.backends.split(",") if b.strip()]
    if args.seeds < 1 or not backends:
        print("error: --seeds must be >= 1 and --backends must name at least one backend",
              file=sys.stderr)
        return 2
    args.out.parent.mkdir(parents=True, exist_ok=True)
    rows: list[dict] = []
    t0 = time.perf_counter()
    if args.report:
        for seed in range(args.first, args.first + args.seeds):
            for b in backends:
                run_dir = args.run_root / b / f"seed_{seed:02d}"
                if (run_dir / "summary.json").exists():
                    row = {"seed": seed, "backend": b, **row_of(run_dir)}
                    row["wall_s_stages"] = round(sum(v for v in row["stage_s"].values() if v), 1)
                    rows.append(row)
        args.out.with_suffix(".json").write_text(json.dumps(
            {"rows": rows, "totals": {x: totals(rows, x) for x in backends}}, indent=2))
        args.out.with_suffix(".md").write_text(markdown(rows, backends))
        print(markdown(rows, backends))
        return 0 if rows and all(r.get("success") is True for r in rows) else 1
    for seed in range(args.first, args.first + args.seeds):
        for b in backends:
            r = run_one(seed, b, args)
            rows.append(r)
            print(f"seed {seed:>2} {b:>9}: success={r.get('success')} "
                  f"hole={fmt(r.get('hole_position_error_mm'), '.3f')} mm "
                  f"merge={fmt(r.get('merge_error_mm_mean'), '.3f')} mm "
                  f"F={fmt(r.get('max_force_N'), '.2f')} N "
                  f"obs={fmt(r.get('observer_rms_error_N'), '.2f')} N wall={r['wall_s']:.0f} s "
                  f"(stages {r['wall_s_stages']:.0f} s)"
                  + (f"  {r['error']}" if "error" in r else ""), flush=True)
            args.out.with_suffix(".json").write_text(json.dumps(
                {"rows": rows, "totals": {x: totals(rows, x) for x in backends},
                 "wall_s": time.perf_counter() - t0}, indent=2))
            args.out.with_suffix(".md").write_text(markdown(rows, backends))
    print(markdown(rows, backends))
    ok = all(r.get("success") is True for r in rows)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
