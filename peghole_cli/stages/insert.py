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

Metrics: ``success``; ``insertion_depth_mm``; ``max_force_N`` / ``max_moment_Nm`` (in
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
from peghole_cli.control.target import load_target
from peghole_cli.errors import InputError
from peghole_cli.stages.context import StageContext
from peghole_cli.viz.insert_plots import plot_admittance_error, plot_alignment, plot_wrench

VERSION = "3"


def run(ctx: StageContext) -> dict:
    cfg = ctx.config.insert
    target = load_target(ctx.input_dir("localize"), ctx.config.scene.peg)
    approach_dir = Path(ctx.input_dir("approach"))
    try:
        json.loads((approach_dir / "result.json").read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"approach/result.json: cannot read ({exc})") from None
    backend = ctx.backend
    out = tasks.insert(backend.robot, PandaModel.from_config(ctx.config), target, cfg,
                       ctx.config.approach, ctx.config.scene.peg.length_m, backend.sim_truth(),
                       ctx.ground_truth(), log=ctx.log)
    if out.reflex:
        ctx.log(f"insertion stopped: {out.reflex}")
    log, final = out.log, out.final
    np.savez(ctx.out_dir / "log.npz", **{k: v for k, v in log.items()
                                          if k not in ("step_us", "step_cpu_us")})
    t_ins = log["t_s"]
    plot_wrench(ctx.out_dir / "fig7_wrench.png", t_ins, log["h_filtered"], None)
    plot_admittance_error(ctx.out_dir / "fig8_admittance_error.png", t_ins, log["x_d"], log["x_r"])
    t_all, s_all = t_ins, out.sigma1
    app_log = approach_dir / "log.npz"
    if app_log.exists() and not out.moved_to_P1:
        with np.load(app_log) as a:
            t0 = float(a["t_s"][-1]) if len(a["t_s"]) else 0.0
            t_all = np.concatenate([a["t_s"], t0 + t_ins])
            s_all = np.concatenate([a["sigma1"], out.sigma1])
    plot_alignment(ctx.out_dir / "fig9_alignment.png", t_all, s_all,
                   "Peg alignment error: approach, then insertion")
    T_tip = final.O_T_EE @ target.T_flange_pegtip
    ctx.write_json("result.json", {"target": target.index, "reflex": out.reflex,
                                   "q_final_rad": final.q.tolist(),
                                   "T_base_pegtip": T_tip.tolist(),
                                   "success": out.metrics["success"]})
    return out.metrics
