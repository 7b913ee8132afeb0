"""``peghole viz --foxglove``: the SDK's WebSocket server, spoken to over the wire by a client of
the Foxglove WebSocket protocol (the `websockets` package), on 127.0.0.1."""

from __future__ import annotations

import json
import struct
import threading
import time

import numpy as np
import pytest

pytest.importorskip("foxglove")
ws_client = pytest.importorskip("websockets.sync.client")

from peghole_cli.interfaces import JointVelocities, RobotMode, RobotState  # noqa: E402
from peghole_cli.recording import codec  # noqa: E402
from peghole_cli.recording import foxglove as fx  # noqa: E402
from peghole_cli.recording.mcap_io import RecordingWriter  # noqa: E402


def small_recording(path):
    """A recording with the bit-exact block, /robot/signals and /tf of 30 periods."""
    frames = fx.RigFrames(np.eye(4), np.eye(4), np.eye(4))
    states = []
    for k in range(30):
        q = np.full(7, 0.01 * k)
        T = np.eye(4)
        T[:3, 3] = (0.3 + 0.001 * k, 0.0, 0.5)
        states.append(RobotState(time_ns=(k + 1) * 1_000_000, q=q, dq=np.zeros(7),
                                 tau_J=np.ones(7), dq_d=np.zeros(7), O_T_EE=T,
                                 robot_mode=RobotMode.MOVE))
    with RecordingWriter(path) as w:
        w.write_raw("/robot/control", codec.encode_control_block(
            [(s, JointVelocities(np.zeros(7), False)) for s in states]), states[0].time_ns)
        fx.FoxgloveTelemetry(w, frames).on_motion(
            [(k, s, None) for k, s in enumerate(states) if k % 10 == 0], None)
    return path


def test_tracks_skip_the_peghole_only_block_channel(tmp_path):
    from peghole_cli.viz.foxglove_server import read_tracks

    tracks, msgs = read_tracks(small_recording(tmp_path / "r.mcap"))
    assert {t.topic for t in tracks.values()} == {"/tf", "/robot/signals"}
    assert len(msgs) == 6 and [m[0] for m in msgs] == sorted(m[0] for m in msgs)


def test_bad_input_is_one_clear_error(tmp_path):
    from peghole_cli.errors import UserError
    from peghole_cli.viz.foxglove_server import serve

    with pytest.raises(UserError, match="no recording.mcap") as e:
        serve(tmp_path, port=0)
    assert e.value.exit_code == 2
    (tmp_path / "recording.mcap").write_bytes(b"not mcap")
    with pytest.raises(UserError, match="not an MCAP file"):
        serve(tmp_path, port=0)
    with pytest.raises(UserError, match="--rate"):
        serve(tmp_path, port=0, rate=-1.0)


def test_a_foxglove_client_receives_the_recorded_messages(tmp_path):
    from peghole_cli.viz.foxglove_server import FoxgloveReplay

    path = small_recording(tmp_path / "recording.mcap")
    replay = FoxgloveReplay(tmp_path, port=0)
    try:
        assert replay.url.startswith("ws://127.0.0.1:")
        with ws_client.connect(replay.url, subprotocols=["foxglove.sdk.v1",
                                                           "foxglove.websocket.v1"],
                               open_timeout=10) as ws:
            channels = {}
            deadline = 50
            while len(channels) < 2 and deadline:
                deadline -= 1
                msg = json.loads(ws.recv(timeout=10))
                if msg.get("op") == "advertise":
                    for ch in msg["channels"]:
                        channels[ch["topic"]] = ch
            assert channels["/tf"]["schemaName"] == "foxglove.FrameTransforms"
            assert channels["/tf"]["encoding"] == "protobuf"
            assert channels["/robot/signals"]["encoding"] == "json"
            assert "/robot/control" not in channels
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 7, "channelId": channels["/tf"]["id"]}]}))
            time.sleep(1.0)  # the server registers the subscription asynchronously
            sender = threading.Thread(target=replay.play, kwargs={"rate": 0.0}, daemon=True)
            sender.start()
            got = []
            while len(got) < 3:
                frame = ws.recv(timeout=10)
                if isinstance(frame, bytes) and frame[0] == 0x01:  # MessageData
                    sub, t = struct.unpack_from("<IQ", frame, 1)
                    assert sub == 7
                    got.append((t, frame[13:]))
            sender.join(timeout=10)
    finally:
        replay.close()
    from mcap.reader import make_reader

    with open(path, "rb") as fh:
        recorded = [(m.log_time, m.data) for _, ch, m in make_reader(fh).iter_messages()
                    if ch.topic == "/tf"]
    assert got == recorded


