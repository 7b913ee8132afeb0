"""``peghole replay``: re-execute a recorded run against its recording, then compare outputs.

The recorded config (MCAP metadata) is rerun with ``backend.kind = replay``.  During the run the
replay backend checks every boundary call and command (see `backends.replay.backend`); as each
stage ends, its outputs are compared with the recorded stage event.  The first difference is a
`ReplayDivergence` (exit 1).

Which comparison is made depends on where the replay runs (`recording.platform`): on the
recording's own platform everything is bit-exact (commands and output hashes); on another one,
within `recording.compare.Tolerance` (commands, and the outputs' numeric digests).  ``strict``
forces bit-exact anywhere.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

from peghole_cli.config import Config
from peghole_cli.errors import ConfigError, RecordingError
from peghole_cli.pipeline.graph import STAGES
from peghole_cli.recording import platform
from peghole_cli.recording.compare import Tolerance, compare_digests
from peghole_cli.recording.mcap_io import iter_messages, read_verified_metadata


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
    comparison: Tolerance = field(default_factory=Tolerance)

    @property
    def bit_exact(self) -> bool:
        return self.comparison.exact

    def text(self) -> str:
        how = "bit-identical" if self.bit_exact else "equal within tolerance"
        lines = [f"replay {'identical' if self.bit_exact else 'equal'}: {len(self.stages)} "
                 f"stages ({', '.join(self.stages)}), {self.commands_checked} commands and "
                 f"{self.outputs_compared} output files {how}, {self.frames_served} frames "
                 f"served, {self.wall_s:.1f} s",
                 f"comparison: {self.comparison.describe()}"]
        lines += [f"note: {n}" for n in self.notes + self.comparison.notes]
        return "\n".join(lines)


def recorded_config(path: Path, overrides: tuple[str, ...] = ()) -> Config:
    """The config the recording was made with, optionally changed by ``--set`` overrides.

    The stored text is parsed like a user's file (bounded, no aliases): a recording is input
    from outside too.
    """
    from peghole_cli.config import _set_path, load_config_text, parse_override, validate_config

    meta = read_verified_metadata(path)
    if "config" not in meta:
        raise RecordingError(f"{path}: no peghole metadata (config) in this recording")
    source = f"{path} (recorded config)"
    data = load_config_text(meta["config"], source)
    for ov in overrides:
        key, value = parse_override(ov)
        if key.split(".")[0] == "backend":
            raise ConfigError(f"--set {key}: a replay always runs on the replay backend")
        _set_path(data, key, value, "--set")
    return validate_config(data, source)


def recorded_stage_events(path: Path) -> dict[str, dict]:
    """Last end/skip event per stage, in pipeline order."""
    events: dict[str, dict] = {}
    for m in iter_messages(path, topics=["/pipeline/stage"]):
        e = m.json()
        if e.get("event") in {"end", "skip"}:
            events[e["stage"]] = e
    order = [s.name for s in STAGES]
    return {k: events[k] for k in order if k in events}


def choose_comparison(path: Path, *, strict: bool = False, atol: float | None = None) -> Tolerance:
    """Bit-exact on the recording's platform (or with ``strict``), within tolerance elsewhere."""
    meta = read_verified_metadata(path)
    recorded_fp = meta.get("platform.fingerprint")
    if atol:
        return Tolerance.tolerant(f"--atol {atol:g}", atol=atol)
    if strict:
        return Tolerance(reason="--strict")
    if recorded_fp is None:
        return Tolerance.tolerant("the recording has no platform fingerprint")
    if recorded_fp == platform.fingerprint():
        return Tolerance(reason=f"same platform {recorded_fp}")
    recorded = {k[len("platform."):]: v for k, v in meta.items() if k.startswith("platform.")}
    diff = platform.differences(recorded)
    return Tolerance.tolerant("another platform: " + "; ".join(diff[:3])
                              + (f"; +{len(diff) - 3} more" if len(diff) > 3 else ""))


def _first_divergence(exc: BaseException) -> BaseException:
    """The earliest `ReplayDivergence` in an exception's context chain, else the exception."""
    from backends.replay.backend import ReplayDivergence

    found: BaseException | None = None
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, ReplayDivergence):
            found = e
        e = e.__context__
    return found or exc


