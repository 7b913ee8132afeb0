"""What the Foxglove channels (issue 23) cost in a recording.

    .venv/bin/python tools/foxglove_size.py RUN_DIR/recording.mcap

Prints, per topic, the messages and their uncompressed bytes; then the file rewritten as it is
and rewritten without the Foxglove channels (same writer settings: zstd, 1 MiB chunks), so that
the difference is their compressed cost.  Both rewrites are made in this run (the ratio is
against a baseline measured here, not against a figure from elsewhere).
"""

from __future__ import annotations

import io
import sys
from collections import Counter
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer

from peghole_cli.recording.foxglove import is_foxglove_topic


def rewrite(path: Path, keep) -> int:
    out = io.BytesIO()
    w = Writer(out, chunk_size=1024 * 1024, compression=CompressionType.ZSTD)
    w.start(profile="peghole", library="foxglove_size")
    schemas: dict[int, int] = {}
    channels: dict[int, int] = {}
    with open(path, "rb") as fh:
        for schema, ch, msg in make_reader(fh).iter_messages(log_time_order=False):
            if not keep(ch.topic):
                continue
            if ch.id not in channels:
                schema_id = 0  # a schemaless channel
                if schema is not None:
                    if schema.id not in schemas:
                        schemas[schema.id] = w.register_schema(schema.name, schema.encoding,
                                                               schema.data)
                    schema_id = schemas[schema.id]
                channels[ch.id] = w.register_channel(ch.topic, ch.message_encoding, schema_id)
            w.add_message(channels[ch.id], msg.log_time, msg.data, msg.publish_time,
                          msg.sequence)
    w.finish()
    return len(out.getvalue())


def main(argv: list[str]) -> int:
    if len(argv) != 1:
        print(__doc__.strip().splitlines()[2].strip(), file=sys.stderr)
        return 2
    path = Path(argv[0])
    n: Counter[str] = Counter()
    raw: Counter[str] = Counter()
    with open(path, "rb") as fh:
        for _, ch, msg in make_reader(fh).iter_messages(log_time_order=False):
            n[ch.topic] += 1
            raw[ch.topic] += len(msg.data)
    print(f"{'topic':<32} {'messages':>9} {'raw bytes':>12}  foxglove")
    for t in sorted(raw, key=lambda t: -raw[t]):
        print(f"{t:<32} {n[t]:>9} {raw[t]:>12}  {'yes' if is_foxglove_topic(t) else ''}")
    fox_raw = sum(v for t, v in raw.items() if is_foxglove_topic(t))
    full = rewrite(path, lambda t: True)
    without = rewrite(path, lambda t: not is_foxglove_topic(t))
    print(f"file on disk:                    {path.stat().st_size:>10} bytes")
    print(f"rewritten, all topics:           {full:>10} bytes")
    print(f"rewritten, without Foxglove's:   {without:>10} bytes")
    print(f"Foxglove channels: {fox_raw} bytes raw, {full - without} bytes compressed "
          f"(+{100.0 * (full - without) / without:.1f} % of the recording without them)")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
