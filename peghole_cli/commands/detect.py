"""``peghole detect IMAGE...``."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("detect")
@click.argument("images", nargs=-1, required=True, type=click.Path(path_type=Path))
def detect_cmd(images):
    """Run the hole detector on your own images."""
    from peghole_cli.errors import StageNotImplemented

    raise StageNotImplemented("`peghole detect` is not implemented in this version yet "
                              "(the detector model has not been trained)")