def _compare_foxglove_channels(recorded: Path, replayed: Path, tol: Tolerance,
                               notes: list[str]) -> None:
    """The display channels for Foxglove (signals, transforms, clouds, scenes) are derived from
    what was compared above; on the recording's platform they must also be byte-identical. On
    another platform their rounded values may step at a rounding boundary: noted, not failed."""
    from backends.replay.backend import ReplayDivergence

    try:
        from peghole_cli.recording.foxglove import compare_recordings
    except ImportError:  # a build without the Foxglove channels
        return
    if not replayed.is_file():
        return
    diff = compare_recordings(recorded, replayed)
    if diff is None:
        return
    if tol.exact:
        raise ReplayDivergence(diff.time_ns, "", diff.topic, diff.recorded, diff.replayed,
                               "a Foxglove channel differs")
    notes.append(f"Foxglove display channel {diff.topic} first differs at "
                 f"t={diff.time_ns / 1e9:.3f} s (rounded display values across platforms)")


def replay(path: str | Path, run_dir: Path | None = None, atol: float = 0.0,
           overrides: tuple[str, ...] = (), strict: bool = False) -> ReplayReport:
    from backends.replay.backend import ReplayBackend, ReplayDivergence
    from peghole_cli.config import ReplayBackendConfig
    from peghole_cli.pipeline.session import Invocation, execute

    path = Path(path)
    cfg = recorded_config(path, tuple(overrides))
    tol = choose_comparison(path, strict=strict, atol=atol)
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
    from peghole_cli.pipeline.preflight import check_run_dir, claim_run_dir

    # The replay writes a run folder like any run: only a new, empty or peghole's own one.
    check_run_dir(run_dir, tuple(s.name for s in STAGES))
    claim_run_dir(run_dir)
    holder: dict = {}
    notes: list[str] = []

    def factory(config):
        holder["backend"] = ReplayBackend(config, tolerance=tol)
        return holder["backend"]

    targets = tuple(events)
    inv = Invocation(verb="replay", targets=targets, config=cfg, config_path=None,
                     run_dir=run_dir, force=True)
    compared = [0]

    def diverge(name: str, topic: str, recorded, replayed, detail: str):
        b = holder.get("backend")
        t = b.cursor.last_time() if b is not None else 0
        div = ReplayDivergence(t, name, topic, recorded, replayed, detail)
        return b.cursor.fail(div) if b is not None else div

    def check_stage(event: dict) -> None:
        """Each stage's outputs against the recorded ones as soon as it ends: the first stage
        that differs is reported, not a later one that merely consumed its outputs."""
        if event["event"] != "end" or event["stage"] not in events:
            return
        name = event["stage"]
        rec, now = events[name].get("outputs", {}), event.get("outputs", {})
        if tol.exact or rec == now:
            for file in sorted(set(rec) | set(now)):
                if rec.get(file) != now.get(file):
                    raise diverge(name, f"{name}/{file}", rec.get(file, "absent"),
                                  now.get(file, "absent"), "stage output differs")
            compared[0] += len(rec)
            return
        missing = sorted(set(rec) ^ set(now))
        if missing:
            f = missing[0]
            raise diverge(name, f"{name}/{f}", rec.get(f, "absent"), now.get(f, "absent"),
                          "stage output differs (a file is missing on one side)")
        rec_digest = events[name].get("digest")
        if rec_digest is None:
            notes.append(f"{name}: outputs differ in their bits, and this recording has no "
                         "numeric digests to compare them within tolerance (not compared)")
            return
        why = compare_digests(rec_digest, event.get("digest") or {}, name, tol)
        if why:
            raise diverge(name, why.split(":")[0], "recorded digest", "replayed digest",
                          "stage output differs beyond tolerance: " + why)
        compared[0] += len(rec)

    t0 = time.perf_counter()
    try:
        execute(inv, backend_factory=factory, on_event=check_stage)
    except BaseException as exc:
        first = _first_divergence(exc)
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
    _compare_foxglove_channels(path, run_dir / "recording.mcap", tol, notes)
    return ReplayReport(path, run_dir, list(targets), commands, frames, wall, compared[0],
                        notes, tol)
