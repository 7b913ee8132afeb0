"""Where trials run: local worker processes (the default) or Ray tasks.

Both take picklable tasks and a module-level function and yield ``(task, result)`` as each
finishes, in completion order.  Neither schedules anything itself: the process pool hands tasks
to idle workers, Ray places tasks on the cluster's free CPUs.
"""

from __future__ import annotations

import multiprocessing
import os
import signal
from collections.abc import Callable, Iterator
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from peghole_cli.errors import TaskFailed, UserError

Task = dict
Failed = Callable[[Task, str], dict]

# A worker that dies (segfault, out of memory) breaks the whole process pool, and every task
# in flight or queued fails with it.  They run again in a fresh pool; a task caught in
# MAX_BREAKS breakages then runs alone, and only one that breaks a pool of its own is recorded
# as a crash.
MAX_BREAKS = 2
RAY_START_ATTEMPTS = 3


def _worker_init() -> None:
    # Ctrl-C goes to the whole process group; the driver decides, the workers must not die
    # half-way through writing a stage.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")


class LocalExecutor:
    name = "local"

    def __init__(self, workers: int):
        self.workers = workers

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return None

    def run(self, fn: Callable[[Task], dict], tasks: list[Task],
            failed: Failed) -> Iterator[tuple[Task, dict]]:
        todo = list(tasks)
        breaks: dict[int, int] = {}
        while todo:
            # A task caught in two breakages runs alone: only a task that breaks a pool of its
            # own is recorded as the crash (the others in flight or queued were bystanders).
            alone = [t for t in todo if breaks.get(id(t), 0) >= MAX_BREAKS]
            shared = [t for t in todo if breaks.get(id(t), 0) < MAX_BREAKS]
            todo = []
            batches = ([(shared, self.workers)] if shared else []) + [([t], 1) for t in alone]
            for batch, workers in batches:
                for task, kind, res in self._pool(fn, batch, workers):
                    if kind == "done":
                        yield task, res
                    elif kind == "error":
                        yield task, failed(task, res)
                    elif workers == 1 and len(batch) == 1 and breaks.get(id(task), 0) >= MAX_BREAKS:
                        yield task, failed(task, "the worker process died while running this trial")
                    else:
                        breaks[id(task)] = breaks.get(id(task), 0) + 1
                        todo.append(task)

    def _pool(self, fn, batch: list[Task], workers: int) -> Iterator[tuple[Task, str, Any]]:
        pool = ProcessPoolExecutor(max_workers=min(workers, len(batch)),
                                   mp_context=multiprocessing.get_context("spawn"),
                                   initializer=_worker_init)
        pending = {pool.submit(fn, t): t for t in batch}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    task = pending.pop(fut)
                    try:
                        yield task, "done", fut.result()
                    except BrokenProcessPool:
                        yield task, "broken", None
                    except Exception as exc:  # the function itself never raises; pickling might
                        yield task, "error", f"{type(exc).__name__}: {exc}"
        finally:
            _shutdown(pool)


def _shutdown(pool: ProcessPoolExecutor) -> None:
    procs = list(getattr(pool, "_processes", {}).values())
    pool.shutdown(wait=False, cancel_futures=True)
    for p in procs:  # an interrupted sweep leaves no worker writing into its run dirs
        if p.is_alive():
            p.terminate()
    for p in procs:
        p.join(timeout=10)


class RayExecutor:
    """One Ray task per trial; ``max_retries`` reruns a task whose worker or node was lost."""

    name = "ray"

    def __init__(self, workers: int, address: str | None, max_retries: int = 2):
        try:
            import ray
        except ImportError:
            raise UserError("--executor ray needs Ray: pip install 'peghole[ray]'") from None
        self.ray = ray
        self.workers = workers
        self.address = address
        self.max_retries = max_retries
        self._connected = False

    def __enter__(self):
        ray = self.ray
        env = {k: os.environ[k] for k in ("MUJOCO_GL", "PYOPENGL_PLATFORM") if k in os.environ}
        if self.address:
            try:
                ray.init(address=self.address, runtime_env={"env_vars": env} if env else None,
                         log_to_driver=False)
            except ConnectionError as exc:
                raise UserError(f"--address {self.address}: cannot join the Ray cluster "
                                f"({exc})") from None
            self._connected = True  # ray.shutdown() then ends this driver's job, not the cluster
            return self
        if ray.is_initialized():  # a caller's own Ray (e.g. a notebook): use it, leave it up
            return self
        # Ray gives its raylet a fixed 30 s to register; on a loaded machine it can miss that.
        for attempt in range(1, RAY_START_ATTEMPTS + 1):
            try:
                ray.init(num_cpus=self.workers, include_dashboard=False, log_to_driver=False,
                         object_store_memory=100 * 1024 * 1024)
                self._connected = True
                return self
            except Exception as exc:  # noqa: BLE001 - Ray raises plain Exception here
                ray.shutdown()
                if attempt == RAY_START_ATTEMPTS:
                    raise TaskFailed(f"could not start a local Ray ({attempt} tries): "
                                     f"{str(exc).splitlines()[0]}") from None
        return self

    def __exit__(self, *exc):
        if self._connected:
            self.ray.shutdown()

    def run(self, fn: Callable[[Task], dict], tasks: list[Task],
            failed: Failed) -> Iterator[tuple[Task, dict]]:
        ray = self.ray
        remote = ray.remote(num_cpus=1, max_retries=self.max_retries)(fn)
        pending = {remote.remote(t): t for t in tasks}
        try:
            while pending:
                done, _ = ray.wait(list(pending), num_returns=1)
                for ref in done:
                    task = pending.pop(ref)
                    try:
                        yield task, ray.get(ref)
                    except ray.exceptions.RayError as exc:
                        msg = str(exc).strip().splitlines()
                        yield task, failed(task, f"{type(exc).__name__}: {msg[0] if msg else ''}")
        finally:
            for ref in pending:  # interrupted: stop what is still queued or running
                ray.cancel(ref, force=True)


def make_executor(kind: str, workers: int, address: str | None):
    return RayExecutor(workers, address) if kind == "ray" else LocalExecutor(workers)
