"""The emulated cell: the FCI emulator process, started and stopped by peghole, and its cell port.

`EmulatorProcess.start(config)` writes the resolved config to a temporary file, picks a free
loopback address (so several runs on one machine never share port 1337), starts
``python -m backends.libfranka_stub.fci_emulator`` and waits for its ``ready`` line.  `CellClient`
speaks the emulator's cell port: rendered frames, the nominal camera calibration, the
calibration target and the ground truth (metrics and tests only).
"""

from __future__ import annotations

import json
import os
import random
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
import weakref
from pathlib import Path

import numpy as np

from backends.libfranka_stub import fci_protocol as P
from peghole_cli.errors import BackendUnavailable
from peghole_cli.interfaces import CameraIntrinsics, Extrinsics, NetworkException, StereoCalibration

CELL_PORT = 1339


def _free_loopback(tries: int = 50) -> str:
    rng = random.SystemRandom()
    for _ in range(tries):
        host = f"127.{rng.randint(1, 254)}.{rng.randint(0, 255)}.{rng.randint(1, 254)}"
        ok = True
        for kind, port in ((socket.SOCK_STREAM, P.COMMAND_PORT), (socket.SOCK_DGRAM, P.STATE_PORT),
                           (socket.SOCK_STREAM, CELL_PORT)):
            with socket.socket(socket.AF_INET, kind) as s:
                try:
                    s.bind((host, port))
                except OSError:
                    ok = False
                    break
        if ok:
            return host
    raise BackendUnavailable("no free loopback address for the FCI emulator")


def emulator_args(bc) -> list[str]:
    args = []
    for name in ("latency_ms", "loss", "stall_ms", "stall_motion", "stall_at_s", "reflex",
                 "reflex_motion", "reflex_at_s", "kill_motion", "kill_at_s", "grace_ms"):
        value = getattr(bc, f"emulator_{name}")
        if value:
            args += [f"--{name.replace('_', '-')}", str(value)]
    return args


class EmulatorProcess:
    def __init__(self, proc: subprocess.Popen, host: str, cell_port: int, config_path: Path):
        self.proc, self.host, self.cell_port = proc, host, cell_port
        self._config_path = config_path
        self.stderr_tail: list[str] = []

    @classmethod
    def start(cls, config) -> EmulatorProcess:
        from peghole_cli.config import dump_config

        bc = config.backend
        if bc.emulator_reflex and bc.emulator_reflex not in P.ERROR_INDEX:
            raise BackendUnavailable(f"backend.emulator_reflex {bc.emulator_reflex!r} is not a "
                                     "libfranka error name (e.g. cartesian_reflex)")
        host = _free_loopback() if bc.robot_ip == "auto" else bc.robot_ip
        if not host.startswith("127."):
            raise BackendUnavailable(f"driver fci_emulator listens on a loopback address; "
                                     f"backend.robot_ip is {host}")
        fd, path = tempfile.mkstemp(prefix="peghole-fci-", suffix=".yaml")
        with os.fdopen(fd, "w") as f:
            f.write(dump_config(config))
        env = dict(os.environ)
        env.setdefault("MUJOCO_GL", "egl")
        env.setdefault("PYOPENGL_PLATFORM", "egl")
        cmd = [sys.executable, "-m", "backends.libfranka_stub.fci_emulator", "--config", path,
               "--host", host, "--cell-port", str(CELL_PORT), "--parent-pid", str(os.getpid()),
               *emulator_args(bc)]
        proc = subprocess.Popen(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, env=env,
                                start_new_session=True)
        self = cls(proc, host, CELL_PORT, Path(path))
        weakref.finalize(self, _stop, proc)  # a backend never closed still stops its emulator
        threading.Thread(target=self._drain_stderr, daemon=True).start()
        ready: dict = {}

        def read_ready():
            assert proc.stdout is not None
            for line in proc.stdout:
                if line.startswith("ready "):
                    ready.update(json.loads(line[6:]))
                    return

        t = threading.Thread(target=read_ready, daemon=True)
        t.start()
        t.join(bc.emulator_startup_s)
        if not ready:
            self.close()
            tail = " | ".join(self.stderr_tail[-3:])
            raise BackendUnavailable(f"the FCI emulator did not start within "
                                     f"{bc.emulator_startup_s:.0f} s{': ' + tail if tail else ''}")
        return self

    def _drain_stderr(self) -> None:
        assert self.proc.stderr is not None
        for line in self.proc.stderr:
            self.stderr_tail = (self.stderr_tail + [line.rstrip()])[-20:]
            if os.environ.get("PEGHOLE_FCI_VERBOSE"):
                print(line.rstrip(), file=sys.stderr, flush=True)

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(5)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        for stream in (self.proc.stdout, self.proc.stderr):
            try:
                if stream is not None:
                    stream.close()
            except (OSError, ValueError):
                pass
        self._config_path.unlink(missing_ok=True)


