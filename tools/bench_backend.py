"""Benchmark the MuJoCo backend: physics and backend overhead per 1 ms control period, and the
time per 1280 x 720 stereo pair.  Prints the figures and writes them to .bench/backend.json.
``--backend pybullet`` benchmarks the pybullet backend instead: its control period, and a stereo
pair with the EGL renderer plugin and with TinyRenderer, measured in the same run, with how far
their images are from each other (global shift, mean absolute difference).

    python tools/bench_backend.py [--periods 5000] [--pairs 5] [--backend mujoco|pybullet]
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
from peghole_cli.interfaces import Backend, JointVelocities  # noqa: E402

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


def _loop_once(b: Backend, n: int) -> float:
    cmd = JointVelocities(np.zeros(7))
    last = JointVelocities.finished(np.zeros(7))
    count = [0]

    def cb(state, period_s):
        count[0] += 1
        return last if count[0] >= n else cmd

    t = time.perf_counter()
    b.robot.control_joint_velocities(cb)
    return (time.perf_counter() - t) / n * 1e6


def bench_control_loop(b: Backend, n: int) -> dict:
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


def bench_capture(b: Backend, n: int) -> dict:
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


def bench_pybullet(args) -> dict:
    """Control period and a stereo pair per renderer (EGL plugin vs TinyRenderer), same run."""
    import cv2

    from backends.pybullet.backend import PybulletBackend

    res: dict = {"backend": "pybullet"}
    frames = {}
    q_view = np.array([0.0, 0.2, 0.0, -1.9, 0.0, 2.1, 0.785398])
    for renderer in ("egl", "tiny"):
        cfg = Config.model_validate({"backend": {"kind": "pybullet", "renderer": renderer},
                                     "camera": {"noise_sigma_gl": 0.0}})
        t = time.perf_counter()
        try:
            b = PybulletBackend(cfg)
        except RuntimeError as exc:
            print(f"{renderer}: {exc}")
            continue
        res[f"build_s_{renderer}"] = time.perf_counter() - t
        if renderer == "egl":
            res.update(bench_control_loop(b, args.periods))
        b._set_joint_positions(q_view)
        cap = bench_capture(b, args.pairs)
        res.update({f"{k}_{renderer}": v for k, v in cap.items()})
        frames[renderer] = b.camera.capture().left.astype(np.float64)
        b.close()
    if len(frames) == 2:
        (dx, dy), _ = cv2.phaseCorrelate(frames["tiny"], frames["egl"])
        res["egl_vs_tiny_shift_px"] = [dx, dy]
        res["egl_vs_tiny_mean_abs_diff_gl"] = float(np.abs(frames["egl"] - frames["tiny"]).mean())
        res["egl_speedup"] = res["stereo_pair_s_tiny"] / res["stereo_pair_s_egl"]
    import pybullet

    res.update({"image": [cfg.camera.width_px, cfg.camera.height_px],
                "pybullet_api": pybullet.getAPIVersion(),
                "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count()})
    if "backend_us" in res:
        print(f"backend / period     {res['backend_us']:8.1f} us  (control loop, trivial callback)")
    for r in ("egl", "tiny"):
        if f"stereo_pair_s_{r}" in res:
            print(f"stereo pair {r:<5}    {res[f'stereo_pair_s_{r}'] * 1e3:8.1f} ms  "
                  f"(median {res[f'stereo_pair_s_median_{r}'] * 1e3:.0f}, first "
                  f"{res[f'first_pair_s_{r}'] * 1e3:.0f} ms)")
    if "egl_speedup" in res:
        print(f"EGL / TinyRenderer   {res['egl_speedup']:8.1f} x faster; images differ by "
              f"{res['egl_vs_tiny_mean_abs_diff_gl']:.1f} grey levels mean, shift "
              f"({res['egl_vs_tiny_shift_px'][0]:+.3f}, {res['egl_vs_tiny_shift_px'][1]:+.3f}) px")
    return res


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--periods", type=int, default=2000)
    ap.add_argument("--pairs", type=int, default=5)
    ap.add_argument("--backend", choices=("mujoco", "pybullet"), default="mujoco")
    ap.add_argument("--out", default=None, help="default .bench/backend.json "
                    "(.bench/backend_pybullet.json with --backend pybullet)")
    args = ap.parse_args()
    if args.backend == "pybullet":
        res = bench_pybullet(args)
        out = Path(args.out or ".bench/backend_pybullet.json")
        out.parent.mkdir(parents=True, exist_ok=True)
        out.write_text(json.dumps(res, indent=2))
        print(f"wrote {out}")
        return
    args.out = args.out or ".bench/backend.json"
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
    print(f"backend / period     {res['backend_us']:8.1f} us  (physics + "
          f"{res['overhead_us_per_period']:.1f} us overhead; target <= 50)")
    print(f"stereo pair          {res['stereo_pair_s'] * 1e3:8.1f} ms  (first "
          f"{res['first_pair_s'] * 1e3:.0f} ms; target <= 500)")
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
