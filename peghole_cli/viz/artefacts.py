"""What a run directory holds, read tolerantly: whatever exists is loaded, whatever is missing or
unreadable is skipped with a note, so that a partial or interrupted run still shows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from peghole_cli.config import Config
from peghole_cli.interfaces import GroundTruth

STATE_TOPIC = "/robot/state"
TRUTH_TOPIC = "/ground_truth"
STAGE_TOPIC = "/pipeline/stage"


@dataclass(frozen=True)
class Cloud:
    """points_base (N, 3) in the base frame; zncc (N,) or None."""

    name: str
    points_base: np.ndarray
    zncc: np.ndarray | None


@dataclass(frozen=True)
class Hole:
    """An estimated hole: T_base_hole (z = axis a_h, origin = centre on the surface)."""

    index: int
    T_base_hole: np.ndarray


@dataclass
class RunArtefacts:
    run_dir: Path
    config: Config
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(K,) times of the decimated robot states [s since the first state]."""
    time_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    q: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    truth: GroundTruth | None = None
    """The recording's ground truth (simulation only)."""
    stages: dict[str, tuple[int, int]] = field(default_factory=dict)
    """stage -> (start_ns, end_ns) from the recording's stage events."""
    clouds: list[Cloud] = field(default_factory=list)
    merged: Cloud | None = None
    mesh: tuple[np.ndarray, np.ndarray] | None = None
    """(vertices_base (N, 3), faces (M, 3))."""
    holes: list[Hole] = field(default_factory=list)
    target_hole: int | None = None
    tip_paths: dict[str, np.ndarray] = field(default_factory=dict)
    """stage ('approach', 'insert') -> (N, 3) peg-tip positions in the base frame."""
    notes: list[str] = field(default_factory=list)

    def note(self, msg: str) -> None:
        self.notes.append(msg)


# ----------------------------------------------------------------------------- helpers


def as_T(value) -> np.ndarray | None:
    """A 4x4 from a nested 4x4 or a flat row-major 16; None if it is neither."""
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return None
    if a.size != 16 or not np.isfinite(a).all():
        return None
    return a.reshape(4, 4)


