"""``peghole backends`` and ``peghole config show|schema``."""

from __future__ import annotations

import json

import click

from peghole_cli.commands.common import config_options, load


@click.command("backends")
def backends_cmd():
    """List the backends and whether their dependencies are installed."""
    import backends

    rows = []
    for entry, missing, implemented in backends.status():
        desc = entry.description
        if missing:
            state = f"missing {', '.join(missing)} (pip install 'peghole[{entry.extra}]')"
        elif not implemented:
            state = "not implemented yet"
        elif entry.name == "libfranka_stub":
            state, desc = _libfranka_state()
        else:
            state = "ok"
        rows.append((entry.name, state, desc))
    w0 = max(len(r[0]) for r in rows)
    w1 = max(len(r[1]) for r in rows)
    for name, state, desc in rows:
        click.echo(f"{name:<{w0}}  {state:<{w1}}  {desc}")
    return 0


def _libfranka_state() -> tuple[str, str]:
    """The libfranka_stub row: its drivers, found without connecting to anything."""
    from peghole_cli.commands.check import driver_status

    rows = driver_status()
    missing = [detail for ok, _, detail in rows if not ok]
    desc = ("a real Panda (libfranka 0.9.2 via panda-python) + D435 (pyrealsense2), or the same "
            "cell through the FCI emulator (driver: fci_emulator); `peghole check` tests a cell")
    if missing:
        return "missing: " + "; ".join(missing), desc
    parts = (f"{what} {detail.split(';')[0]}" if what == "libfranka" else detail
             for what, _, detail in ((w, o, d) for o, w, d in rows))
    return "ok (" + ", ".join(parts) + ")", desc


@click.group("config")
def config_group():
    """Show the resolved config or its JSON schema."""


@config_group.command("show")
@config_options
def config_show(config_path, overrides):
    """Print the resolved config (file + --set overrides + defaults) as YAML."""
    from peghole_cli.config import dump_config

    _, cfg = load(config_path, overrides)
    click.echo(dump_config(cfg), nl=False)
    return 0


@config_group.command("schema")
def config_schema_cmd():
    """Print the JSON schema of the config."""
    from peghole_cli.config import config_schema

    click.echo(json.dumps(config_schema(), indent=2))
    return 0
