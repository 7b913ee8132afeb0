"""The data side of a replay: the recorded config, the comparison to make, and comparing outputs.

`peghole_cli.pipeline.replay` re-executes a recording's stages against the replay backend and
calls these.  Which comparison is made depends on where the replay runs (`recording.platform`):
on the recording's own platform everything is bit-exact (commands and output hashes); on another
one, within `recording.compare.Tolerance` (commands, and the outputs' numeric digests).
``strict`` forces bit-exact anywhere.  The first difference is a `ReplayDivergence` (exit 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from peghole_cli.config import (
    Config,
    apply_overrides,
    load_config_text,
    parse_override,
    validate_config,
)
from peghole_cli.errors import ConfigError, RecordingError, TaskFailed
from peghole_cli.recording import platform
from peghole_cli.recording.compare import Tolerance, compare_digests
from peghole_cli.recording.mcap_io import read_verified_metadata


class ReplayDivergence(TaskFailed):
    """The re-executed pipeline did something other than what was recorded."""

    def __init__(self, time_ns: int, stage: str, topic: str, recorded: object, replayed: object,
                 detail: str = ""):
        self.time_ns, self.stage, self.topic = time_ns, stage, topic
        self.recorded, self.replayed = recorded, replayed
        msg = (f"replay diverged at t={time_ns / 1e9:.3f} s in stage {stage or '?'} on {topic}"
               f"{': ' + detail if detail else ''}\n  recorded: {short(recorded)}\n"
               f"  replayed: {short(replayed)}")
        super().__init__(msg)


def short(v: object) -> str:
    """A value as a divergence shows it (arrays to the last bit)."""
    if isinstance(v, np.ndarray):
        return np.array2string(v, precision=17, max_line_width=200)
    return repr(v)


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
    meta = read_verified_metadata(path)
    if "config" not in meta:
        raise RecordingError(f"{path}: no peghole metadata (config) in this recording")
    source = f"{path} (recorded config)"
    data = load_config_text(meta["config"], source)
    for ov in overrides:
        key, _ = parse_override(ov)
        if key.split(".")[0] == "backend":
            raise ConfigError(f"--set {key}: a replay always runs on the replay backend")
    apply_overrides(data, overrides)
    return validate_config(data, source)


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


def first_divergence(exc: BaseException) -> BaseException:
    """The earliest `ReplayDivergence` in an exception's context chain, else the exception."""
    found: BaseException | None = None
    seen: set[int] = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, ReplayDivergence):
            found = e
        e = e.__context__
    return found or exc


@dataclass(frozen=True)
class OutputDifference:
    """Where a stage's outputs differ from the recorded ones: what a `ReplayDivergence` shows."""

    topic: str
    recorded: object
    replayed: object
    detail: str


def compare_stage_outputs(name: str, recorded: dict, replayed: dict, tol: Tolerance,
                          notes: list[str]) -> tuple[int, OutputDifference | None]:
    """Compare one stage's end events: ``(files compared, first difference or None)``.

    Bit-exact: the output hashes.  Within tolerance: the same files, and where their bits differ
    their numeric digests (a recording without digests is noted, not compared).
    """
    rec, now = recorded.get("outputs", {}), replayed.get("outputs", {})
    if tol.exact or rec == now:
        for file in sorted(set(rec) | set(now)):
            if rec.get(file) != now.get(file):
                return 0, OutputDifference(f"{name}/{file}", rec.get(file, "absent"),
                                           now.get(file, "absent"), "stage output differs")
        return len(rec), None
    missing = sorted(set(rec) ^ set(now))
    if missing:
        f = missing[0]
        return 0, OutputDifference(f"{name}/{f}", rec.get(f, "absent"), now.get(f, "absent"),
                                   "stage output differs (a file is missing on one side)")
    rec_digest = recorded.get("digest")
    if rec_digest is None:
        notes.append(f"{name}: outputs differ in their bits, and this recording has no "
                     "numeric digests to compare them within tolerance (not compared)")
        return 0, None
    why = compare_digests(rec_digest, replayed.get("digest") or {}, name, tol)
    if why:
        return 0, OutputDifference(why.split(":")[0], "recorded digest", "replayed digest",
                                   "stage output differs beyond tolerance: " + why)
    return len(rec), None


def compare_foxglove_channels(recorded: Path, replayed: Path, tol: Tolerance,
                              notes: list[str]) -> None:
    """The display channels for Foxglove (signals, transforms, clouds, scenes) are derived from
    what was compared above; on the recording's platform they must also be byte-identical. On
    another platform their rounded values may step at a rounding boundary: noted, not failed."""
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
