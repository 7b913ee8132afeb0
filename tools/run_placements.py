"""The whole pipeline over seeded random workpiece placements (on `peghole sweep`): the success
table.

    python tools/run_placements.py [--seeds 20] [--first 0] [-c configs/default.yaml]
                                   [--set key=value ...] [--workers 1] [--executor local|ray]
                                   [--run-root runs/placements] [--out .bench/placements.json]

Each seed is a new world (placement within ±40 mm / ±15°, speckle, noise) run end to end as one
trial of ``peghole sweep`` in ``RUN_ROOT/trial-NNNN`` — vision included: nothing comes from ground
truth but the metrics.  Running it again resumes (finished seeds are skipped).  Prints one row
per seed (target hole, its localisation errors, insertion result, peak true contact force), the
sweep's summary (success rate with its Wilson interval), and writes the rows as JSON.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def fmt(v, spec: str) -> str:
    return format(v, spec) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def main() -> int:
    from peghole_cli.cli import main as peghole

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=20)
    ap.add_argument("--first", type=int, default=0)
    ap.add_argument("-c", "--config", default="configs/default.yaml")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--workers", type=int, default=1)
    ap.add_argument("--executor", default="local", choices=("local", "ray"))
    ap.add_argument("--run-root", type=Path, default=ROOT / "runs" / "placements")
    ap.add_argument("--out", type=Path, default=ROOT / ".bench" / "placements.json")
    args = ap.parse_args()
    argv = ["sweep", "-c", args.config, "--trials", str(args.seeds), "--seed-start",
            str(args.first), "--workers", str(args.workers), "--executor", args.executor,
            "--out", str(args.run_root)]
    for ov in args.overrides:
        argv += ["--set", ov]
    rc = peghole(argv)
    if rc not in (0, 1):
        return rc
    results = sorted(args.run_root.glob("trial-*/sweep_result.json"))
    rows = [json.loads(p.read_text()) for p in results]
    rows = [r for r in rows if args.first <= r["seed"] < args.first + args.seeds]
    print(f"{'seed':>4} {'hole':>4} {'pos mm':>7} {'lat mm':>7} {'axis °':>7} {'ok':>5} "
          f"{'depth mm':>8} {'Fmax N':>7} {'wall s':>7}  category")
    for r in rows:
        print(f"{r['seed']:>4} {fmt(r.get('target_hole'), '>4')} "
              f"{fmt(r.get('hole_position_error_mm'), '7.3f')} "
              f"{fmt(r.get('target_lateral_error_mm'), '7.3f')} "
              f"{fmt(r.get('hole_axis_error_deg'), '7.3f')} {str(r['success']):>5} "
              f"{fmt(r.get('insertion_depth_mm'), '8.2f')} "
              f"{fmt(r.get('peak_peg_force_N'), '7.2f')} "
              f"{fmt(r.get('wall_trial_s'), '7.1f')}  {r['category'] or 'ok'}")
    ok = sum(1 for r in rows if r["success"])
    print(f"success: {ok}/{len(rows)}")
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({"rows": rows, "success": ok, "n": len(rows)}, indent=2))
    return 0 if ok == len(rows) else 1


if __name__ == "__main__":
    sys.exit(main())
