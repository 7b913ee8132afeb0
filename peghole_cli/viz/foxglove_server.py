"""``peghole viz --foxglove RUN_DIR``: a recording played through Foxglove's WebSocket server.

The SDK's server (``foxglove.start_server``) listens on 127.0.0.1 only.  Every channel of the
recording that Foxglove can decode (JSON with a JSON schema, protobuf with its descriptor set) is
advertised with the recording's own schema, and the messages are sent in log-time order at the
recorded pace (``rate`` x robot time), with the server's clock following robot time; the
bit-exact ``/robot/control`` blocks are not sent (only peghole decodes them).  Connect Foxglove
to ``ws://127.0.0.1:PORT`` and import the shipped layout (README, "Foxglove").
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

from peghole_cli.errors import InputError

DECODABLE = {("json", "jsonschema"), ("protobuf", "protobuf")}


@dataclass(frozen=True)
class Track:
    topic: str
    encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


def recording_path(path: Path) -> Path:
    p = Path(path)
    if p.is_dir():
        p = p / "recording.mcap"
    if not p.exists():
        raise InputError(f"{path}: no recording.mcap (run a stage first)")
    return p


def read_tracks(path: Path) -> tuple[dict[int, Track], list[tuple[int, int, bytes]]]:
    """The decodable channels and their messages ``(log_time, channel id, data)`` in time order."""
    import io

    from mcap.reader import make_reader

    from peghole_cli.recording.mcap_io import _open

    data = _open(path)  # the project's checks: exists, MCAP magic
    tracks: dict[int, Track] = {}
    msgs: list[tuple[int, int, bytes]] = []
    try:
        reader = make_reader(io.BytesIO(data))
        for schema, ch, m in reader.iter_messages(log_time_order=True):
            if schema is None or (ch.message_encoding, schema.encoding) not in DECODABLE:
                continue
            if ch.id not in tracks:
                tracks[ch.id] = Track(ch.topic, ch.message_encoding, schema.name, schema.encoding,
                                      bytes(schema.data))
            msgs.append((int(m.log_time), ch.id, bytes(m.data)))
    except Exception as exc:  # noqa: BLE001 - any broken file is one clear line
        raise InputError(f"{path}: cannot read the recording ({type(exc).__name__}: "
                         f"{exc})") from None
    return tracks, msgs


class FoxgloveReplay:
    """The server and one SDK channel per decodable track; `play` sends the messages."""

    def __init__(self, path: Path, port: int = 8765, host: str = "127.0.0.1"):
        import foxglove
        from foxglove import Capability, Channel, Context, Schema

        self.path = recording_path(path)
        self.tracks, self.messages = read_tracks(self.path)
        if not self.messages:
            raise InputError(f"{self.path}: no channel Foxglove can decode")
        self.context = Context()
        self.channels = {cid: Channel(t.topic, schema=Schema(name=t.schema_name,
                                                             encoding=t.schema_encoding,
                                                             data=t.schema_data),
                                      message_encoding=t.encoding, context=self.context)
                         for cid, t in self.tracks.items()}
        try:
            self.server = foxglove.start_server(
                name=f"peghole {self.path}", host=host, port=port, context=self.context,
                capabilities=[Capability.Time],
                session_id=f"peghole-{self.path.stat().st_mtime_ns}")
        except Exception as exc:  # noqa: BLE001 - e.g. the port is taken
            raise InputError(f"cannot start the Foxglove server on {host}:{port}: {exc}") from None
        self.host = host

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.server.port}"

    def play(self, rate: float = 1.0, until: float | None = None) -> int:
        """Send every message once at ``rate`` x recorded pace; returns how many were sent.
        ``until``: a ``time.monotonic()`` deadline."""
        t0 = self.messages[0][0]
        start = time.monotonic()
        sent = 0
        for t, cid, data in self.messages:
            if rate > 0:
                wait = (t - t0) * 1e-9 / rate - (time.monotonic() - start)
                if until is not None and time.monotonic() + max(wait, 0.0) > until:
                    break
                if wait > 0:
                    time.sleep(wait)
            self.server.broadcast_time(t)
            self.channels[cid].log(data, log_time=t)
            sent += 1
        return sent

    def close(self) -> None:
        self.server.stop()


def serve(path: Path, port: int = 8765, rate: float = 1.0, loop: bool = False,
          serve_seconds: float | None = None) -> int:
    if rate < 0:
        raise InputError(f"--rate {rate}: must be >= 0 (0: as fast as possible)")
    replay = FoxgloveReplay(path, port)
    until = None if serve_seconds is None else time.monotonic() + serve_seconds
    print(f"foxglove: {replay.url}  ({len(replay.tracks)} channels, {len(replay.messages)} "
          f"messages of {replay.path})", flush=True)
    print("serving on 127.0.0.1 only; open Foxglove, 'Open connection' -> Foxglove WebSocket "
          "-> this URL, then import the layout peghole_cli/assets/foxglove/peghole.layout.json",
          flush=True)
    try:
        while True:
            replay.play(rate, until)
            if not loop or (until is not None and time.monotonic() >= until):
                break
        while until is None or time.monotonic() < until:  # keep the last state on show
            time.sleep(min(0.2, max(0.0, (until or 1e18) - time.monotonic())))
    except KeyboardInterrupt:
        pass
    finally:
        replay.close()
    return 0


class LiveRecording:
    """A `RecordingWriter` that also sends what it writes, as it is written, to the SDK's
    WebSocket server on 127.0.0.1 (``peghole run --foxglove-live``): the recording is unchanged;
    each decodable topic becomes a live channel on its first message."""

    def __init__(self, writer, port: int = 8765, host: str = "127.0.0.1"):
        import foxglove
        from foxglove import Capability, Context

        self._inner = writer
        self.context = Context()
        self._channels: dict[str, object | None] = {}
        try:
            self.server = foxglove.start_server(
                name="peghole live", host=host, port=port, context=self.context,
                capabilities=[Capability.Time], session_id=f"peghole-live-{writer.path}")
        except Exception as exc:  # noqa: BLE001 - e.g. the port is taken
            raise InputError(f"cannot start the Foxglove server on {host}:{port}: {exc}") from None
        self.url = f"ws://{host}:{self.server.port}"

    def _channel(self, topic: str):
        if topic not in self._channels:
            from foxglove import Channel, Schema

            from peghole_cli.recording.schemas import topic as topic_of

            t = topic_of(topic)
            ch = None
            if (t.encoding, t.schema_encoding) in DECODABLE:
                ch = Channel(topic, schema=Schema(name=t.schema_name, encoding=t.schema_encoding,
                                                  data=t.schema_data),
                             message_encoding=t.encoding, context=self.context)
            self._channels[topic] = ch
        return self._channels[topic]

    def write(self, topic: str, message: dict, time_ns: int) -> None:
        from peghole_cli.recording.codec import dumps

        self.write_raw(topic, dumps(message), time_ns)

    def write_raw(self, topic: str, data: bytes, time_ns: int) -> None:
        self._inner.write_raw(topic, data, time_ns)
        ch = self._channel(topic)
        if ch is not None:
            self.server.broadcast_time(int(time_ns))
            ch.log(data, log_time=int(time_ns))

    def close(self) -> None:
        try:
            self._inner.close()
        finally:
            self.server.stop()

    def __getattr__(self, name: str):  # metadata, path, ...
        return getattr(self._inner, name)
