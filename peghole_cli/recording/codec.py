"""Conversions between peghole's value types and the JSON messages of a recording."""

from __future__ import annotations

import base64
import json
from typing import Any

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


def encode_command(time_ns: int, cmd: JointVelocities) -> dict:
    return {"time_ns": int(time_ns), "dq": _floats(cmd.dq),
            "motion_finished": bool(cmd.motion_finished)}


def decode_command(m: dict) -> JointVelocities:
    return JointVelocities(np.array(m["dq"], dtype=float), bool(m["motion_finished"]))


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
                                float(d["ppx"]), float(d["ppy"]), tuple(float(x) for x in d["coeffs"]))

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
        "holes": [{"T_base_hole": _mat(h.T_base_hole), "diameter_m": h.diameter_m} for h in gt.holes],
        "T_flange_camera": _mat(gt.T_flange_camera),
        "T_flange_pegtip": _mat(gt.T_flange_pegtip),
        "T_base_target": _mat(gt.T_base_target),
        "extras": to_jsonable(gt.extras),
    }


def decode_ground_truth(m: dict) -> GroundTruth:
    def mat(v: Any) -> np.ndarray | None:
        return None if v is None else np.array(v, dtype=float).reshape(4, 4)

    return GroundTruth(
        T_base_workpiece=mat(m["T_base_workpiece"]),
        holes=tuple(HoleTruth(mat(h["T_base_hole"]), float(h["diameter_m"])) for h in m["holes"]),
        T_flange_camera=mat(m["T_flange_camera"]),
        T_flange_pegtip=mat(m["T_flange_pegtip"]),
        T_base_target=mat(m.get("T_base_target")),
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
