"""One trial in a worker process: seed the shared calibration, run the stages, judge the outcome.

Everything here runs where the executor puts it (a local worker process or a Ray worker) and
takes and returns plain data.  A trial never raises: a crash is a result with its reason.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import yaml

RESULT = "sweep_result.json"
LOG = "sweep.log"

# What a user can act on when a stage raised: the stage names the part of the cell to look at.
STAGE_CATEGORY = {"calibrate": "calibration", "scan": "scan", "detect": "detection",
                  "reconstruct": "reconstruction", "localize": "localization",
                  "approach": "approach", "insert": "insertion:reflex"}


def _domain_error(exc: BaseException) -> bool:
    """peghole's own typed failures (bad input, task failed, a robot reflex) against bugs."""
    from peghole_cli.errors import TaskFailed, UserError
    from peghole_cli.interfaces import CameraException, FrankaException

    return isinstance(exc, (UserError, TaskFailed, FrankaException, CameraException))


def categorize(stages: dict[str, dict], targets: list[str], failed_stage: str | None,
               error: BaseException | None, config) -> str:
    """'' for a success, else one of: calibration, scan, detection, reconstruction,
    localization, localization:refused, approach, insertion:{jam,false_seat,reflex,timeout},
    crash, incomplete."""
    if error is not None:
        if not _domain_error(error):
            return "crash"
        return STAGE_CATEGORY.get(failed_stage or "", "crash")
    if failed_stage is not None:
        return "incomplete"
    for name in targets:
        if name != "insert" and stages.get(name, {}).get("success") is False:
            return STAGE_CATEGORY[name]
    if "insert" not in targets:
        return ""
    ins = stages.get("insert", {})
    if ins.get("success") is True:
        return ""
    loc = stages.get("localize", {})
    lat = target_value(loc, "hole_lateral_error_mm")
    per = ins.get("per_hole")
    bad = next((h for h in per if not h.get("success")), None) if isinstance(per, list) else None
    if isinstance(per, list) and len(per) > 1 and bad is not None:
        # Several holes (target_hole: all): the first hole not seated says what went wrong; the
        # scalars of ``ins`` are the first hole's, which may have seated.  A hole left out
        # after a withdrawal's reflex counts as that reflex.
        ins = {**bad, "reflex": bad.get("reflex") or bad.get("skipped") or ""}
        lat = bad.get("lateral_error_mm")
    if ins.get("refused"):
        # The insert stage judged the hole's stated uncertainty too large and never moved:
        # a localization outcome (nothing touched), not a jam.
        return "localization:refused"
    if lat is not None and lat > _clearance_mm(config):
        return "localization"  # the hole frame was off by more than the radial clearance
    if stages.get("approach", {}).get("converged") is False:
        return "approach"
    reflex = str(ins.get("reflex") or "")
    if reflex.startswith("timeout"):
        return "insertion:timeout"
    if reflex:
        return "insertion:reflex"
    seat_mm = 1e3 * (config.scene.peg.length_m - config.insert.seat_tolerance_m)
    if (ins.get("insertion_depth_mm_estimated") or 0.0) >= seat_mm:
        return "insertion:false_seat"  # the controller saw the seat, the truth says short
    return "insertion:jam"


def _clearance_mm(config) -> float:
    """The radial clearance between peg and hole [mm]."""
    return 0.5e3 * (config.scene.workpiece.hole_diameter_m - config.scene.peg.diameter_m)


def target_value(loc: dict, name: str):
    values, i = loc.get(name), loc.get("target_hole")
    if isinstance(values, list) and isinstance(i, int) and 0 <= i < len(values):
        return values[i]
    return None


def _num(value) -> float:
    return float(value) if isinstance(value, (int, float)) else float("nan")


def _max(values):
    return max(values) if isinstance(values, list) and values else None


