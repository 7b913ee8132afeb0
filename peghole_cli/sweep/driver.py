"""The sweep's driver: plan and validate every trial, resume, share calibrations, run, report."""

from __future__ import annotations

import json
import sys
import time
from collections import defaultdict

from peghole_cli.errors import UserError
from peghole_cli.pipeline.graph import STAGE_NAMES
from peghole_cli.sweep import report
from peghole_cli.sweep.executors import make_executor
from peghole_cli.sweep.spec import SweepSpec, TrialPlan, plan_trials
from peghole_cli.sweep.trial import (
    RESULT,
    SHARED_CALIBRATION,
    crash_row,
    run_task,
    stage_verified,
)

SHARED = "_shared"


def _finished(plan: TrialPlan, retry_failed: bool) -> dict | None:
    """The stored result of a trial that already ran with this very config."""
    try:
        row = json.loads((plan.run_dir / RESULT).read_text())
    except (OSError, ValueError):
        return None
    if row.get("digest") != plan.digest:
        return None
    if retry_failed and not row.get("success"):
        return None
    return row


def _calibrate_key(plan: TrialPlan) -> str:
    from peghole_cli.pipeline.runner import Runner

    return Runner(plan.config, plan.run_dir).key("calibrate")


class ProgressLine:
    """One line per finished trial (redrawn in place on a terminal): count, running success
    rate, elapsed time and ETA."""

    def __init__(self, total: int, done: int, ok: int, stream=None):
        self.total, self.done, self.ok = total, done, ok
        self.start_done = done
        self.t0 = time.perf_counter()
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()

    def update(self, row: dict) -> None:
        self.done += 1
        self.ok += bool(row["success"])
        el = time.perf_counter() - self.t0
        ran = self.done - self.start_done
        eta = el / ran * (self.total - self.done) if ran else 0.0
        rate = 100.0 * self.ok / self.done
        tag = "ok" if row["success"] else row["category"]
        line = (f"[{self.done:>{len(str(self.total))}}/{self.total}] {self.ok} ok, "
                f"{self.done - self.ok} failed ({rate:.1f} % success)  elapsed {_hms(el)}  "
                f"ETA {_hms(eta)}  | trial {row['trial']} seed {row['seed']}: {tag}")
        self.stream.write(("\r\033[K" + line) if self.tty else line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")


def _hms(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s % 3600 // 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


def _say(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def _failed(task: dict, why: str) -> dict:
    if task.get("kind") == SHARED_CALIBRATION:
        return {"ok": False, "error": why}
    return crash_row(task, why)


def preflight(spec: SweepSpec, plans: list[TrialPlan]) -> None:
    """What `peghole run` checks before it writes anything, for every trial, before any runs:
    the scene, backend, model file and each trial's run folder; and the sweep folder itself."""
    from peghole_cli.pipeline.preflight import check_run

    out = spec.out
    if out.exists():
        if not out.is_dir():
            raise UserError(f"--out {out}: exists and is not a folder")
        if any(out.iterdir()) and not (out / "sweep.json").is_file():
            raise UserError(f"--out {out}: not a sweep folder (it holds other files and no "
                            f"sweep.json); give a new or empty folder")
    for p in plans:
        check_run(p.config, p.run_dir, spec.targets, stage_names=STAGE_NAMES)


def run_sweep(spec: SweepSpec, stream=None) -> dict:
    """Run (or resume) a sweep; returns its summary.  Raises `UserError` before any trial
    starts when the sweep is malformed."""
    stream = stream or sys.stdout
    _, plans = plan_trials(spec)
    preflight(spec, plans)
    spec.out.mkdir(parents=True, exist_ok=True)
    (spec.out / "sweep.json").write_text(json.dumps({
        "config": str(spec.config_path) if spec.config_path else None, "trials": spec.trials,
        "seed_start": spec.seed_start, "vary": {k: d.text for k, d in spec.vary},
        "set": spec.overrides, "until": spec.until, "executor": spec.executor,
        "workers": spec.workers, "cell_seed": spec.cell_seed,
        "share_calibration": spec.share_calibration}, indent=2) + "\n")

    rows: dict[int, dict] = {}
    todo: list[TrialPlan] = []
    for p in plans:
        row = _finished(p, spec.retry_failed)
        if row is not None:
            rows[p.index] = row
        else:
            todo.append(p)
    if rows:
        _say(f"resuming: {len(rows)} of {len(plans)} trials already finished, skipped")

    tasks = [p.task(spec) for p in todo]
    shared_tasks = []
    if spec.share_calibration and "calibrate" in spec.targets:
        groups: dict[str, list[dict]] = defaultdict(list)
        for p, t in zip(todo, tasks):
            t["calibrate_key"] = p.calibrate_key = _calibrate_key(p)
            if not stage_verified(p.run_dir, "calibrate", p.calibrate_key):
                groups[p.calibrate_key].append(t)
        for key, members in groups.items():
            if len(members) < 2:
                continue  # nothing to share: the trial calibrates in its own run dir
            shared_dir = (spec.out / SHARED / f"calibrate-{key[:16]}").absolute()
            for t in members:
                t["shared_dir"] = str(shared_dir)
            if not stage_verified(shared_dir, "calibrate", key):
                shared_tasks.append({**members[0], "kind": SHARED_CALIBRATION,
                                     "run_dir": str(shared_dir),
                                     "name": f"calibrate-{key[:16]}"})
        n_keys = len({t["calibrate_key"] for t in tasks})
        _say(f"calibration: {n_keys} distinct calibrate key(s) among {len(tasks)} trial(s) to run; "
             f"{sum(1 for t in tasks if t['shared_dir'])} trial(s) share "
             f"{sum(1 for k, m in groups.items() if len(m) > 1)} calibration(s)")

    t0 = time.perf_counter()
    progress = ProgressLine(len(plans), len(rows), sum(1 for r in rows.values() if r["success"]))
    interrupted = False
    try:
        with make_executor(spec.executor, spec.workers, spec.address) as ex:
            # First the shared calibrations, together with the trials that need none of them;
            # then the trials that wait for a shared calibration.
            first = shared_tasks + [t for t in tasks if not t["shared_dir"]]
            then = [t for t in tasks if t["shared_dir"]]
            if shared_tasks:
                _say(f"running {len(shared_tasks)} shared calibration(s)")
            for batch in (first, then):
                for task, res in ex.run(run_task, batch, _failed):
                    if task.get("kind") == SHARED_CALIBRATION:
                        if not res["ok"]:
                            _say(f"shared calibration {task['name']} failed ({res['error']}); "
                                 f"its trials calibrate themselves")
                        continue
                    rows[task["index"]] = res
                    progress.update(res)
    except KeyboardInterrupt:
        interrupted = True
        raise
    finally:
        progress.close()
        elapsed = time.perf_counter() - t0
        n_run = progress.done - progress.start_done
        done = [rows[i] for i in sorted(rows)]
        summary = report.summarize(done, [k for k, _ in spec.vary], {
            "n_planned": len(plans), "complete": len(done) == len(plans) and not interrupted,
            "n_run": n_run, "elapsed_s": round(elapsed, 1),
            "trials_per_hour": (round(3600.0 * n_run / elapsed, 2) if n_run and elapsed > 0
                                else None),
            "executor": spec.executor, "workers": spec.workers,
            "calibrations_shared": len(shared_tasks)})
        report.write_csv(spec.out / "trials.csv", done, [k for k, _ in spec.vary], spec.targets)
        tmp = spec.out / ".summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2) + "\n")
        tmp.replace(spec.out / "summary.json")
    summary["plots"] = [str(p) for p in report.plot(spec.out / "plots", done, spec.vary)]
    print(report.format_table(summary), file=stream)
    print(report.format_worst(summary), file=stream)
    print(f"results: {spec.out / 'trials.csv'}, {spec.out / 'summary.json'}, "
          f"{spec.out / 'plots'}/", file=stream)
    return summary


__all__ = ["run_sweep"]