def _stop(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        proc.kill()


class CellClient:
    def __init__(self, host: str, port: int = CELL_PORT, timeout_s: float = 60.0,
                 process: EmulatorProcess | None = None):
        self.addr = (host, port)
        self.timeout_s = timeout_s
        self.sock: socket.socket | None = None
        self.process = process

    def _connect(self) -> socket.socket:
        if self.sock is None:
            self.sock = socket.create_connection(self.addr, timeout=self.timeout_s)
        return self.sock

    def _read(self, n: int) -> bytes:
        assert self.sock is not None
        buf = b""
        while len(buf) < n:
            chunk = self.sock.recv(n - len(buf))
            if not chunk:
                raise ConnectionError("closed")
            buf += chunk
        return buf

    def request(self, op: str, **kw) -> tuple[dict, bytes]:
        try:
            s = self._connect()
            body = json.dumps({"op": op, **kw}).encode()
            s.sendall(struct.pack("<I", len(body)) + body)
            nh, nb = struct.unpack("<II", self._read(8))
            head = json.loads(self._read(nh))
            blob = self._read(nb) if nb else b""
        except (OSError, ConnectionError, ValueError) as exc:
            self.close()
            p = self.process
            if p is not None and p.proc.poll() is not None:  # the robot itself is gone
                raise NetworkException(f"lost the connection to the robot: the FCI emulator "
                                       f"exited (status {p.proc.returncode})") from None
            raise NetworkException(f"lost the connection to the emulated cell "
                                   f"{self.addr[0]}:{self.addr[1]}: {exc}") from None
        if "error" in head:
            raise NetworkException(f"emulated cell: {head['error']}")
        return head, blob

    def info(self) -> dict:
        return self.request("info")[0]

    def calibration(self) -> StereoCalibration:
        c, _ = self.request("calibration")
        mk = lambda d: CameraIntrinsics(d["width"], d["height"], d["fx"], d["fy"], d["ppx"],  # noqa: E731
                                        d["ppy"], tuple(d["coeffs"]))
        return StereoCalibration(mk(c["left"]), mk(c["right"]),
                                 Extrinsics(np.array(c["R"], float), np.array(c["t"], float)))

    def frame(self) -> tuple[np.ndarray, np.ndarray, float]:
        head, blob = self.request("frame")
        h, w = head["height"], head["width"]
        imgs = np.frombuffer(blob, np.uint8).reshape(2, h, w)
        return imgs[0].copy(), imgs[1].copy(), head["time_ns"] / 1e6

    def place_target(self, present: bool) -> None:
        self.request("target", present=bool(present))

    def ground_truth(self):
        from peghole_cli.recording.codec import decode_ground_truth

        return decode_ground_truth(self.request("ground_truth")[0])

    def close(self) -> None:
        if self.sock is not None:
            try:
                self.sock.close()
            except OSError:
                pass
            self.sock = None


_ = time
