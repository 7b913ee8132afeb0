"""Keep Python's cyclic garbage collector out of a 1 kHz motion.

Every period allocates a few tracked objects (the robot state, the command, tuples), so the
collector's youngest generation fills every hundred periods or so and a collection runs inside
whichever callback made the last allocation: tens of microseconds, and a full collection walks
every object of the process (milliseconds).  On a real Panda a late callback aborts the motion
(``communication_constraints_violation``).  Per-period objects hold no reference cycles, so
reference counting frees them all without the collector; `no_gc_pauses` freezes what exists (so
a collection right after the motion does not walk it either) and turns the collector off until
the motion ends.  (No collection before: a full one costs ~60 ms in a pipeline process, and the
scan moves the arm a few dozen times.)
"""

from __future__ import annotations

import gc
from collections.abc import Iterator
from contextlib import contextmanager


@contextmanager
def no_gc_pauses() -> Iterator[None]:
    """``with no_gc_pauses(): robot.control_joint_velocities(callback)``; restores the collector
    (and unfreezes) afterwards, also on an exception."""
    was_enabled = gc.isenabled()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()
