"""The channels of a recording that Foxglove shows as they are (issue 23).

Beside the bit-exact ``/robot/control`` blocks (which only peghole decodes), every motion also
writes, at every `DECIMATION`-th control period (100 Hz of robot time) and at its last period:

- ``/robot/signals`` (JSON, schema `SIGNALS_SCHEMA`): q, dq, tau_J and the commanded dq_d;
- ``/tf`` (``foxglove.FrameTransforms``, protobuf): base -> flange -> camera_left -> camera_right,
  flange -> peg_tip (the calibrated / estimated frames the pipeline uses) and, in simulation,
  flange -> true/camera_left, flange -> true/peg_tip, plus the robot's link frames (on every
  `LINKS_EVERY`-th sample);
- ``/control/approach`` or ``/control/insert`` (JSON): the controller's own per-period log at the
  same periods (estimated, filtered and dead-zoned wrench, x, x_d, x_r, the admittance error
  x_d - x_r of the paper's Fig. 8, sigma1 of eq. (6) for Fig. 9).

They are written when the motion ends, from the states the recorder saw and the controller's log,
stamped with the robot time of their period: no wall clock, so the same seed gives the same
bytes.  Values are for plotting, rounded to fixed decimals (`DECIMALS`) and transforms to a
2^-20 grid (1 um, 1e-6 rad), which lets zstd compress them; the exact values stay in
``/robot/control``.  The protobuf messages are built with Foxglove's own SDK
(``foxglove-sdk``), their schemas are the SDK's published FileDescriptorSets.

`first_difference` (and `compare_recordings`) finds the earliest difference between these
channels of a recording and of its replay, for ``peghole replay``.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

DECIMATION = 10
"""One sample of the decodable channels every this many 1 kHz periods (100 Hz)."""
SIGNALS_TOPIC = "/robot/signals"
TF_TOPIC = "/tf"
APPROACH_TOPIC = "/control/approach"
INSERT_TOPIC = "/control/insert"
GRID = 2.0 ** 20
"""Transform coordinates are rounded to this grid (1 um, 1e-6 rad)."""
LINKS_EVERY = 5
"""The robot's link frames go on every this-many-th ``/tf`` sample (20 Hz; the 3D panel
interpolates), the rig's frames on every one."""
DECIMALS = {"q": 5, "dq": 5, "dq_d": 5, "tau_J": 3, "h": 4, "x": 6, "e": 7, "p": 6, "t_s": 3}
"""Decimal places of the plotted values: rad and rad/s 1e-5, N m 1e-3, wrench 1e-4 N (N m),
poses 1 um (1e-6 rad), the admittance error 0.1 um; sigma1 keeps 4 significant digits."""

_NUMS = {"type": "array", "items": {"type": "number"}}
_STAMP = {"type": "object", "properties": {"sec": {"type": "integer"}, "nsec": {"type": "integer"}}}

SIGNALS_SCHEMA = {
    "title": "peghole.JointSignals",
    "description": (f"Robot state at every {DECIMATION}th control period of a motion (rad, rad/s, "
                    "N m); dq_d: the commanded joint velocity (the controller's command of the "
                    "period before, as libfranka reports it). Rounded to 1e-5 rad, rad/s and "
                    "1e-3 N m; period: the index of the period in its motion."),
    "type": "object",
    "properties": {"timestamp": _STAMP, "period": {"type": "integer"}, "q": _NUMS, "dq": _NUMS,
                   "tau_J": _NUMS, "dq_d": _NUMS},
}

APPROACH_SCHEMA = {
    "title": "peghole.ApproachSignals",
    "description": ("Approach controller (eq. 6-8) at the periods of /robot/signals: sigma1 "
                    "(eq. 6, Fig. 9), peg-tip position p_tip_m and its desired p_d_m in the base "
                    "frame, position_error_m = p_d - p_tip."),
    "type": "object",
    "properties": {"timestamp": _STAMP, "period": {"type": "integer"}, "t_s": {"type": "number"},
                   "sigma1": {"type": "number"}, "p_tip_m": _NUMS, "p_d_m": _NUMS,
                   "position_error_m": _NUMS},
}

