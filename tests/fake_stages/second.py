"""A test stage (as "reconstruct") that reads the output of the first (as "detect")."""

import json

from peghole_cli.stages.context import StageContext

VERSION = "1"
RUNS: list[str] = []


def run(ctx: StageContext) -> dict:
    RUNS.append("second")
    v = json.loads((ctx.input_dir("detect") / "value.json").read_text())["value"]
    (ctx.out_dir / "double.json").write_text(json.dumps({"double": 2 * v}))
    return {"double": 2 * v, "success": v < 0.9}