def row_metrics(stages: dict[str, dict]) -> dict[str, Any]:
    loc, ins = stages.get("localize", {}), stages.get("insert", {})
    return {
        "target_hole": loc.get("target_hole"),
        "hole_position_error_mm": target_value(loc, "hole_position_error_mm"),
        "hole_axis_error_deg": target_value(loc, "hole_axis_error_deg"),
        "target_lateral_error_mm": target_value(loc, "hole_lateral_error_mm"),
        "hole_position_error_mm_max": _max(loc.get("hole_position_error_mm")),
        "hole_axis_error_deg_max": _max(loc.get("hole_axis_error_deg")),
        "insertion_depth_mm": ins.get("insertion_depth_mm"),
        "peak_peg_force_N": ins.get("max_force_N"),
        "observer_rms_error_N": ins.get("observer_rms_error_N"),
        "holes_requested": ins.get("holes_requested"),
        "holes_seated": ins.get("holes_seated"),
    }


# ---------------------------------------------------------------------- sharing a stage


def stage_verified(src_run: Path, stage: str, key: str) -> bool:
    """``src_run/stage`` has a manifest with this key and its files hash to it."""
    from peghole_cli.pipeline.runner import hash_outputs, read_manifest

    m = read_manifest(src_run / stage)
    return (m is not None and m.get("key") == key and not m.get("input_outputs")
            and hash_outputs(src_run / stage) == m.get("outputs"))


def seed_stage(src_run: Path, dst_run: Path, stage: str, key: str) -> bool:
    """Copy a verified input-free stage folder into a trial's run dir, atomically.

    The runner checks the copy again (key, output hashes) and skips the stage; nothing here
    makes a stage look current that the runner would not accept on its own."""
    if stage_verified(dst_run, stage, key):
        return True
    if not stage_verified(src_run, stage, key):
        return False
    dst_run.mkdir(parents=True, exist_ok=True)
    tmp = dst_run / f".tmp-{stage}"  # the runner's own temporary name: cleaned if we die here
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(src_run / stage, tmp)
    final, old = dst_run / stage, dst_run / f".old-{stage}"
    if final.exists():
        os.replace(final, old)
    os.replace(tmp, final)
    shutil.rmtree(old, ignore_errors=True)
    return True


# ---------------------------------------------------------------------- running


@contextlib.contextmanager
def _captured(path: Path):
    """The stage lines of a trial go to its own log, not to the sweep's terminal."""
    with open(path, "a", encoding="utf-8") as f:
        old = sys.stdout, sys.stderr
        sys.stdout = sys.stderr = f
        try:
            yield
        finally:
            sys.stdout, sys.stderr = old


def _write_json(path: Path, obj: dict) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=str) + "\n")
    os.replace(tmp, path)


def _execute(task: dict, run_dir: Path, targets: tuple[str, ...]):
    from peghole_cli.config import Config
    from peghole_cli.pipeline.session import Invocation, execute

    cfg = Config.model_validate(yaml.safe_load(task["config_yaml"]))
    cp = task.get("config_path")
    inv = Invocation(verb="run", targets=targets, config=cfg,
                     config_path=Path(cp) if cp else None, run_dir=run_dir,
                     overrides=tuple(task["overrides"]))
    return cfg, execute(inv)