def test_a_broken_artefact_skips_its_channel_and_never_fails_the_run(tmp_path, capsys):
    from peghole_cli.config import Config
    from peghole_cli.recording.mcap_io import iter_messages
    from peghole_cli.viz.foxglove_scene import FoxgloveScene

    (tmp_path / "scan").mkdir()
    (tmp_path / "scan" / "views.json").write_text(json.dumps(
        {"views": [{"index": 0, "capture_time_ns": 5}]}))
    (tmp_path / "detect").mkdir()
    (tmp_path / "detect" / "detections.json").write_text(json.dumps(
        {"images": [{"view": "0", "side": "left", "detections": [{"score": 0.9}]}]}))
    with RecordingWriter(tmp_path / "r.mcap") as w:
        FoxgloveScene(w, Config(), tmp_path).stage_end("detect", 9)
    assert "foxglove channels: stage detect skipped (KeyError" in capsys.readouterr().err
    logged = [m.json()["message"] for m in iter_messages(tmp_path / "r.mcap")
              if m.topic == "/log/foxglove"]
    assert len(logged) == 1 and "box_xyxy" in logged[0]


def test_foxglove_live_sends_each_message_as_it_is_recorded(tmp_path):
    """``--foxglove-live``: the recording is unchanged and a connected client gets the decodable
    channels' messages as they are written."""
    from peghole_cli.viz.foxglove_server import LiveRecording

    live = LiveRecording(RecordingWriter(tmp_path / "live.mcap"), port=0)
    try:
        with ws_client.connect(live.url, subprotocols=["foxglove.sdk.v1",
                                                        "foxglove.websocket.v1"],
                               open_timeout=10) as ws:
            json.loads(ws.recv(timeout=10))  # serverInfo
            frames = fx.RigFrames(np.eye(4), np.eye(4), np.eye(4))
            tf = fx.frame_transforms(frames.transforms(np.eye(4), np.zeros(7)), 1_000_000)
            live.write_raw("/tf", tf, 1_000_000)  # advertises /tf
            live.write_raw("/robot/control", b"\x00" * 16, 1_000_000)  # peghole-only: not sent
            channels = {}
            while "/tf" not in channels:
                msg = json.loads(ws.recv(timeout=10))
                if msg.get("op") == "advertise":
                    channels |= {c["topic"]: c for c in msg["channels"]}
            assert "/robot/control" not in channels
            ws.send(json.dumps({"op": "subscribe", "subscriptions": [
                {"id": 3, "channelId": channels["/tf"]["id"]}]}))
            time.sleep(1.0)  # the server registers the subscription asynchronously
            live.write_raw("/tf", tf, 2_000_000)
            while True:
                frame = ws.recv(timeout=10)
                if isinstance(frame, bytes) and frame[0] == 0x01:
                    sub, t = struct.unpack_from("<IQ", frame, 1)
                    assert (sub, t, frame[13:]) == (3, 2_000_000, tf)
                    break
    finally:
        live.close()
    from mcap.reader import make_reader

    with open(tmp_path / "live.mcap", "rb") as fh:
        got = [(ch.topic, m.log_time) for _, ch, m in make_reader(fh).iter_messages()]
    assert got == [("/tf", 1_000_000), ("/robot/control", 1_000_000), ("/tf", 2_000_000)]
