"""The JSON schemas peghole still writes for Foxglove types (images, camera calibration: JSON, so
that the replay reads them as before) agree field by field with the protobuf definitions Foxglove
publishes (``foxglove-schemas-protobuf``), and a recorded image decodes as one."""

from __future__ import annotations

import json

import numpy as np
import pytest

pb = pytest.importorskip("foxglove_schemas_protobuf")

from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration  # noqa: E402
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage  # noqa: E402
from google.protobuf import json_format  # noqa: E402
from google.protobuf.descriptor import FieldDescriptor as FD  # noqa: E402

from peghole_cli.recording import codec  # noqa: E402
from peghole_cli.recording.schemas import TOPICS  # noqa: E402


def _kind(field) -> str:
    message = field.message_type
    if message is not None and message.full_name == "google.protobuf.Timestamp":
        return "time"
    repeated = field.label == FD.LABEL_REPEATED if hasattr(field, "label") else field.is_repeated
    if repeated:
        return "array"
    if field.type == FD.TYPE_BYTES:
        return "bytes"
    if field.type == FD.TYPE_STRING:
        return "string"
    if field.type in (FD.TYPE_DOUBLE, FD.TYPE_FLOAT):
        return "number"
    return "integer"


def _json_kind(prop: dict) -> str:
    if prop.get("title") == "time":
        return "time"
    if prop.get("contentEncoding") == "base64":
        return "bytes"
    return prop["type"]


@pytest.mark.parametrize("topic,message", [("/camera/left/image", CompressedImage),
                                           ("/camera/left/calibration", CameraCalibration)])
def test_json_schema_matches_foxgloves_published_definition(topic, message):
    t = TOPICS[topic]
    assert t.schema_name == message.DESCRIPTOR.full_name
    fields = {f.name: f for f in message.DESCRIPTOR.fields}
    props = t.schema["properties"]
    assert set(props) == set(fields)
    for name, prop in props.items():
        assert _json_kind(prop) == _kind(fields[name]), name


def test_a_recorded_image_parses_as_foxgloves_compressed_image():
    img = np.arange(64 * 48, dtype=np.uint8).reshape(48, 64)
    m = codec.encode_image(img, 1_500_000_001, "camera_left")
    # Foxglove's JSON encoding of a time is {sec, nsec}; protobuf's canonical JSON is RFC 3339
    as_pb = dict(m, timestamp="1970-01-01T00:00:01.500000001Z")
    msg = json_format.Parse(json.dumps(as_pb), CompressedImage())
    assert msg.format == "png" and msg.frame_id == "camera_left"
    assert msg.timestamp.seconds == m["timestamp"]["sec"] and msg.timestamp.nanos == 500000001
    assert np.array_equal(codec.decode_image({"data": m["data"]}), img)
