"""What a stage sees while it runs: its config, its input folders, its output folder, the backend.

It lives beside the stages (the pipeline, one layer up, builds it), so that a stage can name
its argument's type without importing upwards.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable, Iterable, Iterator
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, TypeVar

from peghole_cli.errors import StageInputMissing

if TYPE_CHECKING:
    from peghole_cli.config import Config
    from peghole_cli.interfaces import Backend, GroundTruth

T = TypeVar("T")


class Progress:
    """Per-item progress for long stages: a live line on a terminal, a line per item in logs."""

    def __init__(self, stream: IO[str] | None = None, quiet: bool = False):
        self.stream = stream or sys.stderr
        self.quiet = quiet

    def __call__(self, items: Iterable[T], desc: str, total: int | None = None) -> Iterator[T]:
        if total is None:
            try:
                total = len(items)  # type: ignore[arg-type]
            except TypeError:
                total = None
        tty = self.stream.isatty()
        t0 = time.perf_counter()
        i = 0
        for i, item in enumerate(items, 1):
            yield item
            if self.quiet:
                continue
            of = f"/{total}" if total else ""
            line = f"      {desc} {i}{of}  ({time.perf_counter() - t0:.1f} s)"
            if tty:
                self.stream.write("\r" + line)
            else:
                self.stream.write(line + "\n")
            self.stream.flush()
        if tty and i and not self.quiet:
            self.stream.write("\n")

    def log(self, msg: str) -> None:
        if not self.quiet:
            self.stream.write(f"      {msg}\n")
            self.stream.flush()


class StageContext:
    """The arguments of ``stage.run(ctx)``.

    Attributes:
      name: the stage's name.
      config: the whole resolved `Config`; a stage reads its own section as a typed model,
        e.g. ``ctx.config.insert`` (an `InsertConfig`).
      out_dir: the folder to write into (a temporary folder, renamed into place on success).
      progress: ``for x in ctx.progress(items, "views"): ...``; ``ctx.log("...")``.
    """

    def __init__(self, name: str, config: Config, out_dir: Path, input_dirs: dict[str, Path],
                 backend_factory: Callable[[], Backend], progress: Progress,
                 recorder_hook: Callable[[str, dict], None] | None = None):
        self.name = name
        self.config: Config = config
        self.out_dir = out_dir
        self._input_dirs = input_dirs
        self._backend_factory = backend_factory
        self.progress = progress
        self._recorder_hook = recorder_hook

    def input_dir(self, stage: str) -> Path:
        try:
            return self._input_dirs[stage]
        except KeyError:
            raise StageInputMissing(
                f"stage {self.name!r} did not declare {stage!r} as an input") from None

    def read_json(self, stage: str, file: str) -> Any:
        p = self.input_dir(stage) / file
        return json.loads(p.read_text())

    @property
    def backend(self) -> Backend:
        """The (recorded) backend, opened on first use and shared by the stages of one run."""
        return self._backend_factory()

    def ground_truth(self) -> GroundTruth | None:
        """Simulator ground truth for METRICS ONLY (None on hardware); never for control."""
        return self.backend.ground_truth()

    def log(self, msg: str) -> None:
        self.progress.log(msg)

    def record(self, topic: str, message: dict) -> None:
        """Write an extra message (e.g. ``/log/insert``) into the run's recording."""
        if self._recorder_hook is not None:
            self._recorder_hook(topic, message)

    def write_json(self, file: str, obj: Any) -> Path:
        from peghole_cli.recording.codec import to_jsonable

        p = self.out_dir / file
        p.write_text(json.dumps(to_jsonable(obj), indent=2, sort_keys=True) + "\n")
        return p
