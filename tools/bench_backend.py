"""Benchmark the MuJoCo backend: physics and backend overhead per 1 ms control period, and the
time per 1280 x 720 stereo pair.  Prints the figures and writes them to .bench/backend.json.

    python tools/bench_backend.py [--periods 5000] [--pairs 5]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from backends.mujoco.backend import MujocoBackend  # noqa: E402
from peghole_cli.config import Config  # noqa: E402
from peghole_cli.interfaces import JointVelocities  # noqa: E402

REPEATS = 5
"""Each figure is the best of REPEATS runs: the machine is shared, the minimum is the cost."""


def bench_physics(b: MujocoBackend, n: int) -> float:
    """Raw mj_step time per control period [us] (all sub-steps), on a copy of the data."""
    d = mujoco.MjData(b.model)
    d.qpos[:] = b.data.qpos
    n_sub = b.robot.n_sub
    best = np.inf
    for _ in range(REPEATS):
        t = time.perf_counter()
        for _ in range(n * n_sub):
            mujoco.mj_step(b.model, d)
        best = min(best, (time.perf_counter() - t) / n * 1e6)
    return best


def _loop_once(b: MujocoBackend, n: int) -> float:
    cmd = JointVelocities(np.zeros(7))
    last = JointVelocities.finished(np.zeros(7))
    count = [0]

    def cb(state, period_s):
        count[0] += 1
        return last if count[0] >= n else cmd

    t = time.perf_counter()
    b.robot.control_joint_velocities(cb)
    return (time.perf_counter() - t) / n * 1e6


def bench_control_loop(b: MujocoBackend, n: int) -> dict:
    """Per-period time of control_joint_velocities with a trivial callback, minus the callback."""
    total = min(_loop_once(b, n) for _ in range(REPEATS))
    count = [0]

    def cb(state, period_s):
        count[0] += 1
        return None

    t = time.perf_counter()
    for _ in range(n):
        cb(None, 0.001)
    cb_us = (time.perf_counter() - t) / n * 1e6
    return {"period_total_us": total, "callback_us": cb_us, "backend_us": total - cb_us}


def bench_capture(b: MujocoBackend, n: int) -> dict:
    t = time.perf_counter()
    b.camera.capture()
    first = time.perf_counter() - t
    times = []
    for _ in range(n):
        t = time.perf_counter()
        b.camera.capture()
        times.append(time.perf_counter() - t)
    return {"stereo_pair_s": min(times), "stereo_pair_s_median": float(np.median(times)),
            "first_pair_s": first}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=2000)
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--out", default=".bench/backend.json")
    args = ap.parse_args()
    cfg = Config()
    t = time.perf_counter()
    b = MujocoBackend(cfg)
    build_s = time.perf_counter() - t
    res = {"build_s": build_s, "physics_us_per_period": bench_physics(b, args.periods)}
    res.update(bench_control_loop(b, args.periods))
    res["overhead_us_per_period"] = res["backend_us"] - res["physics_us_per_period"]
    res.update(bench_capture(b, args.pairs))
    res.update({"timestep_s": b.model.opt.timestep, "ngeom": int(b.model.ngeom),
                "image": [cfg.camera.width_px, cfg.camera.height_px],
                "mujoco": mujoco.__version__, "MUJOCO_GL": os.environ.get("MUJOCO_GL"),
                "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count()})
    b.close()
    print(f"world build          {res['build_s'] * 1e3:8.1f} ms")
    print(f"physics / period     {res['physics_us_per_period']:8.1f} us")
    print(f"backend / period     {res['backend_us']:8.1f} us  (physics + {res['overhead_us_per_period']:.1f} us overhead; target <= 50)")
    print(f"stereo pair          {res['stereo_pair_s'] * 1e3:8.1f} ms  (first {res['first_pair_s'] * 1e3:.0f} ms; target <= 500)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
