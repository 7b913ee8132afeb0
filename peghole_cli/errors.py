"""Error classes that decide the exit code.

- `UserError` (and subclasses): bad usage or bad input (config, images, recordings, commands).
  The CLI prints the message and exits 2, without a traceback.
- `TaskFailed`: the task itself failed (insertion unsuccessful, replay diverged): exit 1.
- `Terminated`: SIGTERM (what a cluster scheduler sends), raised like Ctrl-C's
  KeyboardInterrupt so that the same cleanup runs: exit 143 (128 + 15), where Ctrl-C exits 130.

And `cleanup`, which runs an undo step without letting its failure hide the first one.
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator


class UserError(Exception):
    exit_code = 2


class ConfigError(UserError):
    """A config file or ``--set`` override is wrong."""


class BackendUnavailable(UserError):
    """An unknown backend name, or a backend whose optional dependencies are missing."""


class StageNotImplemented(UserError):
    """A stage that this version of peghole does not have yet."""


class StageInputMissing(UserError):
    """A stage needs the artefacts of an earlier stage that has not run."""


class RecordingError(UserError):
    """A recording is missing, truncated or corrupt."""


class InputError(UserError):
    """A bad input file (image, model, ...)."""


class TaskFailed(Exception):
    exit_code = 1


class Terminated(KeyboardInterrupt):
    """SIGTERM arrived; a KeyboardInterrupt so that every ``finally`` and Ctrl-C path runs."""

    exit_code = 143


@contextlib.contextmanager
def cleanup(undo: Callable[[], object]) -> Iterator[None]:
    """Run ``undo`` when the block ends, however it ends.

    A plain ``finally: undo()`` replaces the block's exception with ``undo``'s own when both
    fail: the report then names the second failure, a consequence, instead of the first (a
    replay that diverged inside the block, then again in the cleanup call). Here the block's
    exception is the one that propagates; ``undo``'s is attached as a note.
    """
    try:
        yield
    except BaseException as exc:
        try:
            undo()
        except Exception as later:  # noqa: BLE001 - the first failure is the one to report
            exc.add_note(f"(cleanup also failed: {type(later).__name__}: {later})")
        raise
    undo()