def run_trial(task: dict) -> dict:
    """Run one trial; returns its result row (also written to RUN_DIR/sweep_result.json)."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from peghole_cli.config import Config
    from peghole_cli.pipeline.preflight import claim_run_dir
    from peghole_cli.pipeline.runner import digest, read_manifest

    t0 = time.perf_counter()
    run_dir = Path(task["run_dir"])
    try:
        claim_run_dir(run_dir)  # checked by the driver's preflight before any trial started
    except Exception as exc:  # noqa: BLE001
        return crash_row(task, f"run dir: {exc}")
    targets = tuple(task["targets"])
    shared = False
    if task.get("shared_dir"):
        shared = seed_stage(Path(task["shared_dir"]), run_dir, "calibrate", task["calibrate_key"])
    error: BaseException | None = None
    tb = ""
    outcomes: dict[str, dict] = {}
    with _captured(run_dir / LOG):
        print(f"== sweep trial {task['name']} (seed {task['seed']}) {time.strftime('%F %T')}")
        try:
            _, result = _execute(task, run_dir, targets)
            outcomes = {o.name: {"action": o.action, "duration_s": o.duration_s}
                        for o in result.outcomes}
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001 - a crashed trial is a result, not the end
            error = exc
            tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
            print(tb)
    cfg = Config.model_validate(yaml.safe_load(task["config_yaml"]))
    summary = {}
    with contextlib.suppress(OSError, ValueError):
        summary = json.loads((run_dir / "summary.json").read_text())
    stages = summary.get("stages", {})
    failed_stage = next((s for s in targets if s not in stages), None)
    category = categorize(stages, list(targets), failed_stage, error, cfg)
    if error is not None:
        reason = f"{failed_stage}: {type(error).__name__}: {error}".splitlines()[0][:300]
    elif category:
        ins = stages.get("insert", {})
        reason = str(ins.get("failure") or ins.get("refused") or ins.get("reflex") or "") or (
            f"insertion depth {_num(ins.get('insertion_depth_mm')):.2f} mm"
            if "insert" in stages else f"{failed_stage or '?'} did not succeed")
    else:
        reason = ""
    row: dict[str, Any] = {
        "trial": task["index"], "name": task["name"], "seed": task["seed"],
        "cell_seed": task.get("cell_seed"), "values": task["values"],
        "success": category == "", "category": category,
        "failed_stage": failed_stage if category else "", "reason": reason,
        "calibration_shared": shared, "run_dir": str(run_dir), "digest": task["digest"],
        **row_metrics(stages),
        "wall_s": {s: round(float((read_manifest(run_dir / s) or {}).get("duration_s", 0.0)), 3)
                   for s in targets},
        "ran": {s: o["action"] for s, o in outcomes.items()},
        # What each stage produced (sha256 of its manifest's output hashes): equal digests are
        # bit-identical results, whichever executor or host ran the trial.
        "output_digests": {s: digest(m.get("outputs"))[:16] for s in targets
                           if (m := read_manifest(run_dir / s)) is not None},
        "wall_trial_s": round(time.perf_counter() - t0, 3),
        "host": os.uname().nodename, "pid": os.getpid(),
    }
    if tb:
        row["traceback_tail"] = tb.strip().splitlines()[-1][:300]
    _write_json(run_dir / RESULT, row)
    return row


def run_shared_calibration(task: dict) -> dict:
    """Calibrate once into ``task['run_dir']`` (DIR/_shared/calibrate-<key>) for its group."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    from peghole_cli.pipeline.preflight import check_run_dir, claim_run_dir

    run_dir = Path(task["run_dir"])
    t0 = time.perf_counter()
    error = ""
    try:
        check_run_dir(run_dir, ("calibrate",))
        claim_run_dir(run_dir)
    except Exception as exc:  # noqa: BLE001 - then its trials calibrate themselves
        return {"key": task["calibrate_key"], "ok": False, "error": str(exc), "wall_s": 0.0,
                "run_dir": str(run_dir)}
    with _captured(run_dir / LOG):
        try:
            _execute(task, run_dir, ("calibrate",))
        except (KeyboardInterrupt, SystemExit):
            raise
        except BaseException as exc:  # noqa: BLE001 - its trials then calibrate themselves
            error = f"{type(exc).__name__}: {exc}".splitlines()[0][:300]
            traceback.print_exc()
    ok = stage_verified(run_dir, "calibrate", task["calibrate_key"])
    return {"key": task["calibrate_key"], "ok": ok, "error": error,
            "wall_s": round(time.perf_counter() - t0, 3), "run_dir": str(run_dir)}


SHARED_CALIBRATION = "shared_calibration"


def run_task(task: dict) -> dict:
    """What an executor runs: a shared calibration or a trial."""
    if task.get("kind") == SHARED_CALIBRATION:
        return run_shared_calibration(task)
    return run_trial(task)


def crash_row(task: dict, reason: str) -> dict:
    """The row of a trial whose worker died (segfault, out of memory, a lost node)."""
    row = {"trial": task["index"], "name": task["name"], "seed": task["seed"],
           "cell_seed": task.get("cell_seed"), "values": task["values"], "success": False,
           "category": "crash", "failed_stage": "",
           "reason": reason[:300], "calibration_shared": False, "run_dir": task["run_dir"],
           "digest": task["digest"], **row_metrics({}), "wall_s": {}, "ran": {},
           "wall_trial_s": 0.0}
    with contextlib.suppress(OSError):
        _write_json(Path(task["run_dir"]) / RESULT, row)
    return row
