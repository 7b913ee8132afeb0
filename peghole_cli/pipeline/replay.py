"""``peghole replay``: re-execute a recorded run against its recording, then compare outputs.

The recorded config (MCAP metadata) is rerun with ``backend.kind = replay``.  During the run the
replay backend checks every boundary call and command (see `backends.replay.backend`); as each
stage ends, its outputs are compared with the recorded stage event
(`peghole_cli.recording.replay.compare_stage_outputs`).  The first difference is a
`ReplayDivergence` (exit 1).
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from peghole_cli.errors import RecordingError
from peghole_cli.pipeline.graph import STAGES
from peghole_cli.recording.mcap_io import iter_messages
from peghole_cli.recording.replay import (
    ReplayDivergence,
    ReplayReport,
    choose_comparison,
    compare_foxglove_channels,
    compare_stage_outputs,
    first_divergence,
    recorded_config,
)


def recorded_stage_events(path: Path) -> dict[str, dict]:
    """Last end/skip event per stage, in pipeline order."""
    events: dict[str, dict] = {}
    for m in iter_messages(path, topics=["/pipeline/stage"]):
        e = m.json()
        if e.get("event") in {"end", "skip"}:
            events[e["stage"]] = e
    order = [s.name for s in STAGES]
    return {k: events[k] for k in order if k in events}


def replay(path: str | Path, run_dir: Path | None = None, atol: float = 0.0,
           overrides: tuple[str, ...] = (), strict: bool = False) -> ReplayReport:
    from backends.replay.backend import ReplayBackend
    from backends.replay.config import ReplayBackendConfig
    from peghole_cli.pipeline.preflight import check_run_dir, claim_run_dir
    from peghole_cli.pipeline.session import Invocation, execute

    path = Path(path)
    cfg = recorded_config(path, tuple(overrides))
    tol = choose_comparison(path, strict=strict, atol=atol)
    events = recorded_stage_events(path)
    if not events:
        raise RecordingError(f"{path}: the recording holds no completed stage")
    by_name = {s.name: s for s in STAGES}
    skipped_backend = [n for n, e in events.items()
                       if e["event"] == "skip" and by_name[n].uses_backend]
    if skipped_backend:
        raise RecordingError(
            f"{path}: stage(s) {', '.join(skipped_backend)} were up to date when this was "
            "recorded, so their robot and camera traffic is not in it; record with `--force` "
            "to replay them")
    cfg.backend = ReplayBackendConfig(recording=str(path), atol=atol)
    run_dir = run_dir or Path("runs") / f"replay-{path.stem}"

    # The replay writes a run folder like any run: only a new, empty or peghole's own one.
    check_run_dir(run_dir, tuple(s.name for s in STAGES))
    claim_run_dir(run_dir)
    holder: dict[str, ReplayBackend] = {}
    notes: list[str] = []

    def factory(config: Any) -> ReplayBackend:
        holder["backend"] = ReplayBackend(config, tolerance=tol)
        return holder["backend"]

    targets = tuple(events)
    inv = Invocation(verb="replay", targets=targets, config=cfg, config_path=None,
                     run_dir=run_dir, force=True)
    compared = [0]

    def check_stage(event: dict) -> None:
        """Each stage's outputs against the recorded ones as soon as it ends: the first stage
        that differs is reported, not a later one that merely consumed its outputs."""
        if event["event"] != "end" or event["stage"] not in events:
            return
        name = event["stage"]
        n, diff = compare_stage_outputs(name, events[name], event, tol, notes)
        compared[0] += n
        if diff is None:
            return
        b = holder.get("backend")
        t = b.cursor.last_time() if b is not None else 0
        div = ReplayDivergence(t, name, diff.topic, diff.recorded, diff.replayed, diff.detail)
        raise b.cursor.fail(div) if b is not None else div

    t0 = time.perf_counter()
    try:
        execute(inv, backend_factory=factory, on_event=check_stage)
    except BaseException as exc:
        first = first_divergence(exc)
        b = holder.get("backend")
        if b is not None and b.diverged is not None:
            first = b.diverged
        if first is exc:
            raise
        raise first from None
    wall = time.perf_counter() - t0
    backend = holder.get("backend")
    commands = frames = 0
    if backend is not None:
        left = backend.remaining()
        if left:
            raise ReplayDivergence(backend.cursor.last_time(), backend.cursor.stage, left[0],
                                   f"{len(left)} more boundary messages", "the run ended",
                                   "the pipeline did less than was recorded")
        commands = backend.robot.commands_checked
        frames = sum(1 for m in backend.messages if m.topic == "/camera/left/image")
    compare_foxglove_channels(path, run_dir / "recording.mcap", tol, notes)
    return ReplayReport(path, run_dir, list(targets), commands, frames, wall, compared[0],
                        notes, tol)
