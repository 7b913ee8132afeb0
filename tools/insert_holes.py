"""Approach and insert into every hole of finished runs, from their own localization.

    python tools/insert_holes.py RUN_DIR... [--target all|best|N] [--set key=value ...]
                                 [--out-root /tmp/insert-holes] [--json FILE]

For each RUN_DIR (a finished simulated run: ``config.yaml`` and ``localize/holes.json``), builds
a fresh simulated world of that run's config (same seed: the same placement), runs the
approach and insert stages with ``localize.target_hole`` = ``--target`` into
``OUT_ROOT/<run name>``, and prints per hole: seated or not (and why), the lateral error of
the seated peg against the true hole, the peak true contact force on the peg, the localization's
stated uncertainty, and the wall-clock time the hole took (withdrawal and approach included).
The vision stages are not rerun: this measures inserting into each localized hole.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def fmt(v, spec: str) -> str:
    return format(v, spec) if isinstance(v, (int, float)) and not isinstance(v, bool) else "-"


def run_one(run_dir: Path, out: Path, target: str, overrides: list[str]) -> dict:
    from peghole_cli.config import load_config
    from peghole_cli.registry import backend_class
    from peghole_cli.stages import approach, insert
    from peghole_cli.stages.context import Progress, StageContext

    cfg = load_config(run_dir / "config.yaml", [f"localize.target_hole={target}", *overrides])
    if out.exists():
        shutil.rmtree(out)
    shutil.copytree(run_dir / "localize", out / "localize")
    inputs = {"localize": out / "localize", "approach": out / "approach"}
    backend = backend_class(cfg.backend.kind)(cfg)
    tic = time.perf_counter()
    try:
        metrics = {}
        for name, stage in (("approach", approach), ("insert", insert)):
            (out / name).mkdir(exist_ok=True)
            ctx = StageContext(name, cfg, out / name, inputs, lambda: backend, Progress())
            metrics[name] = stage.run(ctx)
    finally:
        backend.close()
    return {"run": str(run_dir), "seed": cfg.scene.seed, "wall_s": time.perf_counter() - tic,
            "success": metrics["insert"]["success"], "per_hole": metrics["insert"]["per_hole"]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--target", default="all")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--out-root", type=Path, default=Path("/tmp/insert-holes"))
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    rows = []
    print(f"{'seed':>5} {'hole':>4} {'seated':>6} {'lat_mm':>7} {'sigma_mm':>8} {'peak_N':>7} "
          f"{'est_N':>6} {'wall_s':>6}  reason")
    for run_dir in a.runs:
        r = run_one(run_dir, a.out_root / run_dir.name, a.target, a.overrides)
        rows.append(r)
        for h in r["per_hole"]:
            print(f"{r['seed']:>5} {h['hole_id']:>4} {'yes' if h['success'] else 'no':>6} "
                  f"{fmt(h.get('lateral_error_mm'), '7.3f')} "
                  f"{fmt(h.get('sigma_lateral_mm'), '8.3f')} {fmt(h.get('max_force_N'), '7.1f')} "
                  f"{fmt(h.get('max_force_N_estimated'), '6.1f')} {fmt(h.get('wall_s'), '6.1f')}"
                  f"  {h.get('reason', '')}", flush=True)
    holes = [h for r in rows for h in r["per_hole"]]
    print(f"holes seated: {sum(h['success'] for h in holes)} of {len(holes)}; runs with every "
          f"hole seated: {sum(r['success'] for r in rows)} of {len(rows)}")
    if a.json:
        a.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
