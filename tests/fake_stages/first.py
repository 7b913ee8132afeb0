"""A test stage: writes a file derived from its config section; counts its runs."""

import json
import os

from peghole_cli.stages.context import StageContext

VERSION = "1"
RUNS: list[str] = []


def run(ctx: StageContext) -> dict:
    RUNS.append("first")
    value = ctx.config.detect.score_threshold
    (ctx.out_dir / "value.json").write_text(json.dumps({"value": value}))
    if os.environ.get("FAKE_STAGE_NONDETERMINISTIC"):  # like a re-scan on hardware
        (ctx.out_dir / "noise.txt").write_text(str(len(RUNS)))
    if os.environ.get("FAKE_STAGE_INTERRUPT") == "first":
        (ctx.out_dir / "half.txt").write_text("half-written")
        raise KeyboardInterrupt
    return {"value": value}
