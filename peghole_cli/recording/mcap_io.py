"""MCAP writer and reader for peghole recordings (zstd chunks, JSON messages).

The writer registers each topic's schema and channel lazily, on its first message.  The reader
turns every way a file can be broken (missing, not MCAP, truncated, CRC mismatch, bad JSON) into
a `RecordingError` that names the file and what is wrong; `iter_messages(..., partial=True)`
yields the readable prefix of a file that was cut mid-run.
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from peghole_cli.errors import RecordingError
from peghole_cli.recording.codec import dumps
from peghole_cli.recording.schemas import topic as topic_of

PROFILE = "peghole"
LIBRARY = "peghole-recorder/1"
METADATA_TOPIC = "/peghole/metadata"
"""The run's metadata again as a message: inside a chunk, so covered by its CRC."""


class RecordingWriter:
    """Writes JSON messages to an MCAP file; a context manager."""

    def __init__(self, path: str | Path, chunk_size: int = 1024 * 1024):
        self.path = Path(path)
        self._fh = open(self.path, "wb")
        self._writer = Writer(self._fh, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile=PROFILE, library=LIBRARY)
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self._sequence = 0
        self._closed = False

    def _channel(self, name: str) -> int:
        cid = self._channels.get(name)
        if cid is None:
            t = topic_of(name)
            sid = self._schemas.get(t.schema_name)
            if sid is None:
                sid = self._writer.register_schema(
                    name=t.schema_name, encoding=t.schema_encoding, data=t.schema_data)
                self._schemas[t.schema_name] = sid
            cid = self._writer.register_channel(topic=name, message_encoding=t.encoding,
                                                schema_id=sid)
            self._channels[name] = cid
        return cid

    def write(self, topic: str, message: dict, time_ns: int) -> None:
        self.write_raw(topic, dumps(message), time_ns)

    def write_raw(self, topic: str, data: bytes, time_ns: int) -> None:
        self._sequence += 1
        self._writer.add_message(self._channel(topic), log_time=int(time_ns), data=data,
                                 publish_time=int(time_ns), sequence=self._sequence)

    def metadata(self, name: str, data: dict[str, str]) -> None:
        self._writer.add_metadata(name, {k: str(v) for k, v in data.items()})

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.finish()
            self._fh.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    schema: str
    log_time_ns: int
    sequence: int
    data: bytes

    def control_block(self) -> list:
        from peghole_cli.recording.codec import decode_control_block

        return decode_control_block(self.data)

    def json(self) -> dict:
        try:
            return json.loads(self.data)
        except (ValueError, UnicodeDecodeError) as exc:
            raise RecordingError(
                f"message on {self.topic} at t={self.log_time_ns} ns is not valid JSON: {exc}"
            ) from None


def _open(path: str | Path) -> bytes:
    p = Path(path)
    if not p.exists():
        raise RecordingError(f"{p}: recording not found")
    if p.is_dir():
        raise RecordingError(f"{p}: is a directory, not an MCAP recording")
    data = p.read_bytes()
    if not data.startswith(b"\x89MCAP0\r\n"):
        raise RecordingError(f"{p}: not an MCAP file (bad magic)")
    return data


def _broken(p: str | Path, exc: Exception) -> RecordingError:
    kind = type(exc).__name__
    return RecordingError(f"{p}: recording is truncated or corrupt ({kind}: {exc})")


def iter_messages(path: str | Path, topics: list[str] | None = None, *,
                  partial: bool = False) -> Iterator[RecordedMessage]:
    """Messages in file order.

    With ``partial=False`` the file must be complete and its CRCs valid.  With ``partial=True``
    the records are streamed without the summary, and reading stops quietly at the first
    unreadable record (the readable prefix of a cut recording).
    """
    data = _open(path)
    if not partial and not data.endswith(b"\x89MCAP0\r\n"):
        raise RecordingError(f"{path}: recording is truncated (no MCAP footer); "
                             "`peghole replay --info` shows its readable prefix")
    stream = io.BytesIO(data)
    try:
        if partial:
            yield from _stream_messages(stream, topics)
            return
        reader = make_reader(stream, validate_crcs=True)
        for schema, channel, msg in reader.iter_messages(topics=topics, log_time_order=False):
            yield RecordedMessage(channel.topic, schema.name if schema else "", msg.log_time,
                                  msg.sequence, msg.data)
    except (McapError, EOFError, ValueError, KeyError, OSError, AssertionError) as exc:
        raise _broken(path, exc) from None
    except Exception as exc:  # zstd and struct errors have no common base
        if type(exc).__module__.split(".")[0] in {"zstandard", "struct", "_struct", "mcap"}:
            raise _broken(path, exc) from None
        raise


def _stream_messages(stream: io.BytesIO, topics: list[str] | None) -> Iterator[RecordedMessage]:
    from mcap.records import Channel, Message, Schema
    from mcap.stream_reader import StreamReader

    schemas: dict[int, str] = {}
    channels: dict[int, Channel] = {}
    try:
        for record in StreamReader(stream, skip_magic=False, emit_chunks=False,
                                   validate_crcs=True).records:
            if isinstance(record, Schema):
                schemas[record.id] = record.name
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message):
                ch = channels.get(record.channel_id)
                if ch is None or (topics is not None and ch.topic not in topics):
                    continue
                yield RecordedMessage(ch.topic, schemas.get(ch.schema_id, ""), record.log_time,
                                      record.sequence, record.data)
    except Exception:  # noqa: BLE001 - the readable prefix ends at the first broken record
        return


def read_metadata(path: str | Path) -> dict[str, dict[str, str]]:
    data = _open(path)
    try:
        reader = make_reader(io.BytesIO(data))
        return {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    except Exception as exc:  # noqa: BLE001
        raise _broken(path, exc) from None


def read_verified_metadata(path: str | Path) -> dict[str, str]:
    """The ``peghole`` metadata, checked against its CRC-protected copy on `METADATA_TOPIC`.

    MCAP metadata records have no CRC, so a flipped byte there would go unnoticed; the copy in
    a chunk is validated by the chunk's CRC. Recordings made before the copy existed return the
    record as it is, with ``"integrity": "unchecked"``.
    """
    meta = read_metadata(path).get("peghole")
    if not meta:
        raise RecordingError(f"{path}: no peghole metadata (config) in this recording")
    copy = None
    for m in iter_messages(path, topics=[METADATA_TOPIC]):
        copy = m.json()
        break
    if copy is None:
        return {**meta, "integrity": "unchecked (recorded before metadata copies)"}
    copy = {k: str(v) for k, v in copy.items()}
    if copy != meta:
        bad = sorted(k for k in set(copy) | set(meta) if copy.get(k) != meta.get(k))
        raise RecordingError(f"{path}: the metadata record was altered after recording "
                             f"(differs from its CRC-checked copy in: {', '.join(bad[:5])})")
    return {**meta, "integrity": "verified"}


def replace_atomically(tmp: Path, final: Path) -> None:
    os.replace(tmp, final)


def iter_control_periods(path: str | Path, *, partial: bool = False):
    """Every recorded control period as ``(state, command or None)``, in order."""
    for m in iter_messages(path, ["/robot/control"], partial=partial):
        yield from m.control_block()
