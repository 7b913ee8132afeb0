"""Benchmark of the hardware path: libfranka 0.9.2 (panda-python) against the FCI emulator.

1. The callback's wall time per period through libfranka: from libfranka handing the state to
   Python to the command handed back (state conversion, the controller, the pre-send check), for a
   joint move (peghole's JointTrajectoryFollower), against libfranka's compute budget (~300 us of
   the 1 ms period).  Also what the emulator saw: periods without a fresh command.
2. What libfranka's rate limiter and its 100 Hz low-pass do to the insertion: localize, approach
   and insert rerun on one calibrated, scanned run folder with limit_rate on/off x cutoff
   100/1000 Hz (1000 = off), each in a fresh emulator; figures from the insert stage's metrics.

Usage: python tools/bench_libfranka.py [--quick] [--run-dir DIR]
(--quick: part 1 only.  Without --run-dir part 2 first runs calibrate..approach once, ~1.5 min.)
Prints the figures; no file is written outside the run folder.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
CONFIG = ROOT / "configs" / "panda-emulated.yaml"


def callback_timing(n_moves: int = 4) -> None:
    from backends.libfranka_stub.backend import LibfrankaStubBackend
    from peghole_cli.config import load_config
    from peghole_cli.control.motion import move_joints

    cfg = load_config(CONFIG)
    b = LibfrankaStubBackend(cfg)
    try:
        q0 = b.robot.read_once().q
        offs = np.array([0.3, -0.2, 0.3, 0.3, -0.4, 0.3, 0.5])
        wall0 = time.perf_counter()
        for k in range(n_moves):
            move_joints(b.robot, q0 + (offs if k % 2 == 0 else 0.0), speed_scale=0.5)
        wall = time.perf_counter() - wall0
        t = np.array(b.robot.callback_s) * 1e6
        cell = b._cell
        assert cell is not None  # driver fci_emulator: the backend started the emulated cell
        emu = cell.info()["stats"]
        st = b.robot.stats
        print(f"callback wall time per period through libfranka 0.9.2 ({len(t)} periods, "
              f"{n_moves} joint moves, {wall:.1f} s):")
        print(f"  p50 {np.percentile(t, 50):.1f} us   p99 {np.percentile(t, 99):.1f} us   "
              f"max {t.max():.1f} us   over 300 us: {np.mean(t > 300) * 100:.2f} %")
        u = np.array(b.robot.user_s) * 1e6
        print(f"  of which the controller's call: p50 {np.percentile(u, 50):.1f} us   "
              f"p99 {np.percentile(u, 99):.1f} us (the rest: state conversion, check, command)")
        print(f"  periods the client saw late (>1 ms): {st['late_periods']} of {st['periods']}")
        print(f"  emulator: {emu['lost']} periods without a fresh command of {emu['ticks']} ticks "
              f"(max in a row < 20, else the motion aborts); its own tick p50 "
              f"{emu.get('tick_us_p50', float('nan')):.0f} us p99 "
              f"{emu.get('tick_us_p99', float('nan')):.0f} us; late ticks re-based "
              f"{emu['rebased']}, worst {emu['max_late_ms']:.1f} ms")
    finally:
        b.close()


def peghole(*args: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], capture_output=True,
                          text=True, env=env, cwd=ROOT, stdin=subprocess.DEVNULL, timeout=1200)


def insertion_variants(run_dir: Path | None) -> None:
    if run_dir is None:
        run_dir = Path(tempfile.mkdtemp(prefix="bench-libfranka-")) / "run"
        r = peghole("insert", "-c", str(CONFIG), "--run-dir", str(run_dir))
        if r.returncode != 0:
            print("the preparing run failed:", r.stderr.strip().splitlines()[-1:])
            return
    print(f"insertion on {run_dir} (insert stage rerun, fresh emulator each):")
    print(f"  {'limit_rate':<10} {'cutoff':>7} {'ok':>3} {'depth mm':>9} {'lateral mm':>10} "
          f"{'F max N':>8} {'duration s':>10} {'step p99 us':>11}")
    for limit_rate in (True, False):
        for cutoff in (1000.0, 100.0):
            # the backend section is part of the robot stages' keys: localize, approach and
            # insert run again for each setting (calibrate, scan and reconstruct stay)
            r = peghole("run", "-c", str(CONFIG), "--run-dir", str(run_dir), "--from", "localize",
                        "--set", f"backend.limit_rate={str(limit_rate).lower()}",
                        "--set", f"backend.cutoff_frequency_Hz={cutoff}")
            if r.returncode != 0:
                line = (r.stderr.strip().splitlines() or ["?"])[-1]
                print(f"  {str(limit_rate):<10} {cutoff:>7.0f}  failed: {line[:120]}")
                continue
            m = json.loads((run_dir / "summary.json").read_text())["stages"]["insert"]
            print(f"  {str(limit_rate):<10} {cutoff:>7.0f} "
                  f"{'yes' if m.get('success') else 'no':>3} "
                  f"{m.get('insertion_depth_mm', float('nan')):>9.2f} "
                  f"{m.get('lateral_error_mm', float('nan')):>10.3f} "
                  f"{m.get('max_force_N', float('nan')):>8.2f} "
                  f"{m.get('duration_s', float('nan')):>10.3f} "
                  f"{m.get('control_step_us_p99', float('nan')):>11.1f}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="the callback timing only")
    ap.add_argument("--insertion-only", action="store_true", help="part 2 only")
    ap.add_argument("--run-dir", type=Path, default=None,
                    help="a finished configs/panda-emulated.yaml run folder to rerun insert on")
    args = ap.parse_args()
    try:
        import panda_py  # noqa: F401
        import pyrealsense2  # noqa: F401
    except ImportError:
        print("bench_libfranka: needs pip install 'peghole[panda]'; skipped")
        return 0
    print(f"machine: {os.cpu_count()} cores, load average {os.getloadavg()[0]:.1f}")
    if not args.insertion_only:
        callback_timing()
    if not args.quick:
        insertion_variants(args.run_dir)
    return 0


if __name__ == "__main__":
    sys.exit(main())
