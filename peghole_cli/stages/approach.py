"""Stage approach (paper §III-C, eqs. (6)-(8)): bring the peg tip to P1, aligned with the hole axis.

Input: ``localize/holes.json`` (format in `peghole_cli.control.target`); the hole approached is
the first that ``localize.target_hole`` requests (the insert stage goes on to the others).
The controller (`control.approach`) follows quintics P(now) → P0 → P1 with
P0 = O_h + (Δ1 + pre_approach) a_h and P1 = O_h + Δ1 a_h, as the secondary task of eq. (8),
while the primary task aligns a_p with the insertion direction -a_h.

Outputs: ``result.json`` (final joints, tip pose, P1, convergence), ``log.npz`` (the 1 kHz log),
``fig9_alignment.png`` (the paper's Fig. 9 for the approach).  Metrics: ``alignment_error_sq``
(sigma1 of eq. (6) at the end), ``position_error_mm`` (|p_p - P1|, both from the controller's
model), and in simulation the same against the true hole and the true peg tip.
"""

from __future__ import annotations

import numpy as np

from peghole_cli.control import tasks
from peghole_cli.control.model import PandaModel
from peghole_cli.control.target import load_targets
from peghole_cli.stages.context import StageContext
from peghole_cli.viz.insert_plots import plot_alignment

VERSION = "4"


def run(ctx: StageContext) -> dict:
    cfg = ctx.config.approach
    target = load_targets(ctx.input_dir("localize"), ctx.config.scene.peg,
                          ctx.config.localize.target_hole)[0]
    T_h, T_fp = target.T_base_hole, target.T_flange_pegtip
    P1 = target.P1(cfg.delta1_m)
    ctx.log(f"approach to hole {target.hole_id}: P1 {np.round(P1 * 1e3, 1)} mm")
    out = tasks.approach(ctx.backend.robot, PandaModel.from_config(ctx.config), target, cfg,
                         ctx.ground_truth())
    res, final = out.result, out.final
    np.savez(ctx.out_dir / "log.npz", **{k: v for k, v in res.log.items() if k != "step_us"})
    ctx.write_json("result.json", {
        "target": target.index, "converged": res.converged, "q_final_rad": final.q.tolist(),
        "T_base_pegtip": (final.O_T_EE @ T_fp).tolist(), "P1_base_m": P1.tolist(),
        "a_insert_base": target.a_insert.tolist(), "T_base_hole": T_h.tolist(),
        "T_flange_pegtip": T_fp.tolist(),
    })
    plot_alignment(ctx.out_dir / "fig9_alignment.png", res.log["t_s"], res.log["sigma1"],
                   "Peg alignment error during the approach")
    if not res.converged:
        ctx.log(f"approach did not converge: sigma1 {res.alignment_error_sq:.2e}, "
                f"|p - P1| {res.position_error_m * 1e3:.3f} mm")
    return out.metrics
