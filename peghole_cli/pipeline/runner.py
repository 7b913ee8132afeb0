"""The stage runner: keys, manifests, atomic output folders, skip / force / from / only, summary.

A stage's key hashes its name, its version, peghole's version, its config sections and its
inputs' keys.  A stage is current when its manifest has that key, its outputs still hash to what
the manifest says, and each input's outputs are those it was computed from.  Outputs are written
to ``RUN_DIR/.tmp-<stage>/`` and renamed into place with the manifest, so an interrupted stage
never looks complete.

A manifest carries ``digest``, the sha256 of everything else in it (metrics included): a manifest
edited by hand (a forged ``max_force_N``) no longer matches, so its stage is not current and
reruns; its metrics never reach summary.json.  (A digest, not a signature: it catches edits and
damage, not someone who recomputes it.)  A task's state is read from the manifests every time:
a failed insertion that is up to date is skipped and still reported failed (exit 1).
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import sys
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import peghole_cli
from peghole_cli.errors import StageInputMissing, StageNotImplemented, TaskFailed, UserError
from peghole_cli.pipeline.graph import STAGES, StageSpec, upstream
from peghole_cli.recording.codec import to_jsonable
from peghole_cli.stages.context import Progress, StageContext

if TYPE_CHECKING:
    from peghole_cli.config import Config
    from peghole_cli.interfaces import Backend

MANIFEST = "manifest.json"


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def hash_outputs(folder: Path) -> dict[str, str]:
    """sha256 of every file under ``folder`` except the manifest, by relative POSIX path."""
    out = {}
    for p in sorted(folder.rglob("*")):
        if p.is_file() and p.name != MANIFEST:
            out[p.relative_to(folder).as_posix()] = sha256_file(p)
    return out


def digest(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True).encode()).hexdigest()


MAX_MANIFEST_BYTES = 16 << 20  # ours are a few kB; a bigger one is not ours


def read_manifest(folder: Path) -> dict | None:
    """The manifest of a stage folder, or None if it is absent, unreadable or implausible."""
    p = folder / MANIFEST
    try:
        if p.stat().st_size > MAX_MANIFEST_BYTES:
            return None
        m = json.loads(p.read_text())
    except (OSError, ValueError, RecursionError):
        return None
    return m if isinstance(m, dict) else None


def manifest_digest(manifest: dict) -> str:
    """sha256 of a manifest without its own ``digest`` field."""
    return digest({k: v for k, v in manifest.items() if k != "digest"})


def _without(sections: dict, ignore: tuple[str, ...]) -> dict:
    """``sections`` less the dotted keys of ``ignore`` (a key that is absent is fine)."""
    for dotted in ignore:
        *path, last = dotted.split(".")
        node: Any = sections
        for part in path:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict):
            node.pop(last, None)
    return sections


def failure_reason(name: str, metrics: dict) -> str:
    """Why a stage's task failed, from its metrics (the same words every time it is asked)."""
    reflex = metrics.get("reflex")
    if reflex:
        return f"{name}: stopped by {reflex}"
    depth = metrics.get("insertion_depth_mm")
    if isinstance(depth, (int, float)) and not isinstance(depth, bool):
        return f"{name}: not seated (insertion depth {depth:.2f} mm)"
    return f"{name}: success is false"


@dataclass
class StageOutcome:
    name: str
    action: str  # "ran" | "skipped" | "failed"
    duration_s: float = 0.0
    metrics: dict = field(default_factory=dict)


@dataclass
class RunResult:
    outcomes: list[StageOutcome]
    success: bool
    task_failed: bool = False
    run_dir: Path | None = None
    failure: str = ""  # why the task failed (failure_reason), "" if it did not


