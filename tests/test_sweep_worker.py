"""The local executor when a worker process dies (a segfault, the OOM killer): that trial is a
crash, every other trial runs to the end.  Kept in its own small module: the spawned workers
import it to find the task function."""

from __future__ import annotations

import os
import time


def _maybe_die(task: dict) -> dict:
    if task["die"]:
        os._exit(3)  # no exception, no cleanup: the process is gone
    time.sleep(0.2)
    return {"i": task["i"], "pid": os.getpid()}


def test_a_dying_worker_is_a_crash_of_its_own_trial_only():
    from peghole_cli.sweep.executors import LocalExecutor

    tasks = [{"i": i, "die": i == 2} for i in range(5)]
    got = {t["i"]: r for t, r in LocalExecutor(2).run(
        _maybe_die, tasks, lambda t, why: {"i": t["i"], "crash": why})}
    assert sorted(got) == [0, 1, 2, 3, 4]
    assert "died" in got[2]["crash"]
    assert all("pid" in got[i] for i in (0, 1, 3, 4))  # the bystanders ran to the end
