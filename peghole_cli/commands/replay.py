"""``peghole replay RECORDING``."""

from __future__ import annotations

from pathlib import Path

import click


@click.command("replay")
@click.argument("recording", type=click.Path(path_type=Path))
@click.option("--run-dir", type=click.Path(path_type=Path), default=None,
              help="Where the re-executed run is written (default: a fresh folder under runs/).")
@click.option("--atol", type=click.FloatRange(min=0.0, max=1e3), default=0.0,
              help="Your own absolute tolerance for commands [rad/s] (default: bit-exact on the "
                   "recording's platform, the documented tolerances on any other).")
@click.option("--strict", is_flag=True,
              help="Bit-exact on any platform (fails on another CPU's last-bit differences).")
@click.option("--info", is_flag=True,
              help="Only list what the recording holds (works on a cut file).")
@click.option("--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE",
              help="Change the recorded config before re-executing (e.g. a gain): what-if replay.")
def replay_cmd(recording, run_dir, atol, strict, info, overrides):
    """Re-execute a recorded run against its recording and report the first divergence."""
    from peghole_cli.recording.inspect import describe

    if info:
        click.echo(describe(recording))
        return 0
    from peghole_cli.pipeline.replay import replay

    if strict and atol:
        raise click.UsageError("--strict and --atol contradict each other: choose one")
    report = replay(recording, run_dir=run_dir, atol=atol, overrides=overrides, strict=strict)
    click.echo(report.text())
    return 0
