"""The whole pipeline over seeded random workpiece placements: the success table.

    python tools/run_placements.py [--seeds 20] [--first 0] [-c configs/default.yaml]
                                   [--set key=value ...] [--out .bench/placements.json]

Each seed is a new world (placement within ±40 mm / ±15°, speckle, noise) run end to end by
``peghole run`` in ``runs/placements/seed_XX`` — vision included: nothing comes from ground truth
but the metrics.  Prints one row per seed (target hole, its localisation errors, insertion result,
peak true contact force) and the totals; writes them as JSON.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_seed(seed: int, config: str, overrides: list[str], run_root: Path) -> dict:
    run_dir = run_root / f"seed_{seed:02d}"
    cmd = [sys.executable, "-m", "peghole_cli.cli", "run", "-c", config, "--run-dir", str(run_dir),
           "--set", f"scene.seed={seed}"]
    for ov in overrides:
        cmd += ["--set", ov]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    row: dict = {"seed": seed, "exit_code": proc.returncode, "wall_s": round(wall, 1)}
    summary_path = run_dir / "summary.json"
    if summary_path.exists():
        stages = json.loads(summary_path.read_text())["stages"]
        loc = stages.get("localize", {})
        ins = stages.get("insert", {})
        target = loc.get("target_hole")
        row.update({
            "target_hole": target,
            "hole_position_error_mm": _at(loc.get("hole_position_error_mm"), target),
            "hole_lateral_error_mm": _at(loc.get("hole_lateral_error_mm"), target),
            "hole_axis_error_deg": _at(loc.get("hole_axis_error_deg"), target),
            "success": ins.get("success"),
            "insertion_depth_mm": ins.get("insertion_depth_mm"),
            "max_force_N": ins.get("max_force_N"),
            "duration_s": ins.get("duration_s"),
        })
    if proc.returncode not in (0, 1):
        row["error"] = (proc.stderr.strip().splitlines() or ["?"])[-1]
    return row


def _at(values, i):
    if isinstance(values, list) and isinstance(i, int) and 0 <= i < len(values):
        return values[i]
    return values if not isinstance(values, list) else None


def fmt(v, spec: str) -> str:
    return format(v, spec) if isinstance(v, (int, float)) and not isinstance(v, bool) else str(v)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("-c", "--config", default="configs/default.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--run-root", type=Path, default=ROOT / "runs" / "placements")
    ap.add_argument("--out", type=Path, default=ROOT / ".bench" / "placements.json")
    args = ap.parse_args()
    rows = []
    print(f"{'seed':>4} {'hole':>4} {'pos mm':>7} {'lat mm':>7} {'axis °':>7} {'ok':>5} "
          f"{'depth mm':>8} {'Fmax N':>7} {'wall s':>7}")
    for seed in range(args.first, args.first + args.seeds):
        r = run_seed(seed, args.config, args.overrides, args.run_root)
        rows.append(r)
        print(f"{seed:>4} {fmt(r.get('target_hole'), '>4')} "
              f"{fmt(r.get('hole_position_error_mm'), '7.3f')} "
              f"{fmt(r.get('hole_lateral_error_mm'), '7.3f')} "
              f"{fmt(r.get('hole_axis_error_deg'), '7.3f')} {str(r.get('success')):>5} "
              f"{fmt(r.get('insertion_depth_mm'), '8.2f')} {fmt(r.get('max_force_N'), '7.2f')} "
              f"{r['wall_s']:>7.1f}" + (f"  {r['error']}" if "error" in r else ""), flush=True)
    ok = sum(1 for r in rows if r.get("success") is True)
    print(f"success: {ok}/{len(rows)}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows, "success": ok, "n": len(rows)}, indent=2))
    return 0 if ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
