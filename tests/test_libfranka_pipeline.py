"""The whole pipeline through the hardware path: ``peghole run -c configs/panda-emulated.yaml``.

peghole starts the FCI emulator itself, drives it with the unmodified libfranka 0.9.2 of
panda-python in real time (the emulator's MuJoCo cell behind the robot's network protocol), and
gets its images through a librealsense software_device -- calibrate, scan, detect, reconstruct,
localize, approach, insert.  The error paths (the emulator killed mid-motion, an injected reflex,
a 25 ms stall) must end in one clear line, exit 1, no traceback, and a run folder that resumes.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("panda_py", reason="pip install 'peghole[panda]'")
pytest.importorskip("pyrealsense2", reason="pip install 'peghole[panda]'")

ROOT = Path(__file__).resolve().parents[1]
CONFIG = str(ROOT / "configs" / "panda-emulated.yaml")


def peghole(*args, timeout=900):
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=ROOT, stdin=subprocess.DEVNULL)


@pytest.mark.slow
def test_calibrate_to_insert_through_libfranka_0_9_2_against_the_emulator(tmp_path):
    run_dir = tmp_path / "run"
    r = peghole("run", "-c", CONFIG, "--run-dir", str(run_dir))
    assert r.returncode == 0, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    # what the client connected with: panda-python's bundled libfranka, protocol version 5
    assert "libfranka 0.9.2" in r.stderr and "FCI protocol version 5" in r.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["backend"] == "libfranka_stub"
    insert = summary["stages"]["insert"]
    assert insert.get("success") is True, insert
    assert insert["insertion_depth_mm"] > 25.0 and not insert["reflex"]
    assert summary["stages"]["calibrate"]["n_views_used"] >= 6
    # ... and the run's own recording says so (the 1 kHz periods are encoded after each motion,
    # off the real-time loop)
    from peghole_cli.recording.mcap_io import iter_messages

    gts = [m.json() for m in iter_messages(run_dir / "recording.mcap", ["/ground_truth"])]
    conn = gts[-1]["extras"]["fci_connection"]
    assert conn["libfranka"] == "0.9.2" and conn["protocol_version"] == 5
    assert conn["panda_python"] == "1.1.1" and conn["emulator"]["client_protocol_version"] == 5
    periods = sum(1 for _ in iter_messages(run_dir / "recording.mcap", ["/robot/control"]))
    assert periods > 10


FAULTS = {
    "killed": (["backend.emulator_kill_motion=1", "backend.emulator_kill_at_s=0.2"],
               "lost the connection to the robot"),
    "reflex": (["backend.emulator_reflex=cartesian_reflex", "backend.emulator_reflex_motion=1",
                "backend.emulator_reflex_at_s=0.2"], "cartesian_reflex"),
    "stall": (["backend.emulator_stall_ms=25", "backend.emulator_stall_motion=1",
               "backend.emulator_stall_at_s=0.2"], "communication_constraints_violation"),
}


@pytest.mark.slow
@pytest.mark.parametrize("fault", sorted(FAULTS))
def test_a_fault_ends_in_one_clear_line_and_a_resumable_run(tmp_path, fault):
    sets, expected = FAULTS[fault]
    run_dir = tmp_path / "run"
    args = ["run", "-c", CONFIG, "--run-dir", str(run_dir)]
    for s in sets:
        args += ["--set", s]
    r = peghole(*args, timeout=600)
    assert r.returncode == 1, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    failed = [line for line in r.stderr.splitlines() if line.startswith("failed:")]
    assert len(failed) == 1 and expected in failed[0], r.stderr[-2000:]
    assert "resume with: peghole run" in r.stderr
    assert (run_dir / "config.yaml").is_file()
    assert not (run_dir / "calibrate" / "manifest.json").exists()
