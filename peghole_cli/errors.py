"""Error classes that decide the exit code.

- `UserError` (and subclasses): bad usage or bad input (config, images, recordings, commands).
  The CLI prints the message and exits 2, without a traceback.
- `TaskFailed`: the task itself failed (insertion unsuccessful, replay diverged): exit 1.
- `Terminated`: SIGTERM (what a cluster scheduler sends), raised like Ctrl-C's
  KeyboardInterrupt so that the same cleanup runs: exit 143 (128 + 15), where Ctrl-C exits 130.
"""

from __future__ import annotations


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
