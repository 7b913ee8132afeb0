"""The ``peghole`` command: a click group whose subcommands are imported on first use.

``peghole --help`` imports only click; mujoco, pinocchio, onnxruntime and friends load when a
verb that needs them runs.
"""

from __future__ import annotations

import importlib
import signal
import sys
import threading

import click

# verb -> (module, attribute, one-line help shown by --help without importing the module)
_COMMANDS: dict[str, tuple[str, str, str]] = {
    "run": ("peghole_cli.commands.stages", "run_cmd",
            "Run the whole pipeline: calibrate → scan → detect → reconstruct → localize → approach "
            "→ insert."),
    "scan": ("peghole_cli.commands.stages", "scan_cmd",
             "Calibrate the stereo camera and hand-eye, then scan the workpiece."),
    "reconstruct": ("peghole_cli.commands.stages", "reconstruct_cmd",
                    "Detect the holes, reconstruct the surface by 3D-DIC and localize the holes."),
    "insert": ("peghole_cli.commands.stages", "insert_cmd",
               "Approach the target hole and insert the peg under admittance control."),
    "replay": ("peghole_cli.commands.replay", "replay_cmd",
               "Re-execute a recorded run against its recording and report any divergence."),
    "viz": ("peghole_cli.commands.viz", "viz_cmd", "Show a run directory in meshcat."),
    "detect": ("peghole_cli.commands.detect", "detect_cmd",
               "Run the hole detector on your own images."),
    "dic": ("peghole_cli.commands.dic", "dic_cmd",
            "Stereo (or 2-D) DIC of your own image pair: 3-D points, ZNCC, failure reasons."),
    "backends": ("peghole_cli.commands.info", "backends_cmd",
                 "List the backends and whether their dependencies are installed."),
    "check": ("peghole_cli.commands.check", "check_cmd",
              "Tell what a cell has connected (robot, libfranka, camera) and what is missing."),
    "config": ("peghole_cli.commands.info", "config_group",
               "Show the resolved config or its JSON schema."),
    "sweep": ("peghole_cli.commands.sweep", "sweep_cmd",
              "Monte-Carlo trials over placements and varied config keys (local processes or "
              "Ray)."),
}


class LazyGroup(click.Group):
    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(_COMMANDS)

    def get_command(self, ctx: click.Context, name: str) -> click.Command | None:
        if name not in _COMMANDS:
            return None
        module, attr, _ = _COMMANDS[name]
        return getattr(importlib.import_module(module), attr)

    def format_commands(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        rows = [(name, help_) for name, (_, _, help_) in _COMMANDS.items()]
        with formatter.section("Commands"):
            formatter.write_dl(rows)


@click.group(cls=LazyGroup, context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="peghole", prog_name="peghole")
def cli() -> None:
    """peghole: find the holes of a workpiece of unknown pose and insert a peg (0.2 mm clearance).

    The same pipeline runs on MuJoCo, pybullet or a real Panda + D435. Stages write their
    artefacts to a run directory and are skipped when nothing they depend on changed.
    Exit codes: 0 done, 1 the task failed, 2 bad usage or bad input, 130 Ctrl-C,
    143 SIGTERM (both stop cleanly and print the command that resumes).
    """


_TERMINATED = "terminated (SIGTERM): stopped cleanly; completed stages are kept"


def _on_sigterm(signum, frame) -> None:  # noqa: ARG001 - signal handler signature
    from peghole_cli.errors import Terminated

    # Once: a second SIGTERM while the first one's cleanup runs (the recording being closed)
    # is ignored; a scheduler that wants the process gone sends SIGKILL.
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise Terminated()


def main(argv: list[str] | None = None) -> int:
    prev = None
    if threading.current_thread() is threading.main_thread():
        prev = signal.signal(signal.SIGTERM, _on_sigterm)
    try:
        return _main(argv)
    finally:
        if prev is not None:
            signal.signal(signal.SIGTERM, prev)


def _main(argv: list[str] | None) -> int:
    from peghole_cli.errors import TaskFailed, Terminated, UserError

    try:
        rv = cli.main(args=argv, prog_name="peghole", standalone_mode=False)
    except click.exceptions.Exit as exc:
        return exc.exit_code
    except click.ClickException as exc:
        exc.show()
        return exc.exit_code
    except click.exceptions.Abort as exc:  # click turns KeyboardInterrupt into Abort
        if isinstance(exc.__cause__, Terminated):
            click.echo(_TERMINATED, err=True)
            return Terminated.exit_code
        click.echo("aborted", err=True)
        return 130
    except UserError as exc:
        click.echo(f"error: {exc}", err=True)
        return exc.exit_code
    except TaskFailed as exc:
        click.echo(f"failed: {exc}", err=True)
        return exc.exit_code
    except Terminated:
        click.echo(_TERMINATED, err=True)
        return Terminated.exit_code
    except KeyboardInterrupt:
        click.echo("interrupted", err=True)
        return 130
    except Exception as exc:
        from peghole_cli.interfaces import FrankaException

        if not isinstance(exc, FrankaException):
            raise
        # A reflex or limit violation of the robot (libfranka's ControlException and kin): the
        # task failed, the robot is in a defined state; not a bug, so no traceback.
        click.echo(f"failed: the robot stopped: {exc}", err=True)
        return 1
    return rv if isinstance(rv, int) else 0


if __name__ == "__main__":
    sys.exit(main())
