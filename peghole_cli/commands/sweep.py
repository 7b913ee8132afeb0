"""``peghole sweep``: Monte-Carlo trials over placements and varied config keys."""

from __future__ import annotations

import signal
from pathlib import Path

import click

from peghole_cli.pipeline.graph import STAGE_NAMES


def _sigterm(signum, frame):
    # A cluster scheduler stops a job with SIGTERM: stop like Ctrl-C (workers stopped, the
    # report of what finished written, resumable).
    raise KeyboardInterrupt


@click.command(name="sweep", help="""Run Monte-Carlo trials of the pipeline: trial i uses
scene.seed = SEED_START + i and the --vary values drawn from that seed.  Each trial is a run dir
DIR/trial-NNNN; DIR/trials.csv, DIR/summary.json and DIR/plots/ hold the results.  Running the same
command again resumes: finished trials are skipped.  Exit 0 when every trial succeeded, 1 when
some failed, 2 for a bad option, config or --vary.""")
@click.option("-c", "--config", "config", type=click.Path(path_type=Path), default=None,
              help="Base YAML config of every trial (default: configs/default.yaml if it exists).")
@click.option("--spec", "spec_file", type=click.Path(path_type=Path), default=None,
              help="A sweep file with a top-level `sweep:` mapping (config, trials, seed_start, "
                   "vary, set, workers, executor, address, out, until, cell_seed, "
                   "share_calibration); "
                   "command-line options override it.")
@click.option("--trials", type=int, default=None, help="Number of trials.")
@click.option("--seed-start", "seed_start", type=int, default=None,
              help="scene.seed of trial 0 (default 0).")
@click.option("--vary", multiple=True, metavar="KEY=DIST",
              help="Vary a config key: choice(a,b,...), uniform(lo,hi), normal(mu,sigma) or a "
                   "fixed value (repeatable).")
@click.option("--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE",
              help="Override a config value in every trial (repeatable).")
@click.option("--workers", type=int, default=None, help="Trials in parallel (default 1).")
@click.option("--executor", type=click.Choice(["local", "ray"]), default=None,
              help="local: worker processes on this machine (default); ray: one Ray task per "
                   "trial (pip install 'peghole[ray]').")
@click.option("--address", default=None,
              help="Ray cluster to join (e.g. ray://head:10001 or auto); default: start a local "
                   "Ray.")
@click.option("--until", type=click.Choice(STAGE_NAMES), default=None,
              help="Run each trial's pipeline up to this stage (default: insert).")
@click.option("--cell-seed", "cell_seed", default=None, metavar="N|trial",
              help="scene.cell_seed of every trial: the cell (plant perturbations, camera mount, "
                   "calibration) they share, so they share one calibration; `trial`: each trial "
                   "its own cell (cell seed = its scene.seed). Default: the config's "
                   "scene.cell_seed, else SEED_START.")
@click.option("--no-share-calibration", "no_share", is_flag=True, default=None,
              help="Calibrate in every trial even where the calibrate stage key is the same.")
@click.option("--retry-failed", is_flag=True, default=None,
              help="On resume, rerun the trials that failed instead of keeping their results.")
@click.option("--out", type=click.Path(path_type=Path), default=None,
              help="Sweep directory (required here or in the sweep file).")
def sweep_cmd(config, spec_file, trials, seed_start, vary, overrides, workers, executor, address,
              until, cell_seed, no_share, retry_failed, out):
    from peghole_cli.commands.common import resolve_config_path
    from peghole_cli.sweep.driver import run_sweep
    from peghole_cli.sweep.spec import merge_options, read_sweep_file

    file_opts = read_sweep_file(spec_file) if spec_file is not None else {}
    cli = {"config": config, "trials": trials, "seed_start": seed_start, "vary": vary,
           "overrides": overrides, "workers": workers, "executor": executor, "address": address,
           "until": until, "cell_seed": cell_seed, "share_calibration": False if no_share else None,
           "retry_failed": True if retry_failed else None, "out": out}
    if config is None and "config" not in file_opts:
        cli["config"] = resolve_config_path(None)
    spec = merge_options(file_opts, cli)
    old = signal.signal(signal.SIGTERM, _sigterm)
    try:
        summary = run_sweep(spec)
    finally:
        signal.signal(signal.SIGTERM, old)
    return 0 if summary["n_success"] == summary["n_trials"] else 1
