"""Render a static viz page to PNG with headless Chromium (software WebGL, no GPU, no network)."""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import tempfile
from pathlib import Path

from peghole_cli.errors import UserError

CANDIDATES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


def find_chromium() -> str | None:
    """``$PEGHOLE_CHROMIUM``, else the first Chromium-family browser on PATH."""
    env = os.environ.get("PEGHOLE_CHROMIUM")
    if env:
        return env if Path(env).exists() else None
    for name in CANDIDATES:
        exe = shutil.which(name)
        if exe:
            return exe
    return None


def screenshot(html_path: Path, png_path: Path, size: tuple[int, int] = (1024, 768),
               budget_ms: int = 8000, timeout_s: float = 120.0) -> Path:
    """Load ``html_path`` (a file) in headless Chromium and save what it drew to ``png_path``.

    ``--virtual-time-budget`` lets the page run its scripts and draw before the capture; a fresh
    profile directory keeps runs independent.  SwiftShader gives WebGL without a GPU.
    """
    exe = find_chromium()
    if exe is None:
        raise UserError("no Chromium found (install Debian's `chromium` or set PEGHOLE_CHROMIUM)")
    html_path, png_path = Path(html_path).resolve(), Path(png_path).resolve()
    png_path.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="peghole-chromium-") as profile:
        args = [exe, "--headless", "--no-sandbox", "--disable-gpu", "--enable-unsafe-swiftshader",
                "--use-angle=swiftshader", "--disable-background-networking",
                "--disable-dev-shm-usage", "--no-first-run", "--hide-scrollbars",
                "--mute-audio", f"--user-data-dir={profile}",
                f"--window-size={size[0]},{size[1]}", f"--virtual-time-budget={budget_ms}",
                f"--screenshot={png_path}", html_path.as_uri()]
        # Its own process group, so that no renderer or GPU helper outlives it (timeout or not).
        proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                stdin=subprocess.DEVNULL, start_new_session=True)
        try:
            out, err = proc.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            out, err = "", f"timed out after {timeout_s:g} s"
        finally:
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except (ProcessLookupError, PermissionError):
                pass
            proc.wait()
    if proc.returncode != 0 or not png_path.exists():
        tail = (err or out)[-2000:]
        raise RuntimeError(f"chromium failed (exit {proc.returncode}) rendering "
                           f"{html_path}:\n{tail}")
    return png_path
