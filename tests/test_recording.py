"""MCAP round trip of every topic type, metadata, and broken files as clear errors."""

import numpy as np
import pytest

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
from peghole_cli.recording import codec, foxglove
from peghole_cli.recording.inspect import describe
from peghole_cli.recording.mcap_io import RecordingWriter, iter_messages, read_metadata
from peghole_cli.recording.schemas import TOPICS

rng = np.random.default_rng(3)


def a_state(t):
    T = np.eye(4)
    T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T[:3, 3] = rng.normal(size=3)
    return RobotState(t, rng.normal(size=7), rng.normal(size=7) * 1e-9, rng.normal(size=7) * 1e3,
                      rng.normal(size=7), T, RobotMode.MOVE)


def a_calibration():
    left = CameraIntrinsics(1280, 720, 640.123456789, 639.987, 640.5, 360.25,
                            (0.1, -0.01, 0, 0, 1e-7))
    right = CameraIntrinsics(1280, 720, 641.0, 640.0, 639.5, 359.75)
    return StereoCalibration(left, right, Extrinsics(np.eye(3), np.array([-0.05, 1e-5, 0])))


def write_all(path):
    state = a_state(1_000_000)
    block = [(a_state(k * 1_000_000), JointVelocities(rng.normal(size=7), k == 4))
             for k in range(5)]
    block.append((a_state(5_000_000), None))
    frame = StereoFrame(rng.integers(0, 256, (72, 128), dtype=np.uint8),
                        rng.integers(0, 256, (72, 128), dtype=np.uint8), 2_000_000)
    cal = a_calibration()
    gt = GroundTruth(np.eye(4), (HoleTruth(np.eye(4), 0.0124),), np.eye(4), np.eye(4), None,
                     {"note": np.float64(1.5)})
    with RecordingWriter(path) as w:
        w.metadata("peghole", {"config": "scene: {seed: 0}", "version.numpy": "x"})
        w.write("/robot/state", codec.encode_state(state), state.time_ns)
        w.write_raw("/robot/control", codec.encode_control_block(block), 0)
        for topic, msg in codec.encode_frame(frame).items():
            w.write(topic, msg, frame.time_ns)
        w.write("/camera/device_calibration", codec.encode_stereo_calibration(cal), 0)
        w.write("/camera/left/calibration", codec.foxglove_calibration(cal.left, 0, "l"), 0)
        w.write_raw("/tf", foxglove.frame_transforms([("base", "flange", state.O_T_EE)], 5), 5)
        w.write("/ground_truth", codec.encode_ground_truth(gt), 0)
        w.write("/pipeline/stage", {"event": "start", "stage": "scan", "key": "k"}, 7)
    return state, block, frame, cal, gt


def test_round_trip_is_bit_exact(tmp_path):
    path = tmp_path / "r.mcap"
    state, block, frame, cal, gt = write_all(path)
    msgs = {m.topic: m for m in iter_messages(path)}
    s2 = codec.decode_state(msgs["/robot/state"].json())
    for f in ("q", "dq", "tau_J", "dq_d", "O_T_EE"):
        assert np.array_equal(getattr(s2, f), getattr(state, f)), f
    assert s2.time_ns == state.time_ns and s2.robot_mode is RobotMode.MOVE
    block2 = msgs["/robot/control"].control_block()
    assert len(block2) == len(block)
    for (s_a, c_a), (s_b, c_b) in zip(block, block2, strict=True):
        assert s_a.time_ns == s_b.time_ns and s_a.robot_mode == s_b.robot_mode
        for f in ("q", "dq", "tau_J", "dq_d", "O_T_EE"):
            assert np.array_equal(getattr(s_a, f), getattr(s_b, f)), f
        if c_a is None:
            assert c_b is None
        else:
            assert np.array_equal(c_a.dq, c_b.dq) and c_a.motion_finished == c_b.motion_finished
    assert np.array_equal(codec.decode_image(msgs["/camera/left/image"].json()), frame.left)
    assert np.array_equal(codec.decode_image(msgs["/camera/right/image"].json()), frame.right)
    cal2 = codec.decode_stereo_calibration(msgs["/camera/device_calibration"].json())
    assert cal2.left == cal.left and cal2.right == cal.right
    assert np.array_equal(cal2.right_from_left.t_to_from_m, cal.right_from_left.t_to_from_m)
    assert np.array_equal(cal2.right_from_left.R_to_from, cal.right_from_left.R_to_from)
    gt2 = codec.decode_ground_truth(msgs["/ground_truth"].json())
    assert gt2.holes[0].diameter_m == 0.0124 and gt2.extras == {"note": 1.5}
    tf = foxglove.decode("/tf", msgs["/tf"].data)["transforms"][0]
    assert tf["parentFrameId"] == "base" and tf["childFrameId"] == "flange"
    assert tf["translation"]["x"] == pytest.approx(state.O_T_EE[0, 3], abs=1e-6)
    assert msgs["/pipeline/stage"].log_time_ns == 7


