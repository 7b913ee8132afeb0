"""``peghole check`` and ``peghole backends`` tell the truth about the hardware path."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def peghole(*args, env_extra=None, timeout=300):
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", **(env_extra or {})}
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], capture_output=True,
                          text=True, timeout=timeout, env=env, cwd=ROOT, stdin=subprocess.DEVNULL)


def test_backends_names_the_missing_driver_and_its_install_command():
    # this interpreter without panda_py: find_spec does not find it, the import fails
    code = ("import importlib.util, sys; sys.modules['panda_py'] = None; "
            "importlib.util.find_spec = (lambda f: (lambda name, *a: None if name == 'panda_py' "
            "else f(name, *a)))(importlib.util.find_spec); "
            "from peghole_cli.cli import main; sys.exit(main(['backends']))")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0
    row = next(line for line in r.stdout.splitlines() if line.startswith("libfranka_stub"))
    assert "missing" in row and "pip install 'peghole[panda]'" in row


def test_backends_says_which_libfranka_is_installed():
    pytest.importorskip("panda_py")
    r = peghole("backends")
    row = next(line for line in r.stdout.splitlines() if line.startswith("libfranka_stub"))
    assert row.split()[1] == "ok" and "libfranka 0.9.2" in row and "pyrealsense2" in row


def test_check_at_a_cell_without_robot_or_camera_says_what_is_missing():
    pytest.importorskip("panda_py")
    # 127.0.0.1:1337 has nothing listening: refused at once (never a real address in a test)
    r = peghole("check", "-c", "configs/panda.yaml", "--set", "backend.robot_ip=127.0.0.1")
    assert r.returncode == 1
    assert "Traceback" not in r.stderr
    lines = r.stdout.splitlines()
    assert any(line.startswith("ok") and "libfranka" in line and "0.9.2" in line for line in lines)
    assert any(line.startswith("MISSING") and "robot" in line and "unreachable" in line
               for line in lines)
    assert any(line.startswith("MISSING") and "camera" in line for line in lines)


@pytest.mark.slow
def test_check_the_emulated_cell_end_to_end():
    pytest.importorskip("panda_py")
    r = peghole("check", "-c", "configs/panda-emulated.yaml")
    assert r.returncode == 0, r.stdout + r.stderr[-2000:]
    out = r.stdout
    assert "protocol version 5" in out and "client libfranka 0.9.2" in out
    assert "software_device" in out and "IR 1+2 Y8 1280x720" in out
