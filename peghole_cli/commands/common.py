"""Options shared by every verb that runs stages (DESIGN §4)."""

from __future__ import annotations

from pathlib import Path

import click

DEFAULT_CONFIG = Path("configs/default.yaml")


def config_options(f):
    """``-c/--config FILE`` and ``--set key.path=value`` (repeatable)."""
    f = click.option("--set", "overrides", multiple=True, metavar="KEY.PATH=VALUE",
                     help="Override one config value (repeatable), e.g. --set scene.seed=3.")(f)
    f = click.option("-c", "--config", "config_path", type=click.Path(path_type=Path),
                     default=None,
                     help=f"YAML config file (default: {DEFAULT_CONFIG} if it exists, else the "
                          "built-in defaults).")(f)
    return f


def stage_options(f):
    f = config_options(f)
    f = click.option("--run-dir", type=click.Path(path_type=Path), default=None,
                     help="Run directory (default: runs/<config name>).")(f)
    f = click.option("--force", is_flag=True,
                     help="Rerun the stages even if they are up to date.")(f)
    f = click.option("--from", "from_stage", metavar="STAGE", default=None,
                     help="Rerun from this stage on (it and the later stages of the verb).")(f)
    f = click.option("--only", metavar="STAGE", default=None,
                     help="Run this one stage (its inputs must already be up to date).")(f)
    return f


def resolve_config_path(config_path: Path | None) -> Path | None:
    if config_path is not None:
        return config_path
    return DEFAULT_CONFIG if DEFAULT_CONFIG.exists() else None


def load(config_path: Path | None, overrides: tuple[str, ...]):
    from peghole_cli.config import load_config

    path = resolve_config_path(config_path)
    return path, load_config(path, overrides)
