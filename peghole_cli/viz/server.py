"""A meshcat server that listens on 127.0.0.1 only and dies with the process that started it.

meshcat-python's server binds its ZeroMQ socket to 127.0.0.1 but its HTTP/websocket server
(tornado ``Application.listen(port)``) to every interface.  `LocalBridge` passes the address to
tornado and serves a viewer page that also points the orbit camera at the scene.

`MeshcatServer` runs ``python -m peghole_cli.viz.server`` as a child process whose stdin is a pipe
from the parent.  The pipe does two jobs:
  - end of file means the parent is gone (normal exit, exception, Ctrl-C, even SIGKILL: the kernel
    closes the write end), and the server stops; `close()` also terminates and reaps it;
  - a live run writes joint positions into it (``b"q"`` + 7 little-endian doubles, one atomic
    write each); the server computes the link placements (pinocchio) and forwards them to the
    browsers.  A pipe write is a single syscall with no helper thread in the writer, and the
    server runs at a lower priority, so its wake-ups do not preempt the control loop.
"""

from __future__ import annotations

import argparse
import atexit
import os
import selectors
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HOST = "127.0.0.1"
LOCAL_HOSTS = r"(127\.0\.0\.1|localhost|\[::1\])"
"""Host header values served (tornado matches them without the port)."""
RECORD = 57
"""Bytes of one live record: b"q" + 7 float64."""


# ============================================================================ child process


def _viewer_page(target_js: str) -> str:
    return f"""<!DOCTYPE html>
<html><head><meta charset="utf-8"><title>peghole viz</title>
<style>body {{ margin: 0; }}
#meshcat-pane {{ width: 100vw; height: 100vh; overflow: hidden; }}</style>
</head><body><div id="meshcat-pane"></div>
<script src="main.min.js"></script>
<script>
var viewer = new MeshCat.Viewer(document.getElementById("meshcat-pane"));
{target_js}
viewer.connect();
</script></body></html>
"""


class _LiveRobot:
    """Visual placements of the robot for a joint configuration (the server's half of --live)."""

    def __init__(self, config_yaml: str):
        import yaml

        from peghole_cli.config import Config
        from peghole_cli.scene.tool import nominal_T_flange_pegtip
        from peghole_cli.viz.robot import RobotVisual
        from peghole_cli.viz.scene import PEG_NODE, ROBOT_PATH

        cfg = Config.model_validate(yaml.safe_load(config_yaml))
        self.visual = RobotVisual(cfg)
        self.T_flange_pegtip = nominal_T_flange_pegtip(cfg.scene.peg)
        self.paths = [f"{ROBOT_PATH}/{n}".encode() for n in self.visual.names] + [PEG_NODE.encode()]

    def transforms(self, q):
        Ts = self.visual.placements(q) + [self.visual.model.fk(q, self.T_flange_pegtip)]
        return zip(self.paths, Ts)


def serve(args: argparse.Namespace) -> None:
    import numpy as np
    import tornado.ioloop
    import tornado.web
    from meshcat.servers.tree import find_node
    from meshcat.servers.zmqserver import (
        VIEWER_HTML,
        VIEWER_ROOT,
        StaticFileHandlerNoCache,
        WebSocketHandler,
        ZMQWebSocketBridge,
    )
    from tornado.routing import AnyMatches, HostMatches, Rule

    from peghole_cli.viz.commands import pack_set_transform

    page = _viewer_page(args.target_js)
    robot = _LiveRobot(args.robot_config) if args.robot_config else None

    class PageHandler(tornado.web.RequestHandler):
        def get(self):
            self.set_header("Cache-Control", "no-store")
            self.write(page)

    class ForeignHostHandler(tornado.web.RequestHandler):
        def prepare(self):
            self.set_status(403)
            self.finish("peghole viz answers only Host: 127.0.0.1 or localhost\n")

    class LocalApplication(tornado.web.Application):
        def listen(self, port, address=None, **kwargs):  # noqa: ARG002 - never all interfaces
            return super().listen(port, address=HOST, **kwargs)

    class LocalBridge(ZMQWebSocketBridge):
        def make_app(self):  # meshcat's routes, our page first
            routes = [
                (r"/static/", PageHandler),
                (r"/static/index.html", PageHandler),
                (r"/static/(.*)", StaticFileHandlerNoCache,
                 {"path": VIEWER_ROOT, "default_filename": VIEWER_HTML}),
                (r"/", WebSocketHandler, {"bridge": self}),
            ]
            # Binding to 127.0.0.1 is not enough against DNS rebinding: a page from
            # evil.example whose name is re-pointed at 127.0.0.1 reaches us with
            # "Host: evil.example". Only our own names are served (tornado matches the Host
            # header without its port); the websocket's default same-origin check then holds.
            return LocalApplication([
                Rule(HostMatches(LOCAL_HOSTS), routes),
                Rule(AnyMatches(), [(r".*", ForeignHostHandler)]),
            ])

        def show_q(self, q):
            assert robot is not None  # only called with a robot to show
            for path, T in robot.transforms(q):
                data = pack_set_transform(path, T)
                self.forward_to_websockets((b"set_transform", path, data))
                find_node(self.tree, [p for p in path.decode().split("/") if p]).transform = data

    bridge = LocalBridge(zmq_url=None, host=HOST, port=args.port)
    loop = bridge.ioloop

    def on_stdin(fd, events):
        data = os.read(fd, RECORD * 1000)  # whole records: each arrived in one atomic write
        if not data:  # the parent is gone
            loop.stop()
            return
        end = len(data) - len(data) % RECORD
        last = data[end - RECORD:end] if len(data) >= RECORD else b""
        if robot is not None and last[:1] == b"q":
            bridge.show_q(np.frombuffer(last[1:], dtype="<f8"))

    loop.add_handler(sys.stdin.fileno(), on_stdin, tornado.ioloop.IOLoop.READ)

    def watch_parent():  # belt and braces: a parent that died but left the pipe open elsewhere
        if os.getppid() != args.parent_pid:
            loop.stop()

    tornado.ioloop.PeriodicCallback(watch_parent, 500).start()
    import signal

    loop.asyncio_loop.add_signal_handler(signal.SIGTERM, loop.stop)
    loop.asyncio_loop.add_signal_handler(signal.SIGINT, loop.stop)
    print(f"zmq_url={bridge.zmq_url}", flush=True)
    print(f"web_url={bridge.web_url}", flush=True)
    # Nothing reads our output after the URLs: a full pipe must never block the server.
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, 1)
    os.dup2(devnull, 2)
    bridge.run()


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description="peghole's local meshcat server (127.0.0.1 only)")
    ap.add_argument("--parent-pid", type=int, required=True)
    ap.add_argument("--port", type=int, default=None)
    ap.add_argument("--target-js", default="")
    ap.add_argument("--robot-config", default="", help="config YAML: accept live joint positions")
    args = ap.parse_args(argv)
    if os.getppid() != args.parent_pid:
        return
    try:
        os.nice(10)  # the viewer yields to the control loop
    except OSError:
        pass
    serve(args)


