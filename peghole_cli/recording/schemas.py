"""Topic and schema table of a peghole recording (DESIGN §6).

Messages are JSON (MCAP message encoding ``json``, schema encoding ``jsonschema``), except the
1 kHz control traffic: ``/robot/control`` carries blocks of periods in a compact binary layout
(`codec.encode_control_block`), which halves a recording.  Images,
camera calibration use Foxglove's well-known schemas so that Foxglove opens a recording as it
is; transforms, point clouds and scenes are protobuf in the schemas Foxglove's SDK publishes
(see `recording.foxglove`); peghole's own types are ``peghole.*``.  Binary fields are base64
strings, as Foxglove's JSON encoding expects.  Floats are written with Python's shortest
round-trip repr, so a float64 read back is bit-identical.
"""

from __future__ import annotations

import json
from dataclasses import dataclass

_TIME = {
    "type": "object",
    "title": "time",
    "properties": {"sec": {"type": "integer", "minimum": 0},
                   "nsec": {"type": "integer", "minimum": 0, "maximum": 999999999}},
}
_NUMS = {"type": "array", "items": {"type": "number"}}
_VEC3 = {"type": "object", "properties": {k: {"type": "number"} for k in "xyz"}}
_QUAT = {"type": "object", "properties": {k: {"type": "number"} for k in "xyzw"}}

FOXGLOVE_COMPRESSED_IMAGE = {
    "title": "foxglove.CompressedImage",
    "description": "A compressed image",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "data": {"type": "string", "contentEncoding": "base64"},
        "format": {"type": "string"},
    },
}

FOXGLOVE_RAW_IMAGE = {
    "title": "foxglove.RawImage",
    "description": "A raw image",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "width": {"type": "integer", "minimum": 0},
        "height": {"type": "integer", "minimum": 0},
        "encoding": {"type": "string"},
        "step": {"type": "integer", "minimum": 0},
        "data": {"type": "string", "contentEncoding": "base64"},
    },
}

FOXGLOVE_CAMERA_CALIBRATION = {
    "title": "foxglove.CameraCalibration",
    "description": "Camera calibration parameters",
    "type": "object",
    "properties": {
        "timestamp": _TIME,
        "frame_id": {"type": "string"},
        "width": {"type": "integer", "minimum": 0},
        "height": {"type": "integer", "minimum": 0},
        "distortion_model": {"type": "string"},
        "D": _NUMS,
        "K": {**_NUMS, "minItems": 9, "maxItems": 9},
        "R": {**_NUMS, "minItems": 9, "maxItems": 9},
        "P": {**_NUMS, "minItems": 12, "maxItems": 12},
    },
}

ROBOT_STATE = {
    "title": "peghole.RobotState",
    "description": "libfranka-0.9-shaped robot state; O_T_EE is column-major (16), as libfranka.",
    "type": "object",
    "properties": {
        "time_ns": {"type": "integer"},
        "source": {"type": "string", "enum": ["control", "read_once", "final"]},
        "q": _NUMS, "dq": _NUMS, "tau_J": _NUMS, "dq_d": _NUMS, "O_T_EE": _NUMS,
        "robot_mode": {"type": "string"},
    },
}

ROBOT_EVENT = {
    "title": "peghole.RobotEvent",
    "description": "motion_start / motion_end / control_exception / stop / error_recovery",
    "type": "object",
    "properties": {"time_ns": {"type": "integer"}, "event": {"type": "string"},
                   "reason": {"type": "string"}, "message": {"type": "string"}},
}

CONTROL_BLOCK = {
    "title": "peghole.ControlBlock",
    "description": ("Up to 1000 control periods (state + command each), byte-shuffled float64 "
                    "columns; binary, see peghole_cli/recording/codec.py"),
}

STEREO_CALIBRATION = {
    "title": "peghole.StereoCalibration",
    "description": "Device (nominal) calibration of the IR pair, exact float64 values.",
    "type": "object",
    "properties": {"left": {"type": "object"}, "right": {"type": "object"},
                   "R_right_left": _NUMS, "t_right_left_m": _NUMS},
}

STAGE_EVENT = {
    "title": "peghole.StageEvent",
    "type": "object",
    "properties": {
        "event": {"type": "string", "enum": ["start", "end", "skip", "fail"]},
        "stage": {"type": "string"}, "key": {"type": "string"},
        "outputs": {"type": "object", "additionalProperties": {"type": "string"}},
        "error": {"type": "string"},
    },
}

GROUND_TRUTH = {
    "title": "peghole.GroundTruth",
    "description": "Simulator ground truth (metrics only). Matrices are row-major 4x4 (16).",
    "type": "object",
    "properties": {
        "T_base_workpiece": _NUMS,
        "holes": {"type": "array", "items": {"type": "object"}},
        "T_flange_camera": _NUMS, "T_flange_pegtip": _NUMS,
        "T_base_target": {"anyOf": [_NUMS, {"type": "null"}]},
        "extras": {"type": "object"},
    },
}

GENERIC = {"title": "peghole.Json", "type": "object"}


@dataclass(frozen=True)
class Topic:
    name: str
    schema: dict
    encoding: str = "json"
    """MCAP message encoding: ``json``, ``protobuf`` (Foxglove's schemas) or the control blocks'."""
    protobuf_type: str | None = None
    """For ``protobuf``: the Foxglove message type; its schema comes from Foxglove's SDK."""

    @property
    def schema_name(self) -> str:
        if self.protobuf_type is not None:
            return f"foxglove.{self.protobuf_type}"
        return self.schema["title"]

    @property
    def schema_encoding(self) -> str:
        return "protobuf" if self.protobuf_type is not None else "jsonschema"

    @property
    def schema_data(self) -> bytes:
        """The schema record's bytes: a FileDescriptorSet (protobuf) or the JSON schema."""
        if self.protobuf_type is not None:
            from peghole_cli.recording.foxglove import foxglove_schema

            return foxglove_schema(self.protobuf_type)[1]
        return json.dumps(self.schema).encode()


def _protobuf(name: str, message_type: str) -> Topic:
    return Topic(name, {"title": f"foxglove.{message_type}"}, "protobuf", message_type)


TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic("/robot/state", ROBOT_STATE),
        Topic("/robot/control", CONTROL_BLOCK, "peghole.control-block/1"),
        Topic("/robot/event", ROBOT_EVENT),
        Topic("/camera/left/image", FOXGLOVE_COMPRESSED_IMAGE),
        Topic("/camera/right/image", FOXGLOVE_COMPRESSED_IMAGE),
        Topic("/camera/left/calibration", FOXGLOVE_CAMERA_CALIBRATION),
        Topic("/camera/right/calibration", FOXGLOVE_CAMERA_CALIBRATION),
        Topic("/camera/device_calibration", STEREO_CALIBRATION),
        _protobuf("/tf", "FrameTransforms"),
        Topic("/pipeline/stage", STAGE_EVENT),
        Topic("/ground_truth", GROUND_TRUTH),
        Topic("/sim/contact_wrench", GENERIC),
    )
}


def topic(name: str) -> Topic:
    """The registered topic, a Foxglove channel of `recording.foxglove` (robot signals,
    controller logs, stage scenes), or a generic JSON topic for extensions (e.g. ``/log/...``)."""
    t = TOPICS.get(name)
    if t is not None:
        return t
    from peghole_cli.recording import foxglove

    kind = foxglove.protobuf_type_for(name)
    if kind is not None:
        return _protobuf(name, kind)
    schema = foxglove.json_schema_for(name)
    return Topic(name, schema if schema is not None else GENERIC)
