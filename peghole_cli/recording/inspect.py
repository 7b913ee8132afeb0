"""A human-readable account of a recording (``peghole replay --info``)."""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path

from peghole_cli.errors import RecordingError
from peghole_cli.recording.mcap_io import iter_messages, read_metadata


def describe(path: str | Path) -> str:
    p = Path(path)
    complete = True
    try:
        msgs = list(iter_messages(p))
    except RecordingError:
        msgs = list(iter_messages(p, partial=True))  # raises for a non-MCAP or missing file
        complete = False
    counts: Counter[str] = Counter()
    stages = []
    t0 = t1 = None
    for m in msgs:
        counts[m.topic] += 1
        t0 = m.log_time_ns if t0 is None else min(t0, m.log_time_ns)
        t1 = m.log_time_ns if t1 is None else max(t1, m.log_time_ns)
        if m.topic == "/pipeline/stage":
            e = m.json()
            stages.append(f"  {e.get('event'):<5} {e.get('stage'):<12} key "
                          f"{str(e.get('key'))[:12]}")
    lines = [f"recording: {p}",
             f"state: {'complete' if complete else 'TRUNCATED or corrupt: readable prefix only'}",
             f"messages: {len(msgs)}"]
    if t0 is not None and t1 is not None:
        lines.append(f"robot time: {t0 / 1e9:.3f} s .. {t1 / 1e9:.3f} s")
    if complete:
        meta = read_metadata(p).get("peghole", {})
        if meta:
            lines.append(f"verb: {meta.get('verb')}  git: {meta.get('git_revision', '')[:12]}  "
                         f"peghole {meta.get('version.peghole')}")
            lines += _platform_lines(meta)
    lines.append("topics:")
    lines += [f"  {t:<28} {n}" for t, n in sorted(counts.items())]
    if stages:
        lines.append("stage events:")
        lines += stages
    return "\n".join(lines)


def _platform_lines(meta: dict[str, str]) -> list[str]:
    from peghole_cli.recording import platform

    rec = {k[len("platform."):]: v for k, v in meta.items() if k.startswith("platform.")}
    if not rec:
        return ["platform: not recorded (made before platform fingerprints): a replay compares "
                "within tolerance"]
    here = platform.fingerprint()
    same = rec.get("fingerprint") == here
    verdict = ("this machine: a replay here is bit-exact" if same
               else f"this machine is {here}: a replay here compares within tolerance")
    lines = [f"platform: fingerprint {rec.get('fingerprint')} ({verdict})"]
    lines += [f"  {k:<32} {v}" for k, v in rec.items() if k != "fingerprint"]
    if not same:
        lines += [f"  differs here: {d}" for d in platform.differences(rec)]
    return lines


def summary_json(path: str | Path) -> str:
    return json.dumps({"description": describe(path)})
