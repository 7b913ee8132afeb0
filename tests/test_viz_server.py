"""The viewer's server: listens on 127.0.0.1 and nowhere else, and never outlives its command
(Ctrl-C, SIGKILL of the command, LiveViewer.close)."""

from __future__ import annotations

import base64
import os
import re
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from tests.test_viz_artefacts import make_run_dir

pytestmark = pytest.mark.skipif(not Path("/proc/net/tcp").exists(), reason="needs Linux /proc")


def _ip(hex_addr: str) -> str:
    raw = bytes.fromhex(hex_addr)
    if len(raw) == 4:
        return socket.inet_ntop(socket.AF_INET, raw[::-1])
    return socket.inet_ntop(socket.AF_INET6, b"".join(raw[i:i + 4][::-1] for i in range(0, 16, 4)))


def listening(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every TCP socket the process has in LISTEN state."""
    inodes = set()
    for fd in os.listdir(f"/proc/{pid}/fd"):
        try:
            link = os.readlink(f"/proc/{pid}/fd/{fd}")
        except OSError:
            continue
        if link.startswith("socket:["):
            inodes.add(link[8:-1])
    out = []
    for table in ("tcp", "tcp6"):
        path = Path(f"/proc/{pid}/net/{table}")
        if not path.exists():
            continue
        for line in path.read_text().splitlines()[1:]:
            f = line.split()
            if f[3] == "0A" and f[9] in inodes:  # 0A = LISTEN
                addr, port = f[1].split(":")
                out.append((_ip(addr), int(port, 16)))
    return out


def children(pid: int) -> list[int]:
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            if int(stat.rsplit(")", 1)[1].split()[1]) == pid:
                out.append(int(d))
    return out


def gone(pid: int) -> bool:
    """Exited (reaped, or a zombie nobody reaped yet)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z"
    except OSError:
        return True


def wait_gone(pid: int, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if gone(pid):
            return True
        time.sleep(0.05)
    return gone(pid)


def other_addresses() -> list[str]:
    """This machine's non-loopback IPv4 addresses (where an all-interfaces bind would answer)."""
    addrs: set[str] = set()
    try:
        for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET):
            addrs.add(str(info[4][0]))
    except OSError:
        pass
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            s.connect(("192.0.2.1", 9))  # no packet is sent; picks the outgoing interface
            addrs.add(s.getsockname()[0])
    except OSError:
        pass
    return sorted(a for a in addrs if not a.startswith("127."))


def assert_local_only(pid: int, http_port: int) -> None:
    socks = listening(pid)
    assert socks, "the server listens on nothing"
    assert {a for a, _ in socks} == {"127.0.0.1"}, socks
    assert http_port in {p for _, p in socks}, socks
    for addr in other_addresses():
        with pytest.raises(OSError):
            socket.create_connection((addr, http_port), timeout=2).close()


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_run_dir(tmp_path_factory.mktemp("vizserve"), n_states=60)


def start_viz(run_dir: Path, *extra: str) -> tuple[subprocess.Popen, int, str]:
    """`peghole viz RUN_DIR` in a child process; returns (process, server pid, URL)."""
    cmd = [sys.executable, "-c", "import sys; from peghole_cli.cli import main; sys.exit(main())",
           "viz", str(run_dir), *extra]
    # Ctrl-C as in a terminal: a runner started in the background (`cmd &` without job control)
    # hands SIGINT down ignored, and a Python child then never sees KeyboardInterrupt.
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=Path(__file__).resolve().parents[1],
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert proc.stdout is not None
    lines = []
    deadline = time.monotonic() + 120
    url = None
    while url is None and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        lines.append(line)
        m = re.match(r"meshcat: (http://\S+)", line)
        if m:
            url = m.group(1)
    if url is None:
        proc.kill()
        pytest.fail("peghole viz printed no URL:\n" + "".join(lines) + proc.stdout.read())
    kids = children(proc.pid)
    assert len(kids) == 1, kids
    return proc, kids[0], url


def test_viz_serves_on_loopback_only_and_ctrl_c_ends_the_server(run_dir):
    proc, server, url = start_viz(run_dir, "--serve-seconds", "120")
    try:
        assert url.startswith("http://127.0.0.1:")
        port = int(url.split(":")[2].split("/")[0])
        assert_local_only(server, port)
        assert listening(proc.pid) == []  # the command itself only connects
        page = urllib.request.urlopen(url, timeout=10).read().decode()
        assert "MeshCat.Viewer" in page and "viewer.connect()" in page
        assert "viewer.controls.target.set(" in page
        proc.send_signal(signal.SIGINT)
        assert proc.wait(30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert wait_gone(server), f"server {server} outlived `peghole viz`"


def test_server_ends_when_the_command_is_killed(run_dir):
    proc, server, _ = start_viz(run_dir, "--serve-seconds", "120")
    proc.kill()  # no chance to clean up: the server sees its stdin close
    proc.wait()
    assert wait_gone(server), f"server {server} outlived a SIGKILLed `peghole viz`"


def test_serve_seconds_ends_the_command_and_the_server(run_dir):
    proc, server, _ = start_viz(run_dir, "--serve-seconds", "0.5")
    assert proc.wait(30) == 0
    assert wait_gone(server)


def _server_scene(zmq_url: str) -> tuple[dict[str, list[float]], set[str]]:
    """What a newly opened browser gets: the last transform per path, and the object paths."""
    import umsgpack
    import zmq

    sock: zmq.Socket[bytes] = zmq.Context.instance().socket(zmq.REQ)
    sock.setsockopt(zmq.RCVTIMEO, 10_000)
    sock.connect(zmq_url)
    sock.send(b"get_scene")
    html = sock.recv().decode()
    sock.close(linger=0)
    transforms, objects = {}, set()
    for b64 in re.findall(r"base64,([A-Za-z0-9+/=]+)", html):
        raw = base64.b64decode(b64)
        if b"set_transform" in raw[:24]:
            cmd = umsgpack.unpackb(raw)
            transforms[cmd["path"]] = cmd["matrix"]
        elif b"set_object" in raw[:24]:
            found = re.search(rb"/meshcat/[\w/<>]+", raw)
            assert found is not None, raw[:64]
            objects.add(found.group().decode())
    return transforms, objects


def test_live_viewer_pushes_decimated_configurations_and_cleans_up(run_dir):
    from peghole_cli.config import Config
    from peghole_cli.interfaces import RobotState
    from peghole_cli.viz.live import LiveViewer

    cfg = Config()
    viewer = LiveViewer(cfg, period_ms=60_000, out=None)
    server = viewer.server.pid
    try:
        port = int(viewer.web_url.split(":")[2].split("/")[0])
        assert_local_only(server, port)
        q = np.asarray(cfg.robot.q_home_rad) + np.array([0.3, 0.2, -0.1, 0.25, 0.1, -0.2, 0.4])
        z = np.zeros(7)
        for k in range(1000):  # one period of a 1 kHz loop: a single push
            viewer.on_state(RobotState(k * 1_000_000, q if k == 0 else q + 1.0, z, z, z, np.eye(4)))
        assert (viewer.n_pushed, viewer.n_dropped) == (1, 0)
        expected = viewer.robot.placements(q)
        name = "/meshcat/robot/panda_link6_0"
        idx = viewer.robot.names.index(name.rsplit("/", 1)[1])
        deadline = time.monotonic() + 20
        while True:  # the server applies the push asynchronously
            got = np.array(_server_scene(viewer.server.zmq_url)[0][name]).reshape(4, 4).T
            if np.allclose(got, expected[idx], atol=1e-9) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        np.testing.assert_allclose(got, expected[idx], atol=1e-9)
        # After a stage: the run directory's artefacts join the live scene.
        shown = viewer.show_run_dir(run_dir)
        assert "cloud view_00: 1500 points" in shown
        objects = _server_scene(viewer.server.zmq_url)[1]
        assert {"/meshcat/clouds/view_00", "/meshcat/clouds/view_01",
                "/meshcat/holes/estimate/hole_0/axis"} <= objects, sorted(objects)
        # The server dying (or being killed) never breaks the control loop that feeds it.
        os.kill(server, signal.SIGKILL)
        assert wait_gone(server)
        deadline = time.monotonic() + 10
        while viewer.server.alive() and time.monotonic() < deadline:  # the kernel's exit notice
            time.sleep(0.05)
        viewer._next_ns = 0
        for k in range(3):
            viewer.on_state(RobotState(k, q, z, z, z, np.eye(4)))
            viewer._next_ns = 0
        assert viewer.push_q(q) is False and viewer.n_dropped >= 3
        assert viewer.show_run_dir(run_dir) == []
    finally:
        viewer.close()
    assert wait_gone(server)
