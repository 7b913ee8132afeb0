"""Everything a run needs, checked before any stage runs and before anything is written.

`check_run` validates what the config alone cannot: the backend (registered, its modules and its
optional drivers importable, a replay's recording present), the detector model file, the
workpiece geometry, and the run directory.  `claim_run_dir` then creates the run directory and
marks it as peghole's.

A run directory is peghole's when it holds the marker file `MARKER` (written when peghole
creates or first adopts it), or was written by an earlier peghole (a stage folder with its
manifest, or peghole's summary.json).  peghole adopts a new or empty folder, and refuses any
other: it never writes a config.yaml into, or deletes ``.tmp-*``/``.old-*`` entries from, a
folder of someone else's files (``--run-dir ~``).
"""

from __future__ import annotations

import importlib.util
import json
import os
from pathlib import Path

from peghole_cli.errors import BackendUnavailable, ConfigError, InputError, UserError

MARKER = ".peghole-run"
_MARKER_TEXT = ("This folder is a peghole run directory. peghole replaces only its own entries "
                "here: the stage folders, .tmp-<stage>, .old-<stage>, config.yaml, summary.json, "
                "recording.mcap and history/.\n")
MAX_MODEL_BYTES = 512 * 1024 * 1024

# Optional modules of the hardware backend's driver / camera choices: (kind, field, value) ->
# (module, extra).
_DRIVER_MODULES = {
    ("libfranka_stub", "driver", "panda_py"): ("panda_py", "panda"),
    ("libfranka_stub", "driver", "fci_emulator"): ("panda_py", "panda"),
    ("libfranka_stub", "camera", "realsense"): ("pyrealsense2", "panda"),
    ("libfranka_stub", "camera", "realsense_file"): ("pyrealsense2", "panda"),
    # the emulator's frames go through a librealsense software_device
    ("libfranka_stub", "camera", "emulated"): ("pyrealsense2", "panda"),
}


def _is_peghole_dir(path: Path, stage_names: tuple[str, ...]) -> bool:
    if (path / MARKER).is_file():
        return True
    for name in stage_names:  # a run folder of a peghole from before the marker
        try:
            m = json.loads((path / name / "manifest.json").read_text())
        except (OSError, ValueError, RecursionError):
            continue
        if isinstance(m, dict) and m.get("stage") == name:
            return True
    try:  # or one whose first stage never finished: its summary.json is still ours
        summary = json.loads((path / "summary.json").read_text())
    except (OSError, ValueError, RecursionError):
        return False
    return isinstance(summary, dict) and set(summary) == {"backend", "stages", "success"}


def check_run_dir(run_dir: Path, stage_names: tuple[str, ...]) -> None:
    """Raise `UserError` unless ``run_dir`` can be made, or is peghole's and writable."""
    p = Path(run_dir)
    if p.exists() or p.is_symlink():
        if not p.is_dir():
            raise UserError(f"--run-dir {p}: exists and is not a folder")
        if not os.access(p, os.W_OK | os.X_OK):
            raise UserError(f"--run-dir {p}: not writable")
        try:
            empty = next(os.scandir(p), None) is None
        except OSError as exc:
            raise UserError(f"--run-dir {p}: cannot be read ({exc.strerror})") from None
        if not empty and not _is_peghole_dir(p, stage_names):
            raise UserError(f"--run-dir {p}: not a peghole run folder (it holds other files and no "
                            f"{MARKER} marker); give a new or empty folder: peghole never writes "
                            "into or deletes from a folder it did not make")
        return
    anc = p.absolute().parent
    while not anc.exists() and anc != anc.parent:
        anc = anc.parent
    if not anc.is_dir():
        raise UserError(f"--run-dir {p}: cannot be created: {anc} is not a folder")
    if not os.access(anc, os.W_OK | os.X_OK):
        raise UserError(f"--run-dir {p}: cannot be created: {anc} is not writable")


def claim_run_dir(run_dir: Path) -> None:
    """Create ``run_dir`` (checked by `check_run_dir`) and mark it as peghole's."""
    p = Path(run_dir)
    try:
        p.mkdir(parents=True, exist_ok=True)
        marker = p / MARKER
        if not marker.exists():
            marker.write_text(_MARKER_TEXT)
    except OSError as exc:
        raise UserError(f"--run-dir {p}: cannot be created ({exc.strerror})") from None


def check_backend(config) -> None:
    """The backend of ``config.backend.kind`` can be built: registered, importable, its drivers."""
    import backends

    bc = config.backend
    cls = backends.backend_class(bc.kind)  # unknown name, missing extra: BackendUnavailable
    for field in ("driver", "camera"):
        choice = getattr(bc, field, None)
        if isinstance(choice, str) and (bc.kind, field, choice) in _DRIVER_MODULES:
            module, extra = _DRIVER_MODULES[(bc.kind, field, choice)]
            if importlib.util.find_spec(module) is None:
                raise BackendUnavailable(f"backend.{field} {choice!r} needs the {module} module, "
                                         f"which is not installed; pip install 'peghole[{extra}]'")
    if bc.kind == "replay":
        rec = Path(bc.recording) if bc.recording else None
        if rec is None:
            raise ConfigError("backend.recording: the replay backend needs a recording "
                              "(or use `peghole replay RECORDING`)")
        if not rec.is_file():
            raise ConfigError(f"backend.recording: {rec} not found")
    hook = getattr(cls, "preflight", None)  # a backend's own checks (drivers, addresses)
    if callable(hook):
        hook(config)


def check_model(config) -> None:
    """The detector model file exists and is of a plausible size (loaded later, by the stage)."""
    model = config.detect.model
    if model == "builtin":
        p = Path(__file__).resolve().parent.parent / "assets" / "detector" / "hole_detector.onnx"
    else:
        p = Path(model)
    if not p.is_file():
        raise InputError(f"detect.model: detector model {str(p)!r} does not exist")
    if p.stat().st_size > MAX_MODEL_BYTES:
        raise InputError(f"detect.model: {p} is larger than {MAX_MODEL_BYTES >> 20} MiB")


def check_scene(config) -> None:
    """The workpiece of the config can be built (its holes fit on the sheet)."""
    from peghole_cli.scene.workpiece import hole_positions, make_profile

    wc = config.scene.workpiece
    try:
        hole_positions(wc, make_profile(wc))
    except ValueError as exc:
        raise ConfigError(f"scene.{exc}") from None


def check_run(config, run_dir: Path, stages_to_run: tuple[str, ...], *,
              default_backend: bool = True, stage_names: tuple[str, ...] = ()) -> None:
    """Everything `peghole run` and friends check before writing anything; raises `UserError`."""
    check_scene(config)
    if default_backend:
        check_backend(config)
    if "detect" in stages_to_run:
        check_model(config)
    check_run_dir(run_dir, stage_names or stages_to_run)