INSERT_SCHEMA = {
    "title": "peghole.InsertSignals",
    "description": ("Insertion controller (eq. 9-15) at the periods of /robot/signals. Task "
                    "frame: the estimated hole frame (position [m]) and XYZ Euler angles [rad] "
                    "from the start orientation. h_hat: the observer's wrench (eq. 12) [N, N m]; "
                    "h_filtered: low-passed (Fig. 7); h_dead_zone: after the dead zone; x, x_d, "
                    "x_r: measured, desired (quintic) and reference (admittance output) poses; "
                    "e_d_r = x_d - x_r (Fig. 8); sigma1: eq. (6) of the measured peg axis "
                    "against the hole axis (Fig. 9)."),
    "type": "object",
    "properties": {"timestamp": _STAMP, "period": {"type": "integer"}, "t_s": {"type": "number"},
                   **{k: _NUMS for k in ("x", "x_d", "x_r", "h_hat", "h_filtered", "h_dead_zone",
                                         "e_d_r")},
                   "sigma1": {"type": "number"}},
}

PROTOBUF_TOPICS = {TF_TOPIC: "FrameTransforms"}
"""Topic -> Foxglove message type for the fixed protobuf topics; stage topics add their own."""


# ----------------------------------------------------------------------------- schemas


def foxglove_schema(message_type: str) -> tuple[str, bytes]:
    """(schema name, FileDescriptorSet) of a Foxglove message type, from the SDK."""
    import foxglove.messages as fm

    s = getattr(fm, message_type).get_schema()
    return s.name, bytes(s.data)


def json_schema_for(topic: str) -> dict | None:
    return {SIGNALS_TOPIC: SIGNALS_SCHEMA, APPROACH_TOPIC: APPROACH_SCHEMA,
            INSERT_TOPIC: INSERT_SCHEMA}.get(topic)


def protobuf_type_for(topic: str) -> str | None:
    """The Foxglove message type of a protobuf topic of a recording, or None."""
    if topic in PROTOBUF_TOPICS:
        return PROTOBUF_TOPICS[topic]
    if topic.startswith("/camera/") and topic.endswith("/detections"):
        return "ImageAnnotations"
    for prefix, kind in (("/reconstruct/", None), ("/localize/", "SceneUpdate"),
                         ("/truth/", "SceneUpdate"), ("/robot/model", "SceneUpdate")):
        if topic.startswith(prefix):
            if kind is None:
                return "SceneUpdate" if topic.endswith("/mesh") else "PointCloud"
            return kind
    return None


# ----------------------------------------------------------------------------- encoding helpers


def fixed(values, decimals: int) -> list[float]:
    """Floats rounded to ``decimals`` places (short JSON that zstd compresses)."""
    a = np.asarray(values, dtype=float).ravel()
    return [round(v, decimals) + 0.0 for v in a.tolist()]


def significant(value: float, digits: int = 4) -> float:
    return float(f"{float(value):.{digits}g}")


def _grid(v: float, grid: float = GRID) -> float:
    return float(np.round(v * grid) / grid)


