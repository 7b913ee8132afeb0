"""The approach and insert stages over a sweep of plant perturbations (issue 20, item 1): is the
insertion robust to model error?

    python tools/perturbation_sweep.py [--trials 20] [--cell-start 1000] [--seed 0]
        [-c configs/default.yaml] [--set key=value ...] [--holes RUN_DIR/localize]
        [--out /work/scratch/ctrl/pert.json]

Trial *i* is the cell ``scene.cell_seed = CELL_START + i`` of placement ``--seed``: the plant's
link masses, friction and load drawn from ``backend.perturbation`` (by default the issue's
bounds: link masses ±10 %, friction ±30 %, payload ±0.2 kg, uniform), on the MuJoCo backend.
Each trial runs the approach stage and the insert stage (`stages.approach`, `stages.insert`)
in a fresh backend, as a resumed run dir would, on the hole frames of ``--holes`` (a finished
run's ``localize`` folder) or, without it, on the simulator's true hole frames (this tool is a
measurement: that isolates the controller from the localisation); ``faults:`` in the config
(``--set faults.robot.tau_bias_Nm=...``) wraps the backend as the pipeline does.  Prints one
row per trial and the summary (successes with their Wilson interval, observer RMS error, peak
true peg force, what the tare found) and writes the rows as JSON.  The camera mount error does
not reach these stages; the whole pipeline with it is ``peghole sweep --cell-seed trial``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

ISSUE_PERTURBATION = {"enabled": True, "distribution": "uniform", "link_mass_rel": 0.10,
                      "friction_rel": 0.30, "load_mass_spread_kg": 0.2,
                      "camera_mount_mm": 2.0, "camera_mount_deg": 1.0}


def _holes_doc(gt) -> dict:
    holes = [{"index": i, "p_base_m": h.T_base_hole[:3, 3].tolist(),
              "a_base": h.T_base_hole[:3, 2].tolist(), "T_base_hole": h.T_base_hole.tolist(),
              "uncertainty_mm": 0.0} for i, h in enumerate(gt.holes)]
    return {"target": 0, "holes": holes}


def trial(config, holes_dir: Path | None, work: Path) -> dict:
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli import faults
    from peghole_cli.stages import approach, insert
    from peghole_cli.stages.context import Progress, StageContext

    sim = MujocoBackend(config)
    dyn = sim.scene.plant_dynamics
    b = faults.wrap(sim, config)  # `faults:` (e.g. a torque-sensor bias), if configured
    try:
        loc = work / "localize"
        if holes_dir is not None:
            shutil.copytree(holes_dir, loc)
        else:
            loc.mkdir(parents=True)
            (loc / "holes.json").write_text(json.dumps(_holes_doc(b.ground_truth())))
        inputs = {"localize": loc, "approach": work / "approach"}

        def ctx(name: str) -> StageContext:
            (work / name).mkdir(exist_ok=True)
            return StageContext(name, config, work / name, inputs, lambda: b,
                                Progress(quiet=True))

        m_app = approach.run(ctx("approach"))
        m = insert.run(ctx("insert"))
    finally:
        b.close()
    row = {k: m.get(k) for k in ("success", "reflex", "insertion_depth_mm", "max_force_N",
                                 "max_tool_force_N", "observer_rms_error_N", "tare_force_N",
                                 "tare_equivalent_load_kg", "tare_force_change_N",
                                 "tare_samples", "tare_frozen_by_contact", "duration_s",
                                 "lateral_error_mm")}
    row["approach_converged"] = bool(m_app.get("converged"))
    row["plant_load_mass_kg"] = float(dyn.load_mass_kg)
    return row


def summary(rows: list[dict]) -> dict:
    from peghole_cli.sweep.report import wilson

    n, k = len(rows), sum(bool(r["success"]) for r in rows)

    def stats(key: str) -> dict:
        v = np.array([r[key] for r in rows if isinstance(r.get(key), (int, float))], float)
        if not len(v):
            return {}
        return {"median": float(np.median(v)), "p90": float(np.percentile(v, 90)),
                "max": float(v.max())}

    return {"n": n, "successes": k, "wilson95": list(wilson(k, n)) if n else None,
            "observer_rms_error_N": stats("observer_rms_error_N"),
            "max_force_N": stats("max_force_N"), "tare_force_N": stats("tare_force_N"),
            "failures": [r for r in rows if not r["success"]]}


def main() -> int:
    from peghole_cli.config import load_config

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--cell-start", type=int, default=1000)
    ap.add_argument("--seed", type=int, default=0, help="placement seed (scene.seed)")
    ap.add_argument("-c", "--config", default=str(ROOT / "configs" / "default.yaml"))
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    ap.add_argument("--holes", type=Path, default=None)
    ap.add_argument("--nominal", action="store_true", help="no perturbation (the baseline)")
    ap.add_argument("--out", type=Path, default=Path("/work/scratch/ctrl/pert.json"))
    args = ap.parse_args()
    pert = {"enabled": False} if args.nominal else ISSUE_PERTURBATION
    sets = [f"backend.perturbation.{k}={v}" for k, v in pert.items()] + list(args.overrides)
    rows: list[dict] = []
    if args.out.exists():  # resume: trials already measured with the same settings
        old = json.loads(args.out.read_text())
        if old.get("sets") == sets and old.get("seed") == args.seed:
            rows = old["rows"]
    done = {r["cell_seed"] for r in rows}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    for i in range(args.trials):
        cell = args.cell_start + i
        if cell in done:
            continue
        cfg = load_config(args.config, sets + [f"scene.seed={args.seed}",
                                               f"scene.cell_seed={cell}"])
        t0 = time.time()
        with tempfile.TemporaryDirectory() as tmp:
            row = trial(cfg, args.holes, Path(tmp))
        row["cell_seed"], row["wall_s"] = cell, time.time() - t0
        rows.append(row)
        print(f"cell {cell}: success={row['success']} rms={row['observer_rms_error_N']:.3f} N "
              f"peak={row['max_force_N']:.2f} N tare={row.get('tare_force_N')} "
              f"load={row.get('plant_load_mass_kg')} reflex={row['reflex']!r} "
              f"({row['wall_s']:.0f} s)", flush=True)
        args.out.write_text(json.dumps({"sets": sets, "seed": args.seed, "rows": rows,
                                        "summary": summary(rows)}, indent=1, default=float))
    s = summary(rows)
    print(json.dumps({k: v for k, v in s.items() if k != "failures"}, default=float))
    args.out.write_text(json.dumps({"sets": sets, "seed": args.seed, "rows": rows,
                                    "summary": s}, indent=1, default=float))
    return 0


if __name__ == "__main__":
    sys.exit(main())
