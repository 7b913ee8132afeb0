"""One invocation of a stage verb: config → run directory → recording → runner → summary."""

from __future__ import annotations

import os
import platform
import shlex
import subprocess
import sys
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path

from peghole_cli.config import Config, dump_config
from peghole_cli.errors import UserError
from peghole_cli.pipeline.runner import Runner, RunResult
from peghole_cli.recording import codec
from peghole_cli.recording.compare import digest_dir
from peghole_cli.recording.mcap_io import METADATA_TOPIC, RecordingWriter
from peghole_cli.recording.platform import describe as platform_facts
from peghole_cli.recording.platform import fingerprint as platform_fingerprint

RECORDING = "recording.mcap"
_VERSIONED = ("numpy", "scipy", "mujoco", "pin", "pybullet", "opencv-python-headless",
              "onnxruntime", "mcap", "numba", "pydantic", "panda-python", "pyrealsense2",
              "foxglove-sdk", "ray")


@dataclass
class Invocation:
    verb: str
    targets: tuple[str, ...]
    config: Config
    config_path: Path | None
    run_dir: Path
    overrides: tuple[str, ...] = ()
    force: bool = False
    from_stage: str | None = None
    only: str | None = None
    live: bool = False
    foxglove_live: bool = False
    """Also send the recording, as it is written, to a Foxglove WebSocket server on 127.0.0.1."""


def default_run_dir(config_path: Path | None) -> Path:
    name = config_path.stem if config_path is not None else "default"
    return Path("runs") / name


def resume_command(inv: Invocation) -> str:
    args = ["peghole", inv.verb]
    if inv.config_path is not None:
        args += ["-c", str(inv.config_path)]
    args += ["--run-dir", str(inv.run_dir)]
    for ov in inv.overrides:
        args += ["--set", ov]
    if inv.only:
        args += ["--only", inv.only]
    return shlex.join(args)


def library_versions() -> dict[str, str]:
    out = {"python": platform.python_version(), "platform": platform.platform(),
           "machine": platform.machine()}
    for dist in ("peghole", *_VERSIONED):
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = "absent"
    return out


def git_revision() -> str:
    here = Path(__file__).resolve().parents[2]
    try:
        rev = subprocess.run(["git", "-C", str(here), "rev-parse", "HEAD"], capture_output=True,
                             text=True, timeout=5, check=False)
        return rev.stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


def _to_history(run_dir: Path, p: Path) -> None:
    hist = run_dir / "history"
    hist.mkdir(exist_ok=True)
    k = len(list(hist.glob("recording-*.mcap*")))
    suffix = ".mcap.partial" if p.name.endswith(".partial") else ".mcap"
    os.replace(p, hist / f"recording-{k:03d}{suffix}")


def _finish_recording(run_dir: Path, partial: Path, ran_any: bool) -> None:
    """An invocation that ran a stage replaces recording.mcap (the old one moves to history/);
    one that only skipped stages leaves it alone, so a no-op run never hides the last recording."""
    if not ran_any:
        partial.unlink(missing_ok=True)
        return
    final = run_dir / RECORDING
    if final.exists():
        _to_history(run_dir, final)
    os.replace(partial, final)


def execute(inv: Invocation, backend_factory=None, on_event=None) -> RunResult:
    """Run the invocation's stages; the recording is finalised even when a stage fails."""
    from peghole_cli.pipeline.preflight import claim_run_dir

    claim_run_dir(inv.run_dir)
    lock = _lock_run_dir(inv.run_dir)
    try:
        return _execute(inv, backend_factory, on_event)
    finally:
        lock.close()  # releases the lock (the kernel releases it too if the process dies)


def _lock_run_dir(run_dir: Path):
    """An exclusive lock on the run folder's marker for this invocation: two peghole processes
    in one run folder would interleave their stages' temporary folders and recordings."""
    import fcntl

    from peghole_cli.pipeline.preflight import MARKER

    fh = open(run_dir / MARKER, "a")  # noqa: SIM115 - held for the invocation's length
    try:
        fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        fh.close()
        raise UserError(f"--run-dir {run_dir}: another peghole is running in this folder; wait "
                        "for it, or give another --run-dir") from None
    return fh


