"""The stage graph: which stages exist, what each reads, and which verbs group them.

A stage module (``peghole_cli.stages.<name>``) provides::

    VERSION = "1"                      # bump when the stage's outputs change for the same inputs
    def run(ctx: StageContext) -> dict  # writes into ctx.out_dir, returns its metrics
    def key_extra(config) -> str       # optional: more key material (e.g. a model file's hash)

A stage reads only the artefacts of its ``inputs`` (``ctx.input_dir(name)``) and the config
sections in ``sections``; those (less the dotted keys in ``ignore``, which it provably does not
depend on), its version and its inputs' keys make its key.

Rules that keep every run replayable bit-exactly (``peghole replay``):
- never branch on ``config.backend.kind``; ``ctx.ground_truth() is not None`` says whether
  ground-truth metrics can be computed;
- no wall-clock values in output files (timings belong in the metrics dict, which is not hashed);
- every random number comes from a generator seeded from the config;
- the same inputs and the same recorded data give the same sequence of robot and camera calls.
"""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType

from peghole_cli.errors import StageNotImplemented, UserError

# Config sections that describe the world a backend stage acts in.
_WORLD = ("backend", "scene", "camera", "robot")


@dataclass(frozen=True)
class StageSpec:
    name: str
    inputs: tuple[str, ...]
    sections: tuple[str, ...]
    uses_backend: bool
    module: str = ""
    ignore: tuple[str, ...] = ()
    """Dotted config keys inside ``sections`` left out of the key: what the stage's outputs do
    not depend on (the calibrate stage and the placement; tests/test_cell_seed.py shows it)."""

    @property
    def module_name(self) -> str:
        return self.module or f"peghole_cli.stages.{self.name}"

    def load(self) -> ModuleType:
        try:
            mod = importlib.import_module(self.module_name)
        except ModuleNotFoundError as exc:
            if exc.name == self.module_name:
                raise StageNotImplemented(
                    f"stage {self.name!r} is not implemented in this version of peghole yet"
                ) from None
            raise
        if not hasattr(mod, "run"):
            raise StageNotImplemented(f"stage {self.name!r} ({self.module_name}) has no run()")
        return mod


STAGES: tuple[StageSpec, ...] = (
    # The cell is calibrated without the workpiece (see the backends' place_calibration_target):
    # the placement, the workpiece and the trial's seed do not reach it; the cell's seed does
    # (calibrate.key_extra).
    StageSpec("calibrate", (), (*_WORLD, "calibrate"), True,
              ignore=("scene.seed", "scene.cell_seed", "scene.placement", "scene.workpiece")),
    StageSpec("scan", ("calibrate",), (*_WORLD, "scan"), True),
    StageSpec("detect", ("scan",), ("detect",), False),
    StageSpec("reconstruct", ("calibrate", "scan", "detect"), ("reconstruct",), False),
    StageSpec("localize", ("calibrate", "scan", "detect", "reconstruct"), ("localize",), False),
    StageSpec("approach", ("localize",), (*_WORLD, "approach"), True),
    StageSpec("insert", ("localize", "approach"), (*_WORLD, "insert"), True),
)
STAGE_NAMES = tuple(s.name for s in STAGES)

VERBS: dict[str, tuple[str, ...]] = {
    "scan": ("calibrate", "scan"),
    "reconstruct": ("detect", "reconstruct", "localize"),
    "insert": ("approach", "insert"),
    "run": STAGE_NAMES,
}


def spec(name: str, stages: tuple[StageSpec, ...] = STAGES) -> StageSpec:
    for s in stages:
        if s.name == name:
            return s
    raise UserError(f"unknown stage {name!r}; stages: {', '.join(s.name for s in stages)}")


def upstream(name: str, stages: tuple[StageSpec, ...] = STAGES) -> list[str]:
    """All stages ``name`` depends on, transitively, in pipeline order."""
    need: set[str] = set()
    todo = list(spec(name, stages).inputs)
    while todo:
        n = todo.pop()
        if n not in need:
            need.add(n)
            todo.extend(spec(n, stages).inputs)
    return [s.name for s in stages if s.name in need]
