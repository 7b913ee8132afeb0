"""Stage insert (paper §III-D, eqs. (9)-(15)): admittance insertion from P1 to P2 = O_h - Δ2 a_h.

Inputs: ``localize/holes.json`` (format in `peghole_cli.control.target`) and
``approach/result.json``.  If the tip is not at P1 when the stage starts (e.g. the run resumed
in a new process and the robot is elsewhere), it first runs the approach controller again.

The controller is `control.insertion` (observer → wrench → low-pass → dead zone → admittance →
eq. (15)); the task around it is `control.tasks.insert`.  The reference x_d(t) is the paper's
quintic to P2, slowed to ``contact_speed_m_s`` where contact is expected (around the rim and
before the seat).

Outputs: ``log.npz`` (the 1 kHz log), ``fig7_wrench.png`` (estimated, filtered wrench),
``fig8_admittance_error.png`` (x_d - x_r), ``fig9_alignment.png`` (sigma1 over approach +
insertion), ``result.json``.  Output files hold only what the controller computed from the robot
states (replayable bit-exactly); timings and the simulator's true wrenches
(`SimulatorTruth`, ``ctx.backend.sim_truth()``) go into the metrics only.

Holes: ``localize.target_hole`` names them (`control.target.requested_holes`: the best, a hole
id, or all of them in the order of their ids); `control.tasks.insert_holes` refuses a hole
whose lateral uncertainty is above ``max_uncertainty_fraction`` of the radial clearance and
withdraws the peg up each hole's axis before the next.  The files above are those of the first
hole inserted into; each further hole's log is ``log_hole<id>.npz``.

Metrics: ``success`` (every requested hole seated); ``per_hole`` (one entry per requested hole:
``hole_id``, ``success``, depth, lateral error and peak true peg force in simulation, observer
error, ``reason`` when not seated or refused); the scalars below are the first requested hole's:
``insertion_depth_mm``; ``max_force_N`` / ``max_moment_Nm`` (in
simulation the TRUE contact wrench on the peg; on hardware the estimate), with ``*_estimated``
beside them; ``max_tool_force_N`` (every arm/tool contact, simulation only); ``duration_s``;
``control_step_us_p99``; ``observer_rms_error_N`` / ``_Nm`` (|h_hat - h_true| against the
wrench of all tool contacts, which is what the joint torques see).  In simulation, success is
judged from ground truth: the true tip at least δ − seat_tolerance below the true hole's top
surface, no reflex.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from peghole_cli.control import tasks
from peghole_cli.control.model import PandaModel
from peghole_cli.control.target import load_targets
from peghole_cli.errors import InputError
from peghole_cli.stages.context import StageContext
from peghole_cli.viz.insert_plots import plot_admittance_error, plot_alignment, plot_wrench

VERSION = "4"


def run(ctx: StageContext) -> dict:
    cfg, scene = ctx.config.insert, ctx.config.scene
    targets = load_targets(ctx.input_dir("localize"), scene.peg, ctx.config.localize.target_hole)
    approach_dir = Path(ctx.input_dir("approach"))
    try:
        json.loads((approach_dir / "result.json").read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"approach/result.json: cannot read ({exc})") from None
    backend = ctx.backend
    holes = tasks.insert_holes(backend.robot, PandaModel.from_config(ctx.config), targets, cfg,
                               ctx.config.approach, scene.peg, scene.workpiece.hole_diameter_m,
                               backend.sim_truth(), ctx.ground_truth(), log=ctx.log)
    inserted = [h for h in holes if h.outcome is not None]
    for k, h in enumerate(inserted):
        if h.outcome is not None and h.outcome.reflex:
            ctx.log(f"insertion into hole {h.target.hole_id} stopped: {h.outcome.reflex}")
        if k > 0 and h.outcome is not None:
            _save_log(ctx.out_dir / f"log_hole{h.target.hole_id}.npz", h.outcome.log)
    if inserted and inserted[0].outcome is not None:
        _plots(ctx.out_dir, inserted[0].outcome, approach_dir, first=holes[0] is inserted[0])
    seat_mm = (scene.peg.length_m - cfg.seat_tolerance_m) * 1e3
    per_hole = [h.record(seat_mm) for h in holes]
    first = holes[0]
    metrics: dict = (dict(first.outcome.metrics) if first.outcome is not None
                     else {"success": False, "reflex": "", "refused": first.refused})
    metrics["success"] = all(h.success for h in holes)
    metrics["per_hole"] = per_hole
    metrics["holes_seated"] = sum(h.success for h in holes)
    metrics["holes_requested"] = len(holes)
    failed = [r for r in per_hole if not r["success"]]
    if failed and (len(holes) > 1 or first.refused):
        metrics["failure"] = (f"{len(failed)} of {len(holes)} holes not seated: "
                              + "; ".join(f"hole {r['hole_id']}: {r['reason']}" for r in failed))
    if len(holes) > 1:
        ctx.log("holes: " + "; ".join(
            f"{r['hole_id']} " + ("seated" if r["success"] else f"not seated ({r['reason']})")
            for r in per_hole))
    last = [h.outcome for h in inserted if h.outcome is not None]
    final = last[-1].final if last else backend.robot.read_once()
    T_tip = final.O_T_EE @ targets[0].T_flange_pegtip
    result = {"target": targets[0].index,
              "reflex": first.outcome.reflex if first.outcome is not None else "",
              "q_final_rad": final.q.tolist(), "T_base_pegtip": T_tip.tolist(),
              "success": metrics["success"]}
    if len(holes) > 1 or first.refused:
        result["per_hole"] = [{"hole_id": h.target.hole_id, "refused": h.refused,
                               "skipped": h.skipped,
                               "reflex": h.outcome.reflex if h.outcome is not None else ""}
                              for h in holes]
    ctx.write_json("result.json", result)
    return metrics


def _save_log(path: Path, log: dict) -> None:
    np.savez(path, **{k: v for k, v in log.items() if k not in ("step_us", "step_cpu_us")})


def _plots(out_dir: Path, out: tasks.InsertionOutcome, approach_dir: Path, first: bool) -> None:
    """log.npz and the paper's Fig. 7-9 of one insertion (with the approach before it in Fig. 9
    when it is the first requested hole's and started at P1)."""
    log = out.log
    _save_log(out_dir / "log.npz", log)
    t_ins = log["t_s"]
    plot_wrench(out_dir / "fig7_wrench.png", t_ins, log["h_filtered"], None)
    plot_admittance_error(out_dir / "fig8_admittance_error.png", t_ins, log["x_d"], log["x_r"])
    t_all, s_all = t_ins, out.sigma1
    app_log = approach_dir / "log.npz"
    if first and app_log.exists() and not out.moved_to_P1:
        with np.load(app_log) as a:
            t0 = float(a["t_s"][-1]) if len(a["t_s"]) else 0.0
            t_all = np.concatenate([a["t_s"], t0 + t_ins])
            s_all = np.concatenate([a["sigma1"], out.sigma1])
    plot_alignment(out_dir / "fig9_alignment.png", t_all, s_all,
                   "Peg alignment error: approach, then insertion")