def _execute(inv: Invocation, backend_factory, on_event) -> RunResult:
    from backends import create_backend
    from peghole_cli.recording.recorder import RecordingBackend

    (inv.run_dir / "config.yaml").write_text(dump_config(inv.config))
    factory = backend_factory or create_backend
    writer: RecordingWriter | None = None
    if inv.config.recording.enabled:
        partial = inv.run_dir / (RECORDING + ".partial")
        if partial.exists():  # left by a crashed or killed run: keep it for inspection
            _to_history(inv.run_dir, partial)
        writer = RecordingWriter(partial,
                                 chunk_size=inv.config.recording.chunk_size_bytes)
        meta = {
            "config": dump_config(inv.config),
            "verb": inv.verb,
            "targets": ",".join(inv.targets),
            "git_revision": git_revision(),
            **{f"version.{k}": v for k, v in library_versions().items()},
            **{f"platform.{k}": v for k, v in platform_facts().items()},
            "platform.fingerprint": platform_fingerprint(),
        }
        writer.metadata("peghole", meta)
        # MCAP metadata records carry no CRC; the same dict inside a (CRC-checked) chunk lets a
        # reader prove that what it replays is what was recorded.
        writer.write(METADATA_TOPIC, meta, 0)
    clock: dict = {}
    scene = None
    if writer is not None and inv.foxglove_live:
        from peghole_cli.viz.foxglove_server import LiveRecording

        live = LiveRecording(writer)
        print(f"foxglove live: {live.url} (127.0.0.1 only)", flush=True)
        # LiveRecording wraps the writer with the same write/metadata/close (duck typing)
        writer = live  # type: ignore[assignment]
    if writer is not None:
        from peghole_cli.viz.foxglove_scene import FoxgloveScene

        scene = FoxgloveScene(writer, inv.config, inv.run_dir)  # Foxglove's channels (issue 23)
    viewer = None
    if inv.live:
        from peghole_cli.viz.live import LiveViewer

        if writer is None:
            raise UserError("--live needs the recording (recording.enabled: true)")
        viewer = LiveViewer(inv.config)

    def open_backend(config):
        from peghole_cli import faults

        # backend -> faults -> recorder: the recording holds what the pipeline saw (issue 20)
        backend = faults.wrap(factory(faults.backend_config(config)), config)
        if writer is None:
            return backend
        wrapped = RecordingBackend(backend, writer)
        if scene is not None:
            scene.attach(wrapped)
        if viewer is not None:
            if wrapped.ground_truth() is None:
                raise UserError("--live is for simulated backends")
            wrapped.robot.state_hooks.append(viewer.on_state)
        clock["backend"] = wrapped
        return wrapped

    def now() -> int:
        b = clock.get("backend")
        return b.clock.time_ns if b is not None else 0

    def events(event: dict) -> None:
        if writer is not None:
            # Metrics stay out of the recording: some are wall-clock timings, and a recording
            # must be byte-identical for the same seed. They are in the manifests.
            if event["event"] == "end" and event.get("outputs"):
                # Numeric digests of the outputs: what a replay on another platform compares
                # within tolerance where the file hashes differ in their last bits.
                event = {**event, "digest": digest_dir(inv.run_dir / event["stage"],
                                                       sorted(event["outputs"]))}
            recorded = {k: v for k, v in event.items() if k != "metrics"}
            writer.write("/pipeline/stage", codec.to_jsonable(recorded), now())
            if scene is not None and event["event"] in ("end", "skip"):
                scene.stage_end(event["stage"], now())
        if on_event is not None:
            on_event(event)
        if viewer is not None and event["event"] == "end":
            viewer.show_run_dir(inv.run_dir)

    def on_record(topic: str, message: dict) -> None:
        if writer is not None:
            writer.write(topic, codec.to_jsonable(message), now())

    runner = Runner(inv.config, inv.run_dir, backend_factory=open_backend,
                    resume_command=resume_command(inv), events=events, record=on_record)
    ran_any = True
    try:
        result = runner.run(inv.targets, force=inv.force, from_stage=inv.from_stage,
                            only=inv.only)
        ran_any = any(o.action == "ran" for o in result.outcomes)
        return result
    finally:
        try:
            runner.close()
            if viewer is not None:
                viewer.close()
        finally:
            if writer is not None:
                writer.close()
                _finish_recording(inv.run_dir, inv.run_dir / (RECORDING + ".partial"), ran_any)


def print_summary(result: RunResult, stream=sys.stdout) -> None:
    rows = [("stage", "action", "time [s]", "key metrics")]
    for o in result.outcomes:
        from peghole_cli.pipeline.runner import _short_metrics

        rows.append((o.name, o.action, f"{o.duration_s:.1f}", _short_metrics(o.metrics, 5)))
    widths = [max(len(r[i]) for r in rows) for i in range(3)]
    for r in rows:
        print(f"{r[0]:<{widths[0]}}  {r[1]:<{widths[1]}}  {r[2]:>{widths[2]}}  {r[3]}", file=stream)
    if result.task_failed:
        print("result: the task FAILED", file=stream)
    else:
        print(f"result: done ({result.run_dir})", file=stream)
