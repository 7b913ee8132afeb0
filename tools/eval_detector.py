"""Compare hole detectors on several held-out splits: `tools/bench_detector.py` for each model and
split, then one Markdown table (and the JSON of every run).

    .venv/bin/python tools/eval_detector.py \
        --model shipped=builtin --model new=/tmp/new.onnx \
        --split plain=datasets/holes:test --split randomized=datasets/holes_rand:test \
        --out .bench/eval

A split is NAME=DATA_DIR[:test|val] (a `tools/make_detection_dataset.py` output).  Rows: one per
(split, model): AP50, recall / precision at the operating threshold, centre error mean / p95 of
the matched detections, recall per hole interior (randomized worlds, ``scene.appearance``), and
the network's latency (network + decode + NMS, 640 x 480 median).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "tools"))

import bench_detector  # noqa: E402


def _pair(text: str, what: str) -> tuple[str, str]:
    name, sep, value = text.partition("=")
    if not sep or not name or not value:
        raise SystemExit(f"--{what} {text!r}: expected NAME=VALUE")
    return name, value


def _fmt(v, nd: int = 4) -> str:
    return "—" if v is None else f"{v:.{nd}f}"


def row(split: str, model: str, r: dict) -> str:
    c = r["centre_error_px"]
    kinds = r.get("by_hole_interior", {})
    per = " / ".join(f"{k} {_fmt(v['recall'], 3)} ({v['positives']})"
                     for k, v in sorted(kinds.items()))
    lat = r.get("latency_ms", {}).get("640x480", {})
    return (f"| {split} | {model} | {r['AP50']:.4f} | {r['recall']:.4f} / {r['precision']:.4f} | "
            f"{_fmt(c['mean'], 3)} / {_fmt(c['p95'], 3)} | {per} | "
            f"{_fmt(lat.get('detect_median'), 1)} |")


def _same_run(r: dict, data: Path, which: str, model: str) -> bool:
    from peghole_cli.vision.detector import resolve_model

    sha = hashlib.sha256(resolve_model(model).read_bytes()).hexdigest()
    return (r.get("split") == which and Path(r.get("data", "")).resolve() == data.resolve()
            and r.get("model_sha256") == sha)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", action="append", required=True, metavar="NAME=PATH|builtin")
    ap.add_argument("--split", action="append", required=True, metavar="NAME=DIR[:test|val]")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--limit", type=int, default=0)
    ap.add_argument("--out", type=Path, default=ROOT / ".bench" / "eval")
    ap.add_argument("--reuse", action="store_true",
                    help="Keep a (split, model) result already in --out when it was measured on "
                         "the same data and model file (benchmarks run elsewhere, in parallel).")
    a = ap.parse_args(argv)
    models = [_pair(m, "model") for m in a.model]
    splits = []
    for s in a.split:
        name, spec = _pair(s, "split")
        root, _, which = spec.rpartition(":") if spec.endswith((":test", ":val")) else (spec, "",
                                                                                        "test")
        if not (Path(root) / which / "index.json").is_file():
            raise SystemExit(f"--split {s!r}: no {Path(root) / which / 'index.json'}")
        splits.append((name, Path(root), which))
    a.out.mkdir(parents=True, exist_ok=True)
    lines = ["| split | model | AP50 | recall / precision | centre error mean / p95 [px] | "
             "recall per hole interior (positives) | network 640×480 median [ms] |",
             "|---|---|---|---|---|---|---|"]
    results: dict[str, dict] = {}
    for sname, data, which in splits:
        for mname, path in models:
            out = a.out / f"{sname}__{mname}.json"
            if a.reuse and out.is_file() and _same_run(json.loads(out.read_text()), data, which,
                                                       path):
                r = json.loads(out.read_text())
                results[f"{sname}/{mname}"] = r
                lines.append(row(sname, mname, r))
                continue
            argv_b = ["--data", str(data), "--split", which, "--model", path,
                      "--threads", str(a.threads), "--out", str(out)]
            if a.limit:
                argv_b += ["--limit", str(a.limit)]
            bench_detector.main(argv_b)
            r = json.loads(out.read_text())
            results[f"{sname}/{mname}"] = r
            lines.append(row(sname, mname, r))
    table = "\n".join(lines)
    (a.out / "table.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