class Runner:
    """Runs stages of the graph against one run directory.

    Args:
      config: the resolved `Config`.
      run_dir: the run directory.
      backend_factory: ``config -> Backend``; called at most once, when a stage first needs it.
      stages: the stage graph (tests pass their own).
      resume_command: printed when a run fails.
      events: ``callback(event: dict)`` for every stage start/end/skip/fail (the recorder).
    """

    def __init__(self, config: Config, run_dir: Path, *,
                 backend_factory: Callable[[Config], Backend] | None = None,
                 stages: tuple[StageSpec, ...] = STAGES, resume_command: str | None = None,
                 progress: Progress | None = None,
                 events: Callable[[dict], None] | None = None,
                 record: Callable[[str, dict], None] | None = None):
        self.config = config
        self.run_dir = Path(run_dir)
        self.stages = stages
        self.backend_factory = backend_factory
        self.resume_command = resume_command
        self.progress = progress or Progress()
        self.events = events or (lambda e: None)
        self.record = record
        self._backend: Backend | None = None
        self._keys: dict[str, str] = {}

    # ------------------------------------------------------------------ keys and state

    def _spec(self, name: str) -> StageSpec:
        for s in self.stages:
            if s.name == name:
                return s
        raise UserError(f"unknown stage {name!r}; stages: {', '.join(s.name for s in self.stages)}")

    def key(self, name: str) -> str:
        if name not in self._keys:
            s = self._spec(name)
            mod = s.load()
            extra = mod.key_extra(self.config) if hasattr(mod, "key_extra") else ""
            self._keys[name] = digest({
                "stage": name,
                "version": str(getattr(mod, "VERSION", "0")),
                "peghole": peghole_cli.__version__,
                "sections": _without(
                    {sec: json.loads(self.config.section_json(sec)) for sec in s.sections},
                    s.ignore),
                "inputs": {i: self.key(i) for i in s.inputs},
                "extra": extra,
            })
        return self._keys[name]

    def stage_dir(self, name: str) -> Path:
        return self.run_dir / name

    def is_current(self, name: str) -> bool:
        m = read_manifest(self.stage_dir(name))
        if m is None:
            return False
        try:
            key = self.key(name)
        except StageNotImplemented:
            return False
        if m.get("key") != key or m.get("digest") != manifest_digest(m):
            return False
        if hash_outputs(self.stage_dir(name)) != m.get("outputs"):
            return False
        input_outputs = m.get("input_outputs", {})
        if not isinstance(input_outputs, dict):
            return False
        for inp, d in input_outputs.items():
            im = read_manifest(self.stage_dir(inp))
            if im is None or digest(im.get("outputs")) != d:
                return False
        return True

    # ------------------------------------------------------------------ planning

    def plan(self, targets: tuple[str, ...], *, force: bool = False, from_stage: str | None = None,
             only: str | None = None) -> list[tuple[str, bool]]:
        """[(stage, forced)] in pipeline order.  Out-of-date upstream stages are added."""
        order = [s.name for s in self.stages]
        if only is not None:
            self._spec(only)
            missing = [u for u in self._spec(only).inputs if not self.is_current(u)]
            if missing:
                raise StageInputMissing(
                    f"--only {only}: its input stage(s) {', '.join(missing)} have no current "
                    f"results in {self.run_dir}; run them first (or drop --only)")
            return [(only, True)]
        selected = set(targets)
        if from_stage is not None:
            self._spec(from_stage)
            if from_stage not in selected:
                raise UserError(f"--from {from_stage}: not one of this verb's stages "
                                f"({', '.join(n for n in order if n in selected)})")
        for t in targets:
            for u in upstream(t, self.stages):
                if u not in selected and not self.is_current(u):
                    selected.add(u)
        plan = []
        forcing = force
        for name in order:
            if name not in selected:
                continue
            if from_stage is not None and name == from_stage:
                forcing = True
            plan.append((name, forcing and name in targets))
        return plan

    # ------------------------------------------------------------------ running

    def _get_backend(self) -> Backend:
        if self._backend is None:
            if self.backend_factory is None:
                raise UserError("this run has no backend")
            self._backend = self.backend_factory(self.config)
        return self._backend

    def close(self) -> None:
        if self._backend is not None:
            try:
                self._backend.close()
            finally:
                self._backend = None

    def _clean_stale(self) -> None:
        """Remove what a killed run of ours left: only ``.tmp-<stage>``/``.old-<stage>`` of this
        graph's stages (never other dot-entries a user keeps in the folder)."""
        for s in self.stages:
            for p in (self.run_dir / f".tmp-{s.name}", self.run_dir / f".old-{s.name}"):
                if p.is_dir() and not p.is_symlink():
                    shutil.rmtree(p, ignore_errors=True)
        (self.run_dir / ".summary.json.tmp").unlink(missing_ok=True)

    def run(self, targets: tuple[str, ...], *, force: bool = False, from_stage: str | None = None,
            only: str | None = None) -> RunResult:
        # Plan first: a plan that cannot run (--only without its inputs) writes nothing.
        plan = self.plan(targets, force=force, from_stage=from_stage, only=only)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self._clean_stale()
        outcomes: list[StageOutcome] = []
        failure = ""
        try:
            failure = self._run_plan(plan, outcomes)
        finally:
            self._write_summary()
        return RunResult(outcomes, success=not failure, task_failed=bool(failure),
                         run_dir=self.run_dir, failure=failure)

    def _run_plan(self, plan: list[tuple[str, bool]], outcomes: list[StageOutcome]) -> str:
        """Run the plan; returns why the task failed ("" if it did not), whether the failing
        stage ran now or was up to date."""
        failure = ""
        n = len(plan)
        for i, (name, forced) in enumerate(plan, 1):
            head = f"[{i}/{n}] {name:<12}"
            if not forced and self.is_current(name):
                m = read_manifest(self.stage_dir(name)) or {}
                outcomes.append(StageOutcome(name, "skipped", 0.0, m.get("metrics", {})))
                self.events({"event": "skip", "stage": name, "key": self.key(name),
                             "outputs": m.get("outputs", {}), "metrics": {}, "error": ""})
                self._say(f"{head} up to date (key {self.key(name)[:12]})")
                if outcomes[-1].metrics.get("success") is False and not failure:
                    failure = failure_reason(name, outcomes[-1].metrics)
                continue
            self._say(f"{head} running")
            outcome = self._run_stage(name)
            outcomes.append(outcome)
            self._say(f"{head} done in {outcome.duration_s:.1f} s  "
                      f"{_short_metrics(outcome.metrics)}")
            if outcome.metrics.get("success") is False and not failure:
                failure = failure_reason(name, outcome.metrics)
        return failure

    def _run_stage(self, name: str) -> StageOutcome:
        s = self._spec(name)
        mod = s.load()
        key = self.key(name)
        tmp = self.run_dir / f".tmp-{name}"
        shutil.rmtree(tmp, ignore_errors=True)
        tmp.mkdir(parents=True)
        ctx = StageContext(name, self.config, tmp,
                           {inp: self.stage_dir(inp) for inp in s.inputs},
                           self._get_backend, self.progress, self.record)
        self.events({"event": "start", "stage": name, "key": key, "outputs": {}, "metrics": {},
                     "error": ""})
        t0 = time.perf_counter()
        try:
            metrics = mod.run(ctx) or {}
        except BaseException as exc:
            self.events({"event": "fail", "stage": name, "key": key, "outputs": {}, "metrics": {},
                         "error": f"{type(exc).__name__}: {exc}"})
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        duration = time.perf_counter() - t0
        metrics = to_jsonable(metrics)
        outputs = hash_outputs(tmp)
        manifest = {
            "stage": name,
            "key": key,
            "inputs": {inp: self.key(inp) for inp in s.inputs},
            "input_outputs": {inp: digest((read_manifest(self.stage_dir(inp)) or {}).get("outputs"))
                              for inp in s.inputs},
            "outputs": outputs,
            "duration_s": round(duration, 3),
            "metrics": metrics,
        }
        manifest["digest"] = manifest_digest(manifest)
        (tmp / MANIFEST).write_text(json.dumps(manifest, indent=2, sort_keys=True) + "\n")
        final = self.stage_dir(name)
        old = self.run_dir / f".old-{name}"
        if final.exists():
            os.replace(final, old)
        os.replace(tmp, final)
        shutil.rmtree(old, ignore_errors=True)
        self.events({"event": "end", "stage": name, "key": key, "outputs": outputs,
                     "metrics": metrics, "error": ""})
        return StageOutcome(name, "ran", duration, metrics)

    def _write_summary(self) -> None:
        stages = {}
        for s in self.stages:
            if self.is_current(s.name):
                metrics = (read_manifest(self.stage_dir(s.name)) or {}).get("metrics", {})
                stages[s.name] = metrics if isinstance(metrics, dict) else {}
        complete = len(stages) == len(self.stages)
        insert_ok = stages.get("insert", {}).get("success") is True
        summary = {"backend": self.config.backend.kind, "stages": stages,
                   "success": bool(complete and insert_ok)}
        tmp = self.run_dir / ".summary.json.tmp"
        tmp.write_text(json.dumps(summary, indent=2, sort_keys=True) + "\n")
        os.replace(tmp, self.run_dir / "summary.json")

    def _say(self, msg: str) -> None:
        if not self.progress.quiet:
            print(msg, file=sys.stderr, flush=True)


def _short_metrics(metrics: dict, limit: int = 4) -> str:
    items = []
    for k, v in metrics.items():
        if isinstance(v, float):
            items.append(f"{k}={v:.4g}")
        elif isinstance(v, (int, bool, str)):
            items.append(f"{k}={v}")
        if len(items) >= limit:
            break
    return " ".join(items)


def format_exception(exc: BaseException) -> str:
    return "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))


__all__ = ["Runner", "RunResult", "StageOutcome", "TaskFailed", "hash_outputs", "read_manifest"]
