"""What a run directory holds, read tolerantly: whatever exists is loaded, whatever is missing or
unreadable is skipped with a note, so that a partial or interrupted run still shows.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from peghole_cli.config import Config
from peghole_cli.geometry import frame_from_axis
from peghole_cli.interfaces import GroundTruth

STATE_TOPIC = "/robot/state"
CONTROL_TOPIC = "/robot/control"
TRUTH_TOPIC = "/ground_truth"
STAGE_TOPIC = "/pipeline/stage"


@dataclass(frozen=True)
class Cloud:
    """points_base (N, 3) in the base frame; zncc (N,) and view (N,) per point, or None."""

    name: str
    points_base: np.ndarray
    zncc: np.ndarray | None
    view: np.ndarray | None = None


@dataclass(frozen=True)
class Hole:
    """An estimated hole: T_base_hole (z = axis a_h, origin = centre on the surface)."""

    index: int
    T_base_hole: np.ndarray
    id: int | None = None  # its number on the workpiece model (holes.json "id")


@dataclass
class RunArtefacts:
    run_dir: Path
    config: Config
    t_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    """(K,) times of the decimated robot states [s since the first state]."""
    time_ns: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))
    q: np.ndarray = field(default_factory=lambda: np.zeros((0, 7)))
    motion_source: str = "the recording"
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
    next_ns, last, last_state = None, None, None
    times, qs, starts = [], [], {}
    topics = ([STATE_TOPIC, CONTROL_TOPIC, TRUTH_TOPIC, STAGE_TOPIC] if states
              else [TRUTH_TOPIC, STAGE_TOPIC])
    try:
        for m in iter_messages(path, topics, partial=partial):
            if m.topic == CONTROL_TOPIC:  # a block of 1 kHz periods: decimate inside it
                for s, _cmd in m.control_block():
                    if next_ns is not None and s.time_ns < next_ns:
                        last_state = s
                        continue
                    next_ns = s.time_ns + step_ns
                    times.append(s.time_ns)
                    qs.append(s.q)
                    last_state = None
                continue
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
    if last_state is not None and last is None:
        times.append(last_state.time_ns)
        qs.append(last_state.q)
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


@dataclass(frozen=True)
class CloudFrames:
    """Where the reconstruct PLYs live: ``T_base_merged`` for merged.ply and mesh.ply (view 0's
    left camera), ``T_base_view[k]`` for view_kk.ply (view k's left camera)."""

    T_base_merged: np.ndarray
    T_base_view: dict[int, np.ndarray]

    def of_view(self, k: int) -> np.ndarray:
        return self.T_base_view.get(k, self.T_base_merged)


def _mats(value) -> list[np.ndarray]:
    try:
        a = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        return []
    if a.ndim == 3 and a.shape[1:] == (4, 4):
        return list(a)
    if a.ndim == 2 and a.shape[1] == 16:
        return [r.reshape(4, 4) for r in a]
    T = as_T(a)
    return [] if T is None else [T]


def _cloud_frames(art: RunArtefacts) -> CloudFrames:
    """The frames of the reconstruct PLYs, from the run's own records.

    ``reconstruct/transforms.json`` (``T_base_camera0`` = eq. (4), ``T_cam0_camk`` per view) wins;
    else the scan's per-view flange poses with the calibrated camera mount (``scan/views.json``,
    ``calibrate/calibration.json``, else the nominal mount); else ``localize/holes.json``'s
    ``T_base_camera0``; else the identity (clouds already in the base frame).
    """
    rec = art.run_dir / "reconstruct"
    tf = rec / "transforms.json"
    data = _json(tf, art) if tf.exists() else None
    if isinstance(data, dict):
        T_b0 = as_T(data.get("T_base_camera0"))
        if T_b0 is not None:
            T_0k = _mats(data.get("T_cam0_camk"))
            return CloudFrames(T_b0, {k: T_b0 @ T for k, T in enumerate(T_0k)})
    mount = None
    cal = art.run_dir / "calibrate" / "calibration.json"
    if cal.exists():
        d = _json(cal, art)
        mount = as_T(_find_key(d, "T_flange_camera")) if d is not None else None
    views = art.run_dir / "scan" / "views.json"
    d = _json(views, art) if views.exists() else None
    if isinstance(d, dict) and isinstance(d.get("views"), list):
        if mount is None:
            mount = as_T(d.get("T_flange_camera"))
        if mount is None:
            from peghole_cli.scene.tool import nominal_T_flange_camera

            mount = nominal_T_flange_camera(art.config.camera)
        flanges = [as_T(v.get("T_base_flange")) if isinstance(v, dict) else None
                   for v in d["views"]]
        per_view = {k: T @ mount for k, T in enumerate(flanges) if T is not None}
        if 0 in per_view:
            return CloudFrames(per_view[0], per_view)
    holes = art.run_dir / "localize" / "holes.json"
    d = _json(holes, art) if holes.exists() else None
    T_b0 = as_T(d.get("T_base_camera0")) if isinstance(d, dict) else None
    if T_b0 is not None:
        return CloudFrames(T_b0, {})
    return CloudFrames(np.eye(4), {})


def _to_base(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def _read_reconstruct(art: RunArtefacts) -> None:
    from peghole_cli.errors import InputError
    from peghole_cli.viz.ply import read_ply

    rec = art.run_dir / "reconstruct"
    if not rec.is_dir():
        art.note("no reconstruct/: no point clouds, no mesh")
        return
    frames = _cloud_frames(art)

    def load(p: Path):
        try:
            d = read_ply(p)
        except (InputError, OSError) as exc:
            art.note(f"{p}: {exc}; skipped")
            return None
        ok = np.isfinite(d.points).all(axis=1)
        return d, ok

    for p in sorted(rec.glob("view_*.ply")):
        got = load(p)
        if got is None or not got[1].any():
            continue
        d, ok = got
        try:
            k = int(p.stem.split("_")[1])
        except (IndexError, ValueError):
            k = -1
        zn = d.scalars.get("zncc")
        art.clouds.append(Cloud(p.stem, _to_base(frames.of_view(k), d.points[ok]),
                                None if zn is None else zn[ok]))
    if (rec / "merged.ply").exists():
        got = load(rec / "merged.ply")
        if got is not None and got[1].any():
            d, ok = got
            zn, vid = d.scalars.get("zncc"), d.scalars.get("view")
            art.merged = Cloud("merged", _to_base(frames.T_base_merged, d.points[ok]),
                               None if zn is None else zn[ok], None if vid is None else vid[ok])
    if (rec / "mesh.ply").exists():
        got = load(rec / "mesh.ply")
        if got is not None and got[0].faces is not None and len(got[0].faces):
            art.mesh = (_to_base(frames.T_base_merged, got[0].points), got[0].faces)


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
        hid = h.get("id")
        art.holes.append(Hole(int(h.get("index", i)), T, hid if isinstance(hid, int) else None))


TIP_KEYS = ("p_tip_base", "p_tip_m", "p_tip_base_m", "p_pegtip_base", "p_tip")
"""Arrays of an approach/insert NPZ log that hold the peg-tip path in the base frame (N, 3)."""
MAX_FK_SAMPLES = 2000


def _read_tip_paths(art: RunArtefacts) -> None:
    """Peg-tip paths of approach and insert: from their NPZ logs (a tip array, else the joint log
    ``q_rad`` through FK), else FK of the recorded joint states within the stage's time span."""
    from peghole_cli.scene.tool import nominal_T_flange_pegtip

    model = None
    T_fp = (art.truth.T_flange_pegtip if art.truth is not None
            and art.truth.T_flange_pegtip is not None
            else nominal_T_flange_pegtip(art.config.scene.peg))

    def fk_path(q: np.ndarray) -> np.ndarray:
        nonlocal model
        if model is None:
            from peghole_cli.control.model import PandaModel

            model = PandaModel.from_config(art.config)
        idx = np.unique(np.linspace(0, len(q) - 1, min(len(q), MAX_FK_SAMPLES)).astype(int))
        return np.array([model.fk(qk, T_fp)[:3, 3] for qk in q[idx]])

    for stage in ("approach", "insert"):
        path = None
        for npz in sorted((art.run_dir / stage).glob("*.npz")):
            try:
                with np.load(npz, allow_pickle=False) as z:
                    for key in TIP_KEYS:
                        if key in z.files and z[key].ndim == 2 and z[key].shape[1] == 3:
                            path = np.asarray(z[key], dtype=float)
                            break
                    if path is None and "q_rad" in z.files and z["q_rad"].ndim == 2 \
                            and z["q_rad"].shape[1] == 7 and len(z["q_rad"]) >= 2:
                        path = fk_path(np.asarray(z["q_rad"], dtype=float))
            except (OSError, ValueError) as exc:
                art.note(f"{npz}: unreadable NPZ ({exc}); skipped")
            if path is not None:
                break
        if path is None and stage in art.stages and len(art.q):
            t0, t1 = art.stages[stage]
            sel = (art.time_ns >= t0) & (art.time_ns <= t1)
            if sel.sum() >= 2:
                path = fk_path(art.q[sel])
        if path is not None:
            path = path[np.isfinite(path).all(axis=1)]
            if len(path) > MAX_FK_SAMPLES:
                path = path[np.linspace(0, len(path) - 1, MAX_FK_SAMPLES).astype(int)]
            if len(path) >= 2:
                art.tip_paths[stage] = path


def _motion_from_logs(art: RunArtefacts, fps: float) -> None:
    """No recorded states: the approach and insert joint logs (``t_s``, ``q_rad``) give it."""
    times, qs, t0 = [], [], 0.0
    for stage in ("approach", "insert"):
        npz = art.run_dir / stage / "log.npz"
        if not npz.exists():
            continue
        try:
            with np.load(npz, allow_pickle=False) as z:
                if "q_rad" not in z.files or "t_s" not in z.files or len(z["t_s"]) < 2:
                    continue
                t, q = np.asarray(z["t_s"], float), np.asarray(z["q_rad"], float)
        except (OSError, ValueError):
            continue  # _read_tip_paths already noted it
        keep = np.unique(np.searchsorted(t, np.arange(t[0], t[-1], 1.0 / fps)))
        keep = np.append(keep[keep < len(t) - 1], len(t) - 1)
        times.append(t0 + t[keep] - t[0])
        qs.append(q[keep])
        t0 = float(times[-1][-1]) + 1.0 / fps
    if times:
        art.t_s = np.concatenate(times)
        art.q = np.concatenate(qs)
        art.time_ns = (art.t_s * 1e9).astype(np.int64)
        art.motion_source = "the approach/insert joint logs"


def load_run(run_dir: str | Path, fps: float = 30.0, states: bool = True,
             recording: bool = True) -> RunArtefacts:
    """Everything of ``run_dir`` the viewer can show; never raises for a partial run.

    ``fps`` decimates the recorded robot states; ``states=False`` skips them and
    ``recording=False`` the whole recording (a live view that only wants the artefacts of the
    stages done so far).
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
    if recording:
        _read_recording(art, fps, states)
    _read_reconstruct(art)
    _read_holes(art)
    _read_tip_paths(art)
    if states and not len(art.q):
        _motion_from_logs(art, fps)
    return art