def frame_from_axis(p: np.ndarray, a: np.ndarray) -> np.ndarray:
    """A frame at ``p`` with z along ``a`` (x chosen perpendicular, deterministic)."""
    z = np.asarray(a, dtype=float) / np.linalg.norm(a)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - z * (ref @ z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = p
    return T


def _json(path: Path, art: RunArtefacts):
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        art.note(f"{path}: unreadable JSON ({exc}); skipped")
        return None


def _find_key(obj, key: str):
    """The first value under ``key`` anywhere in a JSON tree."""
    if isinstance(obj, dict):
        if key in obj:
            return obj[key]
        obj = list(obj.values())
    if isinstance(obj, list):
        for v in obj:
            found = _find_key(v, key)
            if found is not None:
                return found
    return None


# ----------------------------------------------------------------------------- recording


def _recording_path(run_dir: Path) -> tuple[Path | None, bool]:
    for name, partial in (("recording.mcap", False), ("recording.mcap.partial", True)):
        if (run_dir / name).exists():
            return run_dir / name, partial
    return None, False


def _read_recording(art: RunArtefacts, fps: float, states: bool = True) -> None:
    from peghole_cli.errors import RecordingError
    from peghole_cli.recording import codec
    from peghole_cli.recording.mcap_io import iter_messages

    path, partial = _recording_path(art.run_dir)
    if path is None:
        art.note("no recording.mcap: no robot motion, no ground truth")
        return
    step_ns = int(1e9 / fps)
    next_ns, last = None, None
    times, qs, starts = [], [], {}
    topics = [STATE_TOPIC, TRUTH_TOPIC, STAGE_TOPIC] if states else [TRUTH_TOPIC, STAGE_TOPIC]
    try:
        for m in iter_messages(path, topics, partial=partial):
            if m.topic == STATE_TOPIC:
                # Decimate on the log time before decoding: most of a 1 kHz log is never parsed.
                last = m
                if next_ns is not None and m.log_time_ns < next_ns:
                    continue
                next_ns = m.log_time_ns + step_ns
                s = codec.decode_state(m.json())
                times.append(s.time_ns)
                qs.append(s.q)
                last = None
            elif m.topic == TRUTH_TOPIC:
                art.truth = codec.decode_ground_truth(m.json())
            else:
                ev = m.json()
                stage = str(ev.get("stage"))
                if ev.get("event") == "start":
                    starts[stage] = m.log_time_ns
                elif ev.get("event") in ("end", "fail") and stage in starts:
                    art.stages[stage] = (starts.pop(stage), m.log_time_ns)
    except (RecordingError, KeyError, TypeError) as exc:
        art.note(f"{path}: read up to a broken record ({exc})")
    if last is not None:  # always end on the final recorded configuration
        try:
            s = codec.decode_state(last.json())
            times.append(s.time_ns)
            qs.append(s.q)
        except RecordingError:
            pass
    for stage, t0 in starts.items():  # started, never ended: runs to the end of the log
        art.stages[stage] = (t0, times[-1] if times else t0)
    if times:
        order = np.argsort(np.asarray(times), kind="stable")
        art.time_ns = np.asarray(times, dtype=np.int64)[order]
        art.q = np.asarray(qs, dtype=float)[order]
        art.t_s = (art.time_ns - art.time_ns[0]) * 1e-9
    elif states:
        art.note(f"{path}: no robot states")


# ----------------------------------------------------------------------------- stage artefacts


def _cloud_frame(art: RunArtefacts) -> np.ndarray:
    """T_base_cloud of the reconstruct PLYs.

    A reconstruct JSON naming ``T_base_cloud`` wins; else view 0's camera in the base frame from
    the scan's first flange pose and the calibrated (or nominal) camera mount; else identity
    (clouds already in the base frame).
    """
    rec = art.run_dir / "reconstruct"
    for p in sorted(rec.glob("*.json")):
        data = _json(p, art)
        for key in ("T_base_cloud", "T_base_view0", "T_base_camera0"):
            T = as_T(_find_key(data, key)) if data is not None else None
            if T is not None:
                return T
    flange = None
    for p in sorted((art.run_dir / "scan").glob("*.json")):
        data = _json(p, art)
        v = _find_key(data, "T_base_flange") if data is not None else None
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            continue
        if a.ndim == 3 or (a.ndim == 2 and a.shape[1] == 16):
            a = a[0]  # one pose per view: the first view's (A_p* of the paper)
        flange = as_T(a)
        if flange is not None:
            break
    if flange is None:
        return np.eye(4)
    mount = None
    for p in sorted((art.run_dir / "calibrate").glob("*.json")):
        data = _json(p, art)
        mount = as_T(_find_key(data, "T_flange_camera")) if data is not None else None
        if mount is not None:
            break
    if mount is None:
        from peghole_cli.scene.tool import nominal_T_flange_camera

        mount = nominal_T_flange_camera(art.config.camera)
    return flange @ mount


def _to_base(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def _read_reconstruct(art: RunArtefacts) -> None:
    from peghole_cli.errors import InputError
    from peghole_cli.viz.ply import read_ply

    rec = art.run_dir / "reconstruct"
    if not rec.is_dir():
        art.note("no reconstruct/: no point clouds, no mesh")
        return
    T = _cloud_frame(art)

    def load(p: Path):
        try:
            return read_ply(p)
        except (InputError, OSError) as exc:
            art.note(f"{p}: {exc}; skipped")
            return None

    for p in sorted(rec.glob("view_*.ply")):
        d = load(p)
        if d is not None and len(d.points):
            ok = np.isfinite(d.points).all(axis=1)
            zn = d.scalars.get("zncc")
            art.clouds.append(Cloud(p.stem, _to_base(T, d.points[ok]), None if zn is None else zn[ok]))
    if (rec / "merged.ply").exists():
        d = load(rec / "merged.ply")
        if d is not None and len(d.points):
            ok = np.isfinite(d.points).all(axis=1)
            zn = d.scalars.get("zncc")
            art.merged = Cloud("merged", _to_base(T, d.points[ok]), None if zn is None else zn[ok])
    if (rec / "mesh.ply").exists():
        d = load(rec / "mesh.ply")
        if d is not None and d.faces is not None and len(d.faces):
            art.mesh = (_to_base(T, d.points), d.faces)


def _read_holes(art: RunArtefacts) -> None:
    path = art.run_dir / "localize" / "holes.json"
    if not path.exists():
        art.note("no localize/holes.json: no estimated holes")
        return
    data = _json(path, art)
    if data is None:
        return
    items = data.get("holes", []) if isinstance(data, dict) else data
    if isinstance(data, dict):
        tgt = data.get("target_hole", data.get("target"))
        art.target_hole = tgt if isinstance(tgt, int) else None
    for i, h in enumerate(items if isinstance(items, list) else []):
        if not isinstance(h, dict):
            continue
        T = as_T(h.get("T_base_hole"))
        if T is None:
            try:
                p, a = np.asarray(h["p_base_m"], float), np.asarray(h["a_base"], float)
                T = frame_from_axis(p, a) if p.shape == (3,) and a.shape == (3,) else None
            except (KeyError, TypeError, ValueError, ZeroDivisionError):
                T = None
        if T is None:
            art.note(f"{path}: hole {i} has neither T_base_hole nor p_base_m + a_base; skipped")
            continue
        art.holes.append(Hole(int(h.get("index", i)), T))


TIP_KEYS = ("p_tip_base", "p_tip_base_m", "p_pegtip_base", "p_tip", "tip_base")


def _read_tip_paths(art: RunArtefacts) -> None:
    """Peg-tip paths of approach and insert: their NPZ logs, else FK of the recorded joints."""
    from peghole_cli.scene.tool import nominal_T_flange_pegtip

    model = None
    for stage in ("approach", "insert"):
        path = None
        for npz in sorted((art.run_dir / stage).glob("*.npz")):
            try:
                with np.load(npz, allow_pickle=False) as z:
                    for key in TIP_KEYS:
                        if key in z.files and z[key].ndim == 2 and z[key].shape[1] == 3:
                            path = np.asarray(z[key], dtype=float)
                            break
                    if path is None and "T_base_pegtip" in z.files:
                        path = np.asarray(z["T_base_pegtip"], dtype=float).reshape(-1, 4, 4)[:, :3, 3]
            except (OSError, ValueError) as exc:
                art.note(f"{npz}: unreadable NPZ ({exc}); skipped")
            if path is not None:
                break
        if path is None and stage in art.stages and len(art.q):
            t0, t1 = art.stages[stage]
            sel = (art.time_ns >= t0) & (art.time_ns <= t1)
            if sel.sum() >= 2:
                if model is None:
                    from peghole_cli.control.model import PandaModel

                    model = PandaModel.from_config(art.config)
                T_fp = (art.truth.T_flange_pegtip if art.truth is not None
                        and art.truth.T_flange_pegtip is not None
                        else nominal_T_flange_pegtip(art.config.scene.peg))
                path = np.array([model.fk(q, T_fp)[:3, 3] for q in art.q[sel]])
        if path is not None:
            path = path[np.isfinite(path).all(axis=1)]
            if len(path) >= 2:
                art.tip_paths[stage] = path


def load_run(run_dir: str | Path, fps: float = 30.0, states: bool = True) -> RunArtefacts:
    """Everything of ``run_dir`` the viewer can show; never raises for a partial run.

    ``fps`` decimates the recorded robot states; ``states=False`` skips them (a live view that
    only wants the artefacts of the stages done so far).
    """
    from peghole_cli.config import load_config
    from peghole_cli.errors import ConfigError, InputError

    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise InputError(f"{run_dir}: not a run directory")
    notes = []
    try:
        cfg = load_config(run_dir / "config.yaml")
    except ConfigError as exc:
        cfg = Config()
        notes.append(f"config.yaml: {str(exc).splitlines()[0]}; using the default config")
    art = RunArtefacts(run_dir, cfg, notes=notes)
    _read_recording(art, fps, states)
    _read_reconstruct(art)
    _read_holes(art)
    _read_tip_paths(art)
    return art
