"""Each fault of the fault layer (`peghole_cli.faults`) on the MuJoCo cell: its outcome and the
peak TRUE peg force (the simulator's contact wrench, never seen by the controller).

Robot faults: the approach and insert stages from hole frames taken from the ground truth (the
vision stages are not what these faults test), one run per row.  Camera faults: `capture_at` at
``--views`` views, as the scan stage visits them.  Prints a Markdown table and writes JSON.

    MUJOCO_GL=egl .venv/bin/python tools/fault_table.py [--seed 3] [--out fault_table.json]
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

from backends.mujoco.backend import MujocoBackend  # noqa: E402
from peghole_cli import faults  # noqa: E402
from peghole_cli.config import Config  # noqa: E402
from peghole_cli.errors import TaskFailed  # noqa: E402
from peghole_cli.interfaces import ControlException  # noqa: E402
from peghole_cli.planning.capture import capture_at  # noqa: E402
from peghole_cli.stages.context import Progress, StageContext  # noqa: E402


def holes_doc(gt, lateral_error_m: float) -> dict:
    """holes.json from the true hole frames, each moved sideways by ``lateral_error_m`` (a
    localisation error: the peg meets the rim, so there is a contact force to measure)."""
    holes = []
    for i, h in enumerate(gt.holes):
        T = h.T_base_hole.copy()
        T[:3, 3] += lateral_error_m * T[:3, 0]
        holes.append({"index": i, "id": i, "p_base_m": T[:3, 3].tolist(),
                      "a_base": T[:3, 2].tolist(), "T_base_hole": T.tolist(),
                      "uncertainty_mm": 0.0})
    return {"target": 0, "holes": holes}


def robot_row(seed: int, fault: dict, root: Path, lateral_error_m: float) -> dict:
    from peghole_cli.stages import approach, insert

    cfg = Config.model_validate({"scene": {"seed": seed}, "faults": fault})
    inner = MujocoBackend(cfg)
    b = faults.FaultyBackend(inner, cfg)  # also without faults: it counts the motions
    (root / "localize").mkdir(parents=True, exist_ok=True)
    (root / "localize" / "holes.json").write_text(json.dumps(holes_doc(inner.ground_truth(),
                                                                       lateral_error_m)))
    inputs = {"localize": root / "localize", "approach": root / "approach"}

    def ctx(name: str) -> StageContext:
        out = root / name
        out.mkdir(exist_ok=True)
        return StageContext(name, cfg, out, inputs, lambda: b, Progress(quiet=True))

    row: dict = {"fault": fault, "lateral_error_mm": lateral_error_m * 1e3}
    t0 = time.perf_counter()
    try:
        m = approach.run(ctx("approach"))
        row["approach_motions"] = getattr(b.robot, "motions", None)
        m = insert.run(ctx("insert"))
        stopped = f"stopped: {m['reflex'] or 'not seated'}"
        row.update(outcome="succeeded" if m["success"] else stopped,
                   max_force_N=m["max_force_N"], max_force_N_estimated=m["max_force_N_estimated"],
                   depth_mm=m["insertion_depth_mm"], observer_rms_N=m.get("observer_rms_error_N"))
    except ControlException as exc:
        row.update(outcome=f"stopped: {exc.reason}", stage="approach", max_force_N=0.0)
    finally:
        b.close()
    row["missed_periods"] = getattr(b.robot, "missed", 0)
    row["wall_s"] = time.perf_counter() - t0
    return row


def camera_row(seed: int, fault: dict, n_views: int) -> dict:
    cfg = Config.model_validate({"scene": {"seed": seed}, "faults": fault})
    b = faults.wrap(MujocoBackend(cfg), cfg)
    warned: list[str] = []
    q0 = b.robot.read_once().q
    ok = 0
    outcome = "recovered"
    try:
        for k in range(n_views):
            q = q0 + 0.05 * np.sin(np.arange(7) + k)
            capture_at(b.robot, b.camera, q, speed_scale=0.5, settle_s=0.05, warn=warned.append)
            ok += 1
    except TaskFailed as exc:
        outcome = f"stopped: {exc}"
    finally:
        b.close()
    return {"fault": fault, "outcome": outcome, "views_captured": ok,
            "captures": getattr(b.camera, "captures", 0), "recaptures": len(warned)}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--views", type=int, default=8)
    ap.add_argument("--out", type=Path, default=Path("fault_table.json"))
    ap.add_argument("--only", choices=("robot", "camera"), default=None)
    ap.add_argument("--lateral-error-mm", type=float, default=0.5,
                    help="error of the hole frames given to the approach (a rim contact)")
    args = ap.parse_args()
    rows: list[dict] = []
    if args.only != "robot":
        camera_faults: tuple[dict, ...] = ({"camera": {"drop_probability": 0.3}},
                      {"camera": {"stale_probability": 0.3}},
                      {"camera": {"occlude_probability": 0.3}},
                      {"camera": {"disconnect_after_captures": 3}})
        for fault in camera_faults:
            rows.append(camera_row(args.seed, fault, args.views))
            print(json.dumps(rows[-1]), flush=True)
    if args.only != "camera":
        with tempfile.TemporaryDirectory() as tmp:
            err = args.lateral_error_mm * 1e-3
            base = robot_row(args.seed, {}, Path(tmp) / "nominal", err)
            rows.append(base)
            print(json.dumps(rows[-1]), flush=True)
            n_app = base.get("approach_motions") or 1
            robot_faults: tuple[dict, ...] = (
                    {"robot": {"tau_bias_Nm": [0.3] * 7, "tau_noise_Nm": 0.1}},
                    {"robot": {"late_probability": 0.05}},
                    {"robot": {"lost_probability": 0.05}},
                    {"robot": {"reflex_motion": n_app + 1, "reflex_at_s": 1.0}},
                    {"robot": {"late_probability": 1.0}})
            for i, fault in enumerate(robot_faults):
                rows.append(robot_row(args.seed, fault, Path(tmp) / f"r{i}", err))
                print(json.dumps(rows[-1]), flush=True)
    args.out.write_text(json.dumps(rows, indent=2) + "\n")
    print("\n| fault | outcome | peak true peg force [N] |\n|---|---|---|")
    for r in rows:
        force = r.get("max_force_N")
        print(f"| `{json.dumps(r['fault'])}` | {r['outcome']} | "
              f"{'-' if force is None else f'{force:.1f}'} |")


if __name__ == "__main__":
    main()