def stamp(time_ns: int) -> dict:
    return {"sec": int(time_ns // 1_000_000_000), "nsec": int(time_ns % 1_000_000_000)}


def timestamp(time_ns: int):
    import foxglove.messages as fm

    return fm.Timestamp(int(time_ns // 1_000_000_000), int(time_ns % 1_000_000_000))


def quaternion_xyzw(R: np.ndarray) -> np.ndarray:
    """Unit quaternion (x, y, z, w) of a rotation matrix, w >= 0 (one sign, deterministic)."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, dtype=float)).as_quat()
    return -q if q[3] < 0 else q


def _vector_quaternion(T: np.ndarray):
    import foxglove.messages as fm

    t = np.asarray(T, dtype=float)[:3, 3]
    x, y, z, w = quaternion_xyzw(np.asarray(T)[:3, :3])
    return (fm.Vector3(x=_grid(t[0]), y=_grid(t[1]), z=_grid(t[2])),
            fm.Quaternion(x=_grid(x), y=_grid(y), z=_grid(z), w=_grid(w)))


def pose(T: np.ndarray):
    """foxglove Pose of a 4x4 matrix (on the 2^-24 grid)."""
    import foxglove.messages as fm

    v, q = _vector_quaternion(T)
    return fm.Pose(position=v, orientation=q)


def frame_transform(T: np.ndarray, time_ns: int, parent: str, child: str):
    import foxglove.messages as fm

    v, q = _vector_quaternion(T)
    return fm.FrameTransform(timestamp=timestamp(time_ns), parent_frame_id=parent,
                             child_frame_id=child, translation=v, rotation=q)


def frame_transforms(items: Iterable[tuple[str, str, np.ndarray]], time_ns: int) -> bytes:
    """Encoded foxglove.FrameTransforms of ``(parent, child, T_parent_child)`` items."""
    return frame_transforms_batch([list(items)], [time_ns])[0]


def frame_transforms_batch(messages: Sequence[Sequence[tuple[str, str, np.ndarray]]],
                           times_ns: Sequence[int]) -> list[bytes]:
    """`frame_transforms` of many messages, with the rotations converted in one batch (one scipy
    call for a whole motion instead of one per transform)."""
    import foxglove.messages as fm
    from scipy.spatial.transform import Rotation

    flat = [T for items in messages for _, _, T in items]
    if not flat:
        return [fm.FrameTransforms(transforms=[]).encode() for _ in messages]
    T = np.asarray(flat, dtype=float)
    quat = Rotation.from_matrix(T[:, :3, :3]).as_quat()
    quat[quat[:, 3] < 0] *= -1.0  # one sign (w >= 0): deterministic
    quat = (np.round(quat * GRID) / GRID).tolist()
    trans = (np.round(T[:, :3, 3] * GRID) / GRID).tolist()
    out, i = [], 0
    for items, t_ns in zip(messages, times_ns):
        ts = timestamp(t_ns)
        tfs = []
        for parent, child, _ in items:
            (x, y, z), (qx, qy, qz, qw) = trans[i], quat[i]
            tfs.append(fm.FrameTransform(timestamp=ts, parent_frame_id=parent,
                                         child_frame_id=child,
                                         translation=fm.Vector3(x=x, y=y, z=z),
                                         rotation=fm.Quaternion(x=qx, y=qy, z=qz, w=qw)))
            i += 1
        out.append(fm.FrameTransforms(transforms=tfs).encode())
    return out


# ----------------------------------------------------------------------------- frames


@dataclass
class RigFrames:
    """The static frames of the rig, as the pipeline knows them (and, in simulation, the truth).

    ``T_flange_camera``: the calibrated hand-eye (``calibrate/calibration.json``), else the
    nominal mount; ``T_left_right``: the right imager's pose in the left one;
    ``T_flange_pegtip``: the one the pipeline uses (the controller's, once a motion has one).
    ``links``: ``q -> [(frame, T_base_frame)]`` for the robot model, or None.
    """

    T_flange_camera: np.ndarray
    T_left_right: np.ndarray
    T_flange_pegtip: np.ndarray
    true_T_flange_camera: np.ndarray | None = None
    true_T_flange_pegtip: np.ndarray | None = None
    links: Callable[[np.ndarray], list[tuple[str, np.ndarray]]] | None = None

    def transforms(self, O_T_EE: np.ndarray, q: np.ndarray, links: bool = True,
                   T_flange_pegtip: np.ndarray | None = None) -> list[tuple[str, str, np.ndarray]]:
        out = [("base", "flange", O_T_EE),
               ("flange", "camera_left", self.T_flange_camera),
               ("camera_left", "camera_right", self.T_left_right),
               ("flange", "peg_tip", self.T_flange_pegtip if T_flange_pegtip is None
                else T_flange_pegtip)]
        if self.true_T_flange_camera is not None:
            out.append(("flange", "true/camera_left", self.true_T_flange_camera))
        if self.true_T_flange_pegtip is not None:
            out.append(("flange", "true/peg_tip", self.true_T_flange_pegtip))
        if links and self.links is not None:
            out += [("base", name, T) for name, T in self.links(q)]
        return out


# ----------------------------------------------------------------------------- motion channels


def controller_log(controller) -> dict | None:
    """The per-period log of a peghole controller (insertion: ``log()``, approach:
    ``result().log``), without its wall-clock columns; None for other callbacks."""
    log = None
    if callable(getattr(controller, "log", None)):
        log = controller.log()
    elif callable(getattr(controller, "result", None)):
        log = getattr(controller.result(), "log", None)
    if not isinstance(log, dict):
        return None
    return {k: np.asarray(v) for k, v in log.items() if not k.startswith("step_")}


def _T_ff(controller) -> np.ndarray | None:
    """The flange -> peg-tip frame a peghole controller uses (its ``P[0]["T_ff"]``), or None."""
    P: Any = getattr(controller, "P", None)
    if P is None:
        return None
    try:
        return np.array(P[0]["T_ff"], dtype=np.float64)
    except (TypeError, ValueError, KeyError, IndexError):
        return None


def sigma1(a_insert: np.ndarray, O_T_EE: np.ndarray, T_ff: np.ndarray) -> float:
    """Eq. (6) of the peg axis at ``O_T_EE`` against the insertion direction."""
    from peghole_cli.control.clik import alignment_error

    return alignment_error(a_insert, (O_T_EE @ T_ff)[:3, 2])


def _row(log: dict, k: int, keys: dict[str, int]) -> dict:
    out = {}
    for key, dec in keys.items():
        v = log.get(key)
        if v is not None and k < len(v):
            out[key] = fixed(v[k], dec) if np.ndim(v[k]) else fixed([v[k]], dec)[0]
    return out


def controller_messages(controller, samples) -> tuple[str, list[tuple[int, dict]]] | None:
    """(topic, [(time_ns, message)]) of the controller's log at the sampled periods."""
    log = controller_log(controller)
    if not log or "t_s" not in log:
        return None
    T_ff = _T_ff(controller)
    if "h_hat" in log:
        T_h = getattr(controller, "T_h", None)
        a_insert = None if T_h is None else -np.asarray(T_h, dtype=float)[:3, 2]
        out = []
        for k, s, _ in samples:
            if k >= len(log["t_s"]):
                continue
            m = {"timestamp": stamp(s.time_ns), "period": int(k)}
            D = DECIMALS
            m |= _row(log, k, {"t_s": D["t_s"], "x": D["x"], "x_d": D["x"], "x_r": D["x"],
                               "h_hat": D["h"], "h_filtered": D["h"], "h_dead_zone": D["h"]})
            m["e_d_r"] = fixed(log["x_d"][k] - log["x_r"][k], D["e"])
            if a_insert is not None and T_ff is not None:
                m["sigma1"] = significant(sigma1(a_insert, s.O_T_EE, T_ff))
            out.append((int(s.time_ns), m))
        return INSERT_TOPIC, out
    if "sigma1" in log:
        out = []
        for k, s, _ in samples:
            if k >= len(log["t_s"]):
                continue
            m = {"timestamp": stamp(s.time_ns), "period": int(k)}
            m |= _row(log, k, {"t_s": DECIMALS["t_s"], "p_tip_m": DECIMALS["p"],
                               "p_d_m": DECIMALS["p"]})
            m["sigma1"] = significant(log["sigma1"][k])
            if "p_tip_m" in log and "p_d_m" in log:
                m["position_error_m"] = fixed(log["p_d_m"][k] - log["p_tip_m"][k], DECIMALS["e"])
            out.append((int(s.time_ns), m))
        return APPROACH_TOPIC, out
    return None


def signals_message(k: int, state) -> dict:
    return {"timestamp": stamp(state.time_ns), "period": int(k),
            **{k: fixed(getattr(state, k), DECIMALS[k]) for k in ("q", "dq", "tau_J", "dq_d")}}


class FoxgloveTelemetry:
    """A recorder motion hook: writes the decodable channels of one motion at its end.

    ``writer`` is the run's `RecordingWriter`; ``frames`` the `RigFrames` (the session updates
    them when calibrate ends).
    """

    def __init__(self, writer, frames: RigFrames):
        self.writer = writer
        self.frames = frames

    def on_motion(self, samples: list, controller) -> None:
        T_ff = _T_ff(controller)
        if T_ff is not None:
            self.frames.T_flange_pegtip = T_ff
        w = self.writer
        n = len(samples)
        tfs = frame_transforms_batch(
            [self.frames.transforms(s.O_T_EE, s.q, i % LINKS_EVERY == 0 or i == n - 1)
             for i, (_, s, _) in enumerate(samples)], [int(s.time_ns) for _, s, _ in samples])
        for (k, s, _), tf in zip(samples, tfs):
            t = int(s.time_ns)
            w.write(SIGNALS_TOPIC, signals_message(k, s), t)
            w.write_raw(TF_TOPIC, tf, t)
        got = controller_messages(controller, samples)
        if got is not None:
            topic, msgs = got
            for t, m in msgs:
                w.write(topic, m, t)


# ----------------------------------------------------------------------------- comparison


@dataclass(frozen=True)
class Difference:
    topic: str
    time_ns: int
    recorded: object
    replayed: object

    def __str__(self) -> str:
        return (f"{self.topic} at t={self.time_ns} ns: recorded {_short(self.recorded)}, "
                f"replayed {_short(self.replayed)}")


def _short(v: object, n: int = 300) -> str:
    s = v if isinstance(v, str) else json.dumps(v, sort_keys=True, default=str)
    return s if len(s) <= n else s[:n] + "..."


def is_foxglove_topic(topic: str) -> bool:
    """Topics of this module and of `peghole_cli.viz.foxglove_scene`."""
    return json_schema_for(topic) is not None or protobuf_type_for(topic) is not None


def decode(topic: str, data: bytes) -> object:
    """A message of a Foxglove channel as plain data (JSON, or protobuf through the SDK's
    published schema), to show where two recordings differ."""
    kind = protobuf_type_for(topic)
    if kind is None:
        try:
            return json.loads(data)
        except ValueError:
            return data.hex()
    from google.protobuf import descriptor_pb2, descriptor_pool, json_format, message_factory

    name, fds = foxglove_schema(kind)
    pool = descriptor_pool.DescriptorPool()
    for fd in descriptor_pb2.FileDescriptorSet.FromString(fds).file:
        pool.Add(fd)
    cls = message_factory.GetMessageClass(pool.FindMessageTypeByName(name))
    msg = cls.FromString(data)
    return json_format.MessageToDict(msg)


def first_difference(recorded: Iterable, replayed: Iterable,
                     topics: Callable[[str], bool] = is_foxglove_topic) -> Difference | None:
    """The earliest difference between the Foxglove channels of two recordings, or None.

    ``recorded``/``replayed``: messages with ``.topic``, ``.log_time_ns`` and ``.data`` (e.g.
    `mcap_io.RecordedMessage`); only topics for which ``topics(name)`` holds are compared.  Per
    topic the messages are compared in order (time and bytes); a message missing on one side is
    a difference too (its value None).  Of all topics' first differences the earliest is returned,
    with both messages decoded.
    """
    def by_topic(msgs) -> dict[str, list[tuple[int, bytes]]]:
        out: dict[str, list[tuple[int, bytes]]] = {}
        for m in msgs:
            if topics(m.topic):
                out.setdefault(m.topic, []).append((int(m.log_time_ns), bytes(m.data)))
        return out

    a, b = by_topic(recorded), by_topic(replayed)
    found: list[Difference] = []
    for topic in sorted(set(a) | set(b)):
        xa, xb = a.get(topic, []), b.get(topic, [])
        for i in range(max(len(xa), len(xb))):
            ra = xa[i] if i < len(xa) else None
            rb = xb[i] if i < len(xb) else None
            if ra == rb:
                continue
            t = min(r[0] for r in (ra, rb) if r is not None)
            found.append(Difference(topic, t, None if ra is None else decode(topic, ra[1]),
                                    None if rb is None else decode(topic, rb[1])))
            break
    return min(found, key=lambda d: (d.time_ns, d.topic)) if found else None


def compare_recordings(recorded_path, replayed_path) -> Difference | None:
    """`first_difference` of the Foxglove channels of two recording files."""
    from peghole_cli.recording.mcap_io import iter_messages

    return first_difference(iter_messages(recorded_path), iter_messages(replayed_path))