def test_schemas_are_registered_per_topic(tmp_path):
    path = tmp_path / "r.mcap"
    write_all(path)
    schemas = {m.topic: m.schema for m in iter_messages(path)}
    assert schemas["/camera/left/image"] == "foxglove.CompressedImage"
    assert schemas["/camera/left/calibration"] == "foxglove.CameraCalibration"
    assert schemas["/tf"] == "foxglove.FrameTransforms"
    assert schemas["/robot/state"] == "peghole.RobotState"
    assert schemas["/robot/control"] == "peghole.ControlBlock"
    assert set(schemas) <= set(TOPICS)


def test_control_block_compresses_better_than_json(tmp_path):
    """The reason for the binary blocks: smooth 1 kHz signals, byte-shuffled, compress well."""
    import json

    import zstandard

    t = np.arange(2000) * 1e-3
    periods = []
    for k, tk in enumerate(t):
        q = 0.3 * np.sin(tk + np.arange(7))
        T = np.eye(4)
        T[:3, 3] = q[:3]
        s = RobotState(k * 1_000_000, q, np.cos(tk + np.arange(7)), 10 * q, q / 2, T)
        periods.append((s, JointVelocities(q / 3)))
    z = zstandard.ZstdCompressor()
    block = len(z.compress(codec.encode_control_block(periods)))
    as_json = len(z.compress(b"".join(
        json.dumps(codec.encode_state(s)).encode() + json.dumps(c.dq.tolist()).encode()
        for s, c in periods)))
    assert block < 0.75 * as_json


def test_malformed_control_block_is_a_recording_error():
    with pytest.raises(RecordingError, match="ControlBlock"):
        codec.decode_control_block(b"\x05\x00\x00\x00{bad}")


def test_metadata(tmp_path):
    path = tmp_path / "r.mcap"
    write_all(path)
    assert read_metadata(path)["peghole"]["config"] == "scene: {seed: 0}"


def test_truncated_file_is_a_clear_error_and_its_prefix_readable(tmp_path):
    path = tmp_path / "r.mcap"
    write_all(path)
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(RecordingError, match="truncated"):
        list(iter_messages(cut))
    prefix = list(iter_messages(cut, partial=True))
    assert len(prefix) < len(list(iter_messages(path)))
    assert "TRUNCATED" in describe(cut)


def test_corrupt_bytes_are_a_clear_error(tmp_path):
    path = tmp_path / "r.mcap"
    write_all(path)
    data = bytearray(path.read_bytes())
    mid = len(data) // 2
    data[mid:mid + 64] = bytes(64)
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(RecordingError):
        list(iter_messages(bad))


@pytest.mark.parametrize("content", [b"", b"hello world", b"\x89MCAP0\r\n"])
def test_not_mcap(tmp_path, content):
    p = tmp_path / "x.mcap"
    p.write_bytes(content)
    with pytest.raises(RecordingError):
        list(iter_messages(p))


def test_missing_file(tmp_path):
    with pytest.raises(RecordingError, match="not found"):
        list(iter_messages(tmp_path / "none.mcap"))
