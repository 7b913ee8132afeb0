"""Live view of a running (simulated) robot: a hook the pipeline calls with every robot state.

`LiveViewer.on_state` is called from the 1 kHz control loop, so it must cost next to nothing:
it compares the wall clock with the next due time and returns; at most once per ``period_ms`` it
writes the 7 joint positions (57 bytes) into the server's stdin pipe, one non-blocking syscall.
The server computes the link placements (pinocchio, same robot description) and forwards them to
the browser, so forward kinematics and message packing never run in the control process.  If the
server lags, the update is dropped, never queued behind the control loop.  The wall clock, not
robot time, paces the pushes: the refresh rate is for a person, and a simulation may run faster
or slower than real time.

Usage::

    with LiveViewer(config) as viewer:        # starts the server, prints the URL
        ... backend loop: viewer.on_state(state) for every RobotState ...
        viewer.show_run_dir(run_dir)          # after a stage: its clouds, holes, paths, truth
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

from peghole_cli.config import Config
from peghole_cli.interfaces import GroundTruth


class LiveViewer:
    """Pushes the robot's configuration to meshcat at most every ``period_ms`` of wall time.

    Attributes:
      web_url: the page to open.
      robot: the `RobotVisual` drawn (same placements the server computes from pushed q).
      n_pushed, n_dropped: pushes sent / dropped because the server was not keeping up.
    """

    def __init__(self, config: Config, *, period_ms: float = 40.0, port: int | None = None,
                 out=sys.stdout):
        from peghole_cli.config import dump_config
        from peghole_cli.scene.tool import nominal_T_flange_pegtip
        from peghole_cli.viz.commands import CommandBuffer
        from peghole_cli.viz.robot import robot_visual
        from peghole_cli.viz.scene import (
            default_view,
            draw_robot,
            draw_table,
            orbit_target_js,
            set_view,
        )
        from peghole_cli.viz.server import MeshcatServer

        self._closed = False
        self._truth: GroundTruth | None = None
        self._out = out
        self.period_ns = int(period_ms * 1e6)
        self.n_pushed = 0
        self.n_dropped = 0
        self._next_ns = 0
        view = default_view(None, config)
        self.server = MeshcatServer(port=port, target_js=orbit_target_js(view),
                                    robot_config=dump_config(config))
        self.web_url = self.server.web_url
        try:
            self.robot = robot_visual(config)
            buf = CommandBuffer()
            set_view(buf, view)
            draw_table(buf, config)
            draw_robot(buf, self.robot, np.asarray(config.robot.q_home_rad, dtype=float),
                       nominal_T_flange_pegtip(config.scene.peg), config)
            buf.send_to(self.server.zmq_url)
        except BaseException:
            self.close()
            raise
        if out is not None:
            print(f"live view: {self.web_url}", file=out, flush=True)

    # ------------------------------------------------------------------ the hook

    def on_state(self, state) -> None:
        """Call with every `RobotState`; pushes at most once per period (wall clock)."""
        now = time.perf_counter_ns()
        if now < self._next_ns:
            return
        self._next_ns = now + self.period_ns
        self.push_q(state.q)

    def push_q(self, q: np.ndarray) -> bool:
        """Send configuration ``q`` now; False if the server was not ready (update dropped)."""
        if not self.server.send_q(b"q" + np.asarray(q, dtype="<f8").tobytes()):
            self.n_dropped += 1
            return False
        self.n_pushed += 1
        return True

    def show_run_dir(self, run_dir: str | Path, color_by: str = "view") -> list[str]:
        """Draw what the run directory holds so far (clouds, mesh, holes, paths, truth).

        Never raises: a viewer problem is reported on ``out`` and the run goes on.  The ground
        truth is read from the growing recording once, then reused.
        """
        from peghole_cli.viz.artefacts import load_run
        from peghole_cli.viz.commands import CommandBuffer
        from peghole_cli.viz.scene import draw_artefacts

        if not self.server.alive():
            return []
        try:
            art = load_run(run_dir, states=False, recording=self._truth is None)
            if self._truth is None:
                self._truth = art.truth
            else:
                art.truth = self._truth
            buf = CommandBuffer()
            shown = draw_artefacts(buf, art, color_by=color_by)
            buf.send_to(self.server.zmq_url, timeout_ms=5000)
            return shown
        except Exception as exc:  # noqa: BLE001 - the viewer is optional, the run is not
            if self._out is not None:
                print(f"live view: cannot show {run_dir}: {exc}", file=self._out, flush=True)
            return []

    # ------------------------------------------------------------------ lifetime

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.server.close()

    def __enter__(self) -> LiveViewer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
