"""Cleanup that never hides the failure it cleans up after."""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator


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