# ============================================================================ parent side


class MeshcatServer:
    """The server as a child process; a context manager.

    Attributes: zmq_url (REQ/REP commands), web_url (open in a browser), pid.
    With ``wait=False`` the constructor returns as soon as the process is spawned (start-up then
    overlaps the caller's work) and `wait_ready` reads the URLs.
    """

    def __init__(self, port: int | None = None, target_js: str = "", robot_config: str = "",
                 start_timeout_s: float = 60.0, wait: bool = True):
        args = [sys.executable, "-u", "-m", "peghole_cli.viz.server",
                "--parent-pid", str(os.getpid()), "--target-js", target_js]
        if robot_config:
            args += ["--robot-config", robot_config]
        if port is not None:
            args += ["--port", str(port)]
        env = dict(os.environ)
        src = str(Path(__file__).resolve().parents[2])
        env["PYTHONPATH"] = src + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
        self._stderr = tempfile.TemporaryFile()
        self.proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                     stderr=self._stderr, env=env)
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self._stdin, self._stdout = self.proc.stdin, self.proc.stdout
        self.pid = self.proc.pid
        self._stdin_fd = self._stdin.fileno()
        self._dead = False
        os.set_blocking(self._stdin_fd, False)
        atexit.register(self.close)
        self._timeout_s = start_timeout_s
        self.zmq_url = self.web_url = ""
        if wait:
            self.wait_ready()

    def wait_ready(self) -> MeshcatServer:
        """Block until the server printed its URLs; stops it and raises if it cannot start."""
        if not self.zmq_url:
            try:
                urls = self._read_urls(self._timeout_s)
            except BaseException:
                self.close()
                raise
            self.zmq_url, self.web_url = urls["zmq_url"], urls["web_url"]
        return self

    def _read_urls(self, timeout_s: float) -> dict[str, str]:
        urls: dict[str, str] = {}
        deadline = time.monotonic() + timeout_s
        buf = b""
        with selectors.DefaultSelector() as sel:
            sel.register(self._stdout, selectors.EVENT_READ)
            while len(urls) < 2:
                left = deadline - time.monotonic()
                if left <= 0 or not sel.select(left):
                    raise RuntimeError("it did not start in time")
                chunk = os.read(self._stdout.fileno(), 4096)
                if not chunk:
                    self._stderr.seek(0)
                    err = self._stderr.read().decode(errors="replace").strip().splitlines()
                    raise RuntimeError(f"it exited at start (code {self.proc.wait()}): "
                                       + (err[-1] if err else "no message"))
                buf += chunk
                *lines, buf = buf.split(b"\n")
                for line in lines:
                    key, sep, value = line.decode(errors="replace").strip().partition("=")
                    if sep and key in ("zmq_url", "web_url"):
                        urls[key] = value
        return urls

    def send_q(self, payload: bytes) -> bool:
        """One live record (``RECORD`` bytes); False when it was dropped (pipe full, or the
        server gone: a viewer must never break the control loop that feeds it)."""
        if self._dead:
            return False
        if self.proc.poll() is not None:
            # Gone, even if a process it left behind still holds the pipe open (the write would
            # then succeed into the void).
            self._dead = True
            return False
        try:
            os.write(self._stdin_fd, payload)
        except BlockingIOError:
            return False
        except OSError:  # EPIPE / EBADF: the server exited or was closed
            self._dead = True
            return False
        return True

    def alive(self) -> bool:
        return self.proc.poll() is None

    def close(self, timeout_s: float = 5.0) -> None:
        """Stop the server and reap it (close its stdin, SIGTERM, then SIGKILL)."""
        self._dead = True
        try:
            self._stdin.close()
        except OSError:
            pass
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        for stream in (self._stdout, self._stderr):
            if not stream.closed:
                stream.close()
        atexit.unregister(self.close)

    def __enter__(self) -> MeshcatServer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


if __name__ == "__main__":
    main()
