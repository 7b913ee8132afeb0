"""Conversions between peghole's value types and the JSON messages of a recording."""

from __future__ import annotations

import base64
import json
from typing import Any, cast

import numpy as np

from peghole_cli.errors import RecordingError
from peghole_cli.interfaces import (
    CameraIntrinsics,
    Extrinsics,
    GroundTruth,
    HoleTruth,
    JointVelocities,
    RobotMode,
    RobotState,
    StereoCalibration,
    StereoFrame,
)

Coeffs5 = tuple[float, float, float, float, float]  # CameraIntrinsics.coeffs (Brown-Conrady)


def dumps(obj: dict) -> bytes:
    return json.dumps(obj, separators=(",", ":"), allow_nan=True).encode()


def loads(data: bytes) -> dict:
    return json.loads(data)


def stamp(time_ns: int) -> dict:
    return {"sec": int(time_ns // 1_000_000_000), "nsec": int(time_ns % 1_000_000_000)}


def _floats(a: np.ndarray) -> list[float]:
    return np.asarray(a, dtype=float).ravel().tolist()


# ----------------------------------------------------------------------------- robot


def encode_state(s: RobotState, source: str = "control") -> dict:
    return {
        "time_ns": int(s.time_ns),
        "source": source,
        "q": _floats(s.q),
        "dq": _floats(s.dq),
        "tau_J": _floats(s.tau_J),
        "dq_d": _floats(s.dq_d),
        "O_T_EE": np.asarray(s.O_T_EE, dtype=float).T.ravel().tolist(),  # column-major
        "robot_mode": RobotMode(s.robot_mode).value,
    }


def decode_state(m: dict) -> RobotState:
    try:
        return RobotState(
            time_ns=int(m["time_ns"]),
            q=np.array(m["q"], dtype=float),
            dq=np.array(m["dq"], dtype=float),
            tau_J=np.array(m["tau_J"], dtype=float),
            dq_d=np.array(m["dq_d"], dtype=float),
            O_T_EE=np.array(m["O_T_EE"], dtype=float).reshape(4, 4).T.copy(),
            robot_mode=RobotMode(m["robot_mode"]),
        )
    except (KeyError, ValueError, TypeError) as exc:
        raise RecordingError(f"malformed peghole.RobotState message: {exc}") from None


# ----------------------------------------------------------------------------- camera


def encode_image(img: np.ndarray, time_ns: int, frame_id: str) -> dict:
    """foxglove.CompressedImage with lossless PNG (bit-exact round trip)."""
    import cv2

    ok, buf = cv2.imencode(".png", np.ascontiguousarray(img), [cv2.IMWRITE_PNG_COMPRESSION, 1])
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return {"timestamp": stamp(time_ns), "frame_id": frame_id,
            "data": base64.b64encode(buf.tobytes()).decode("ascii"), "format": "png"}


def decode_image(m: dict) -> np.ndarray:
    import cv2

    try:
        raw = np.frombuffer(base64.b64decode(m["data"]), dtype=np.uint8)
    except (KeyError, ValueError) as exc:
        raise RecordingError(f"malformed image message: {exc}") from None
    img = cv2.imdecode(raw, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise RecordingError("an image message does not hold a decodable PNG")
    return img


def encode_frame(frame: StereoFrame) -> dict[str, dict]:
    return {
        "/camera/left/image": encode_image(frame.left, frame.time_ns, "camera_left"),
        "/camera/right/image": encode_image(frame.right, frame.time_ns, "camera_right"),
    }


def _intrinsics_dict(c: CameraIntrinsics) -> dict:
    return {"width": c.width, "height": c.height, "fx": c.fx, "fy": c.fy, "ppx": c.ppx,
            "ppy": c.ppy, "coeffs": list(map(float, c.coeffs))}


def encode_stereo_calibration(cal: StereoCalibration) -> dict:
    return {
        "left": _intrinsics_dict(cal.left),
        "right": _intrinsics_dict(cal.right),
        "R_right_left": _floats(cal.right_from_left.R_to_from),
        "t_right_left_m": _floats(cal.right_from_left.t_to_from_m),
    }


def decode_stereo_calibration(m: dict) -> StereoCalibration:
    def intr(d: dict) -> CameraIntrinsics:
        return CameraIntrinsics(int(d["width"]), int(d["height"]), float(d["fx"]), float(d["fy"]),
                                float(d["ppx"]), float(d["ppy"]),
                                cast(Coeffs5, tuple(float(x) for x in d["coeffs"])))

    return StereoCalibration(
        intr(m["left"]), intr(m["right"]),
        Extrinsics(np.array(m["R_right_left"], dtype=float).reshape(3, 3),
                   np.array(m["t_right_left_m"], dtype=float)),
    )


def foxglove_calibration(c: CameraIntrinsics, time_ns: int, frame_id: str,
                         P: np.ndarray | None = None) -> dict:
    K = c.K
    if P is None:
        P = np.hstack([K, np.zeros((3, 1))])
    return {"timestamp": stamp(time_ns), "frame_id": frame_id, "width": c.width,
            "height": c.height, "distortion_model": "plumb_bob", "D": list(map(float, c.coeffs)),
            "K": _floats(K), "R": _floats(np.eye(3)), "P": _floats(P)}


def frame_transform(T: np.ndarray, time_ns: int, parent: str, child: str) -> dict:
    from scipy.spatial.transform import Rotation

    x, y, z, w = Rotation.from_matrix(np.asarray(T)[:3, :3]).as_quat()
    t = np.asarray(T)[:3, 3]
    return {"timestamp": stamp(time_ns), "parent_frame_id": parent, "child_frame_id": child,
            "translation": {"x": float(t[0]), "y": float(t[1]), "z": float(t[2])},
            "rotation": {"x": float(x), "y": float(y), "z": float(z), "w": float(w)}}


# ----------------------------------------------------------------------------- ground truth


def _mat(T: np.ndarray | None) -> list[float] | None:
    return None if T is None else _floats(T)


def encode_ground_truth(gt: GroundTruth) -> dict:
    return {
        "T_base_workpiece": _mat(gt.T_base_workpiece),
        "holes": [{"T_base_hole": _mat(h.T_base_hole), "diameter_m": h.diameter_m}
                  for h in gt.holes],
        "T_flange_camera": _mat(gt.T_flange_camera),
        "T_flange_pegtip": _mat(gt.T_flange_pegtip),
        "T_base_target": _mat(gt.T_base_target),
        "extras": to_jsonable(gt.extras),
    }


def decode_ground_truth(m: dict) -> GroundTruth:
    def mat(v: Any) -> np.ndarray:
        return np.array(v, dtype=float).reshape(4, 4)

    def optional_mat(v: Any) -> np.ndarray | None:
        return None if v is None else mat(v)

    return GroundTruth(
        T_base_workpiece=mat(m["T_base_workpiece"]),
        holes=tuple(HoleTruth(mat(h["T_base_hole"]), float(h["diameter_m"])) for h in m["holes"]),
        T_flange_camera=mat(m["T_flange_camera"]),
        T_flange_pegtip=mat(m["T_flange_pegtip"]),
        T_base_target=optional_mat(m.get("T_base_target")),
        extras=m.get("extras", {}),
    )


def to_jsonable(obj: Any) -> Any:
    """numpy-aware conversion to plain JSON types (for metrics and extras)."""
    if isinstance(obj, dict):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# ----------------------------------------------------------------------------- control blocks
#
# The 1 kHz traffic (a state and a command per period) is the bulk of a recording.  It is
# written in blocks of up to BLOCK_PERIODS periods: float64 columns, byte-shuffled (all first
# bytes of every value, then all second bytes, ...) so that MCAP's zstd chunks compress them
# ~2x better than per-period JSON.  Values stay bit-exact.  Layout of one message:
#   uint32 LE header length | JSON header | shuffled float64 matrix (n x F) | shuffled int64 (n x I)
# float columns: q(7) dq(7) tau_J(7) dq_d(7) O_T_EE(16, column-major) cmd_dq(7)
# int columns:   time_ns, robot_mode index, motion_finished (0/1; -1: no command returned)

BLOCK_PERIODS = 1000
_MODES = list(RobotMode)
_FLOAT_COLS = 7 * 4 + 16 + 7
_INT_COLS = 3
CONTROL_BLOCK_LAYOUT = ("q7 dq7 tau_J7 dq_d7 O_T_EE16(col-major) cmd_dq7 | "
                        "time_ns robot_mode motion_finished")


def _shuffle(a: np.ndarray) -> bytes:
    b = np.ascontiguousarray(a).view(np.uint8).reshape(-1, 8)
    return np.ascontiguousarray(b.T).tobytes()


def _unshuffle(data: bytes, n_values: int, dtype) -> np.ndarray:
    planes = np.frombuffer(data, dtype=np.uint8).reshape(8, n_values)
    return np.ascontiguousarray(planes.T).view(dtype).reshape(-1)


def encode_control_block(periods: list[tuple[RobotState, JointVelocities | None]]) -> bytes:
    n = len(periods)
    F = np.empty((n, _FLOAT_COLS))
    I = np.empty((n, _INT_COLS), dtype=np.int64)
    for k, (s, cmd) in enumerate(periods):
        F[k, 0:7] = s.q
        F[k, 7:14] = s.dq
        F[k, 14:21] = s.tau_J
        F[k, 21:28] = s.dq_d
        F[k, 28:44] = np.asarray(s.O_T_EE, dtype=float).T.ravel()
        F[k, 44:51] = np.nan if cmd is None else cmd.dq
        I[k] = (s.time_ns, _MODES.index(RobotMode(s.robot_mode)),
                -1 if cmd is None else int(bool(cmd.motion_finished)))
    header = json.dumps({"version": 1, "n": n, "float_cols": _FLOAT_COLS, "int_cols": _INT_COLS,
                         "layout": CONTROL_BLOCK_LAYOUT}).encode()
    return len(header).to_bytes(4, "little") + header + _shuffle(F) + _shuffle(I)


def decode_control_block(data: bytes) -> list[tuple[RobotState, JointVelocities | None]]:
    try:
        hlen = int.from_bytes(data[:4], "little")
        header = json.loads(data[4:4 + hlen])
        n, fc, ic = int(header["n"]), int(header["float_cols"]), int(header["int_cols"])
        if header.get("version") != 1 or fc != _FLOAT_COLS or ic != _INT_COLS:
            raise ValueError(f"unsupported control block layout {header}")
        off = 4 + hlen
        fbytes = n * fc * 8
        if len(data) != off + fbytes + n * ic * 8:
            raise ValueError("control block has the wrong length")
        F = _unshuffle(data[off:off + fbytes], n * fc, np.float64).reshape(n, fc)
        I = _unshuffle(data[off + fbytes:], n * ic, np.int64).reshape(n, ic)
    except (ValueError, KeyError, TypeError, UnicodeDecodeError) as exc:
        raise RecordingError(f"malformed peghole.ControlBlock message: {exc}") from None
    out = []
    for k in range(n):
        f = F[k]
        s = RobotState(time_ns=int(I[k, 0]), q=f[0:7].copy(), dq=f[7:14].copy(),
                       tau_J=f[14:21].copy(), dq_d=f[21:28].copy(),
                       O_T_EE=f[28:44].reshape(4, 4).T.copy(), robot_mode=_MODES[int(I[k, 1])])
        fin = int(I[k, 2])
        cmd = None if fin < 0 else JointVelocities(f[44:51].copy(), bool(fin))
        out.append((s, cmd))
    return out
