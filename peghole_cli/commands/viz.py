"""``peghole viz RUN_DIR``."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("viz")
@click.argument("run_dir", type=click.Path(path_type=Path))
@click.option("--static", "static_html", type=click.Path(path_type=Path), default=None,
              help="Write a self-contained HTML page instead of serving.")
def viz_cmd(run_dir, static_html):
    """Show a run directory in meshcat (bound to 127.0.0.1)."""
    from peghole_cli.errors import StageNotImplemented

    raise StageNotImplemented("`peghole viz` is not implemented in this version yet")
