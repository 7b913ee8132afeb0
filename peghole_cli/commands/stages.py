"""The stage verbs: ``run``, ``scan``, ``reconstruct``, ``insert``."""

from __future__ import annotations

import sys

import click

from peghole_cli.commands.common import load, stage_options
from peghole_cli.pipeline.graph import STAGE_NAMES, VERBS, upstream


def _verb(name: str, help_: str):
    @click.command(name=name, help=help_)
    @stage_options
    @click.option("--live", is_flag=True,
                  help="Show the robot moving in meshcat while it runs (simulated backends).")
    @click.option("--foxglove-live", is_flag=True,
                  help="Also stream the recording as it is written to Foxglove's WebSocket "
                       "server on ws://127.0.0.1:8765.")
    @click.option("--dry-run", is_flag=True,
                  help="Check the config, backend, model files and run folder, print what would "
                       "run, and write nothing.")
    def command(config_path, overrides, run_dir, force, from_stage, only, live, foxglove_live,
                dry_run):
        from peghole_cli.errors import UserError

        for opt, value in (("--from", from_stage), ("--only", only)):
            if value is not None and value not in STAGE_NAMES:
                raise UserError(f"{opt} {value}: unknown stage; stages: {', '.join(STAGE_NAMES)}")
        if only is not None and only not in VERBS[name]:
            raise UserError(f"--only {only}: not a stage of `peghole {name}` "
                            f"({', '.join(VERBS[name])})")
        path, cfg = load(config_path, overrides)  # before the heavy imports: a bad config is quick
        from peghole_cli.pipeline.preflight import check_run, claim_run_dir
        from peghole_cli.pipeline.runner import Runner
        from peghole_cli.pipeline.session import (
            Invocation,
            default_run_dir,
            execute,
            print_summary,
            resume_command,
        )

        inv = Invocation(verb=name, targets=VERBS[name], config=cfg, config_path=path,
                         run_dir=run_dir or default_run_dir(path), overrides=tuple(overrides),
                         force=force, from_stage=from_stage, only=only, live=live,
                         foxglove_live=foxglove_live)
        # Everything is checked before the run folder is touched: the config (above), the
        # run folder, the plan (--only needs current inputs), backend, drivers, model files.
        needed = {t for t in inv.targets} | {u for t in inv.targets for u in upstream(t)}
        check_run(cfg, inv.run_dir, tuple(s for s in STAGE_NAMES if s in needed),
                  stage_names=STAGE_NAMES)
        plan = Runner(cfg, inv.run_dir).plan(inv.targets, force=force, from_stage=from_stage,
                                              only=only)
        if live and not cfg.recording.enabled:
            raise UserError("--live needs the recording (recording.enabled: true)")
        if foxglove_live and not cfg.recording.enabled:
            raise UserError("--foxglove-live needs the recording (recording.enabled: true)")
        if dry_run:
            for stage, forced in plan:
                click.echo(f"{stage:<12} {'run' if forced else 'run unless up to date'}")
            click.echo(f"checks passed; nothing written ({inv.run_dir})")
            return 0
        claim_run_dir(inv.run_dir)
        try:
            result = execute(inv)
        except BaseException as exc:
            if not isinstance(exc, UserError) or "not implemented" not in str(exc):
                print(f"resume with: {resume_command(inv)}", file=sys.stderr)
            raise
        print_summary(result)
        if result.task_failed:
            print(f"failed: {result.failure}", file=sys.stderr)
            print(f"resume with: {resume_command(inv)} --force", file=sys.stderr)
            return 1
        return 0

    return command


run_cmd = _verb("run", "Run the whole pipeline: " + " → ".join(VERBS["run"]) + ".")
scan_cmd = _verb("scan", "Calibrate the stereo camera and the hand-eye transform, then scan the "
                         "workpiece (stages calibrate, scan).")
reconstruct_cmd = _verb("reconstruct", "Detect the holes, reconstruct the surface by stereo "
                                       "3D-DIC and localize the holes (detect, reconstruct, "
                                       "localize).")
insert_cmd = _verb("insert", "Approach the target hole and insert the peg under admittance "
                             "control (approach, insert).")
