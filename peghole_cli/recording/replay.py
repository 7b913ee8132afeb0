"""``peghole replay``: re-execute a recorded run against its recording, then compare outputs.

The recorded config (MCAP metadata) is rerun with ``backend.kind = replay``.  During the run the
replay backend checks every boundary call and command (see `backends.replay.backend`); after it,
each stage's output hashes are compared with the recorded stage events.  The first difference is
a `ReplayDivergence` (exit 1).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml
from pydantic import ValidationError

from peghole_cli.config import Config
from peghole_cli.errors import ConfigError, RecordingError
from peghole_cli.pipeline.graph import STAGES
from peghole_cli.recording.mcap_io import iter_messages, read_metadata


@dataclass
class ReplayReport:
    recording: Path
    run_dir: Path
    stages: list[str]
    commands_checked: int
    frames_served: int
    wall_s: float
    outputs_compared: int = 0
    notes: list[str] = field(default_factory=list)

    def text(self) -> str:
        return (f"replay identical: {len(self.stages)} stages ({', '.join(self.stages)}), "
                f"{self.commands_checked} commands and {self.outputs_compared} output files "
                f"bit-identical, {self.frames_served} frames served, {self.wall_s:.1f} s")


def recorded_config(path: Path, overrides: tuple[str, ...] = ()) -> Config:
    """The config the recording was made with, optionally changed by ``--set`` overrides."""
    from peghole_cli.config import _set_path, parse_override

    meta = read_metadata(path).get("peghole")
    if not meta or "config" not in meta:
        raise RecordingError(f"{path}: no peghole metadata (config) in this recording")
    data = yaml.safe_load(meta["config"])
    for ov in overrides:
        key, value = parse_override(ov)
        if key.split(".")[0] == "backend":
            raise ConfigError(f"--set {key}: a replay always runs on the replay backend")
        _set_path(data, key, value, "--set")
    try:
        return Config.model_validate(data)
    except ValidationError as exc:
        from peghole_cli.config import _format_validation_error

        raise ConfigError(_format_validation_error(exc, f"{path} (recorded config)")) from None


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
           overrides: tuple[str, ...] = ()) -> ReplayReport:
    from backends.replay.backend import ReplayBackend, ReplayDivergence
    from peghole_cli.config import ReplayBackendConfig
    from peghole_cli.pipeline.session import Invocation, execute

    path = Path(path)
    cfg = recorded_config(path, tuple(overrides))
    events = recorded_stage_events(path)
    if not events:
        raise RecordingError(f"{path}: the recording holds no completed stage")
    by_name = {s.name: s for s in STAGES}
    skipped_backend = [n for n, e in events.items() if e["event"] == "skip" and by_name[n].uses_backend]
    if skipped_backend:
        raise RecordingError(
            f"{path}: stage(s) {', '.join(skipped_backend)} were up to date when this was recorded, "
            "so their robot and camera traffic is not in it; record with `--force` to replay them")
    cfg.backend = ReplayBackendConfig(recording=str(path), atol=atol)
    run_dir = run_dir or Path("runs") / f"replay-{path.stem}"
    holder: dict = {}

    def factory(config):
        holder["backend"] = ReplayBackend(config)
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
        rec, now = events[name].get("outputs", {}), event.get("outputs", {})
        for file in sorted(set(rec) | set(now)):
            if rec.get(file) != now.get(file):
                b = holder.get("backend")
                t = b.cursor.last_time() if b is not None else 0
                raise ReplayDivergence(t, name, f"{name}/{file}", rec.get(file, "absent"),
                                       now.get(file, "absent"), "stage output differs")
            compared[0] += 1

    t0 = time.perf_counter()
    execute(inv, backend_factory=factory, on_event=check_stage)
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
    return ReplayReport(path, run_dir, list(targets), commands, frames, wall, compared[0])
