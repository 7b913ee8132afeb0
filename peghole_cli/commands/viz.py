"""``peghole viz RUN_DIR``: the run in meshcat, served on 127.0.0.1 or as a self-contained page."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click


@click.command("viz")
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--static", "static_html", type=click.Path(path_type=Path), default=None,
              help="Write a self-contained HTML page (opens from a file, no server) and exit.")
@click.option("--screenshot", "screenshot_png", type=click.Path(path_type=Path), default=None,
              help="With --static: also render the page to this PNG with headless Chromium.")
@click.option("--port", type=int, default=None,
              help="HTTP port of the viewer (default: the first free one from 7000).")
@click.option("--fps", type=float, default=30.0, show_default=True,
              help="Frame rate the recorded motion is decimated to.")
@click.option("--color-by", type=click.Choice(["view", "zncc"]), default="view",
              show_default=True, help="Colour the point clouds by view or by ZNCC.")
@click.option("--serve-seconds", type=float, default=None,
              help="Stop serving after this many seconds (default: until Ctrl-C).")
@click.option("--foxglove", is_flag=True,
              help="Instead of meshcat: play RUN_DIR/recording.mcap through Foxglove's WebSocket "
                   "server (ws://127.0.0.1:PORT, default port 8765).")
@click.option("--rate", type=float, default=1.0, show_default=True,
              help="With --foxglove: playback speed, x robot time (0: as fast as possible).")
@click.option("--loop", is_flag=True, help="With --foxglove: play the recording again and again.")
def viz_cmd(run_dir, static_html, screenshot_png, port, fps, color_by, serve_seconds, foxglove,
            rate, loop):
    """Show a run directory in meshcat: robot and its recorded motion, point clouds, mesh,
    detected holes, peg-tip paths and, in simulation, the true workpiece and holes.

    The viewer listens on 127.0.0.1 only; the server ends with this command.
    """
    from peghole_cli.errors import UserError

    if foxglove:
        from peghole_cli.viz.foxglove_server import serve

        if static_html is not None:
            raise UserError("--foxglove serves the recording; --static is for meshcat")
        return serve(run_dir, port=8765 if port is None else port, rate=rate, loop=loop,
                     serve_seconds=serve_seconds)
    from peghole_cli.viz.artefacts import load_run
    from peghole_cli.viz.scene import default_view, orbit_target_js
    from peghole_cli.viz.server import MeshcatServer

    if screenshot_png is not None and static_html is None:
        raise UserError("--screenshot needs --static FILE.html (it renders that page)")
    if fps <= 0:
        raise UserError(f"--fps {fps}: must be positive")
    art = load_run(run_dir, fps=fps)
    server = None
    if static_html is None:  # start it now: its start-up overlaps building the scene
        server = MeshcatServer(port=port, target_js=orbit_target_js(default_view(art, art.config)),
                               wait=False)
    try:
        return _show(art, server, static_html, screenshot_png, fps, color_by, serve_seconds)
    finally:
        if server is not None:
            server.close()


def _show(art, server, static_html, screenshot_png, fps, color_by, serve_seconds) -> int:
    from peghole_cli.viz.scene import build_scene, orbit_target_js

    buf, view, shown = build_scene(art, fps=fps, color_by=color_by, play=static_html is None)
    for line in shown:
        print(f"  shows {line}")
    for line in art.notes:
        print(f"  skips {line}")
    title = f"peghole viz: {art.run_dir}"
    if static_html is not None:
        buf.write_static_html(static_html, title=title, extra_js=orbit_target_js(view))
        print(f"wrote {static_html} ({static_html.stat().st_size / 1e6:.1f} MB)")
        if screenshot_png is not None:
            from peghole_cli.viz.screenshot import screenshot

            screenshot(static_html, screenshot_png)
            print(f"wrote {screenshot_png}")
        return 0
    from peghole_cli.errors import UserError

    try:
        server.wait_ready()
        buf.send_to(server.zmq_url)
    except RuntimeError as exc:
        raise UserError(f"cannot start the meshcat server: {exc}") from None
    print(f"meshcat: {server.web_url}", flush=True)
    print("serving on 127.0.0.1 only" + (f" for {serve_seconds:g} s" if serve_seconds is not None
                                          else "; Ctrl-C to stop"), flush=True)
    try:
        deadline = None if serve_seconds is None else time.monotonic() + serve_seconds
        while deadline is None or time.monotonic() < deadline:
            if not server.alive():
                print("the meshcat server stopped", file=sys.stderr)
                return 1
            time.sleep(0.1)
    except KeyboardInterrupt:
        print("stopped", file=sys.stderr)
    return 0
