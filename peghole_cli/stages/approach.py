"""Stage approach (paper §III-C, eqs. (6)-(8)): bring the peg tip to P1, aligned with the hole axis.

Input: ``localize/holes.json``, written by the localize stage, in this format (base frame = the
robot base Σ, SI units, matrices row-major)::

    {
      "target": 0,                         # index of the hole to insert into (into "holes")
      "holes": [
        {
          "index": 0,
          "p_base_m": [x, y, z],           # hole centre O_h on the top surface
          "a_base": [ax, ay, az],          # unit OUTWARD hole axis a_h (the surface normal)
          "T_base_hole": [[...], ...],     # 4x4 Σh: origin O_h, z = a_h; x = the direction in
                                           #   which the surface curves (the profile tangent),
                                           #   if known: the gripper's fingers are turned
                                           #   perpendicular to it (approach.k_finger_alignment).
                                           #   Optional, built from p and a (x then arbitrary)
          "uncertainty_mm": 0.3,           # optional: 1-sigma position uncertainty
          "diameter_m": 0.0124             # optional
        }, ...
      ],
      "T_flange_pegtip": [[...], ...]      # optional 4x4 Σp in the flange frame used for the
                                           #   localisation; default: the nominal peg tip
    }

The controller (`control.approach.ApproachController`) follows quintics P(now) → P0 → P1 with
P0 = O_h + (Δ1 + pre_approach) a_h and P1 = O_h + Δ1 a_h, as the secondary task of eq. (8), while
the primary task aligns a_p with the insertion direction -a_h.

Outputs: ``result.json`` (final joints, tip pose, P1, convergence), ``log.npz`` (the 1 kHz log),
``fig9_alignment.png`` (the paper's Fig. 9 for the approach).  Metrics: ``alignment_error_sq``
(sigma1 of eq. (6) at the end), ``position_error_mm`` (|p_p - P1|, both from the controller's
model), and in simulation the same against the true hole and the true peg tip.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from peghole_cli.control.realtime import no_gc_pauses
from peghole_cli.errors import InputError

VERSION = "3"


# --------------------------------------------------------------------------- holes.json


def frame_from_axis(p: np.ndarray, a: np.ndarray) -> np.ndarray:
    """A 4x4 frame with origin p and z = a (x: the base x axis made orthogonal, else base y)."""
    z = np.asarray(a, dtype=float) / np.linalg.norm(a)
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, np.cross(z, x), z, p
    return T


def parse_holes(doc: dict) -> tuple[int, np.ndarray, np.ndarray | None]:
    """(target index, T_base_hole of the target (4x4, z = outward axis), T_flange_pegtip | None)."""
    try:
        holes = doc["holes"]
        target = int(doc.get("target", 0))
        hole = next(h for h in holes if int(h["index"]) == target)
    except (KeyError, TypeError, ValueError, StopIteration):
        raise InputError("holes.json: needs 'holes' (list with 'index', 'p_base_m', 'a_base') "
                         "and a 'target' that is one of their indices") from None
    p = np.asarray(hole["p_base_m"], dtype=float)
    a = np.asarray(hole["a_base"], dtype=float)
    if p.shape != (3,) or a.shape != (3,) or not np.isfinite(p).all() or np.linalg.norm(a) < 1e-9:
        raise InputError(f"holes.json: hole {target}: bad p_base_m or a_base")
    a = a / np.linalg.norm(a)
    if "T_base_hole" in hole:
        T = np.asarray(hole["T_base_hole"], dtype=float)
        if T.shape != (4, 4) or abs(T[:3, 2] @ a - 1.0) > 1e-6:
            raise InputError(f"holes.json: hole {target}: T_base_hole must be 4x4 with z = a_base")
        T = T.copy()
        T[:3, 3] = p
    else:
        T = frame_from_axis(p, a)
    T_fp = doc.get("T_flange_pegtip")
    return target, T, (np.asarray(T_fp, dtype=float) if T_fp is not None else None)


def load_target(ctx) -> tuple[int, np.ndarray, np.ndarray]:
    """Target hole frame and the peg tip frame to use, from ``localize/holes.json``."""
    from peghole_cli.scene.tool import nominal_T_flange_pegtip

    path = Path(ctx.input_dir("localize")) / "holes.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: cannot read the localized holes ({exc})") from None
    target, T_h, T_fp = parse_holes(doc)
    if T_fp is None:
        T_fp = nominal_T_flange_pegtip(ctx.config.scene.peg)
    return target, T_h, T_fp


# --------------------------------------------------------------------------- running


def run_approach(robot, model, T_flange_pegtip: np.ndarray, T_base_hole: np.ndarray, cfg):
    """Run the approach controller to P1 of ``T_base_hole`` with `ApproachConfig` ``cfg``."""
    from peghole_cli.control.approach import ApproachController, approach_waypoints

    p_h, a_h = T_base_hole[:3, 3], T_base_hole[:3, 2]
    waypoints = approach_waypoints(p_h, a_h, cfg.delta1_m, cfg.pre_approach_m, cfg.duration_s,
                                   cfg.final_duration_s)
    ctl = ApproachController(model, T_flange_pegtip, -a_h, waypoints, k=cfg.k_alignment,
                             K=np.asarray(cfg.K_position), tol_sigma1=cfg.alignment_tolerance,
                             tol_position_m=cfg.position_tolerance_m,
                             settle_timeout_s=cfg.settle_timeout_s,
                             x_hole=T_base_hole[:3, 0], k_finger=cfg.k_finger_alignment)
    with no_gc_pauses():
        final = robot.control_joint_velocities(ctl)
    return ctl.result(), final


def matching_true_hole(gt, T_base_hole_est: np.ndarray) -> np.ndarray:
    """The true hole frame nearest the estimated one (metrics only).  Not ``gt.holes[target]``:
    the estimated holes are numbered in their own sorted order, which a spurious or a missed hole
    shifts against the true one."""
    d = [np.linalg.norm(h.T_base_hole[:3, 3] - T_base_hole_est[:3, 3]) for h in gt.holes]
    return gt.holes[int(np.argmin(d))].T_base_hole


def true_errors(gt, T_base_hole_est: np.ndarray, O_T_EE: np.ndarray, delta1_m: float) -> dict:
    """Ground-truth metrics: true tip vs the true P1, true a_p vs the true -a_h (of the true hole
    nearest the estimated target)."""
    from peghole_cli.control.clik import alignment_error

    T_h = matching_true_hole(gt, T_base_hole_est)
    T_tip = O_T_EE @ gt.T_flange_pegtip
    P1 = T_h[:3, 3] + delta1_m * T_h[:3, 2]
    return {"alignment_error_sq_true": alignment_error(-T_h[:3, 2], T_tip[:3, 2]),
            "position_error_mm_true": float(np.linalg.norm(T_tip[:3, 3] - P1) * 1e3)}


def plot_alignment(path: Path, t_s: np.ndarray, sigma1: np.ndarray, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 3.2), dpi=100)
    ax.semilogy(t_s, np.maximum(sigma1, 1e-16))
    ax.set_xlabel("t [s]")
    ax.set_ylabel(r"$\sigma_1$ (eq. 6)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def run(ctx) -> dict:
    from peghole_cli.control.model import PandaModel

    cfg = ctx.section
    target, T_h, T_fp = load_target(ctx)
    model = PandaModel.from_config(ctx.config)
    robot = ctx.backend.robot
    ctx.log(f"approach to hole {target}: P1 {np.round((T_h[:3, 3] + cfg.delta1_m * T_h[:3, 2]) * 1e3, 1)} mm")
    res, final = run_approach(robot, model, T_fp, T_h, cfg)
    P1 = T_h[:3, 3] + cfg.delta1_m * T_h[:3, 2]
    T_tip = final.O_T_EE @ T_fp
    np.savez(ctx.out_dir / "log.npz", **{k: v for k, v in res.log.items() if k != "step_us"})
    ctx.write_json("result.json", {
        "target": target, "converged": res.converged, "q_final_rad": final.q.tolist(),
        "T_base_pegtip": T_tip.tolist(), "P1_base_m": P1.tolist(),
        "a_insert_base": (-T_h[:3, 2]).tolist(), "T_base_hole": T_h.tolist(),
        "T_flange_pegtip": T_fp.tolist(),
    })
    plot_alignment(ctx.out_dir / "fig9_alignment.png", res.log["t_s"], res.log["sigma1"],
                   "Peg alignment error during the approach")
    metrics = {
        "alignment_error_sq": res.alignment_error_sq,
        "position_error_mm": res.position_error_m * 1e3,
        "converged": res.converged,
        "duration_s": res.duration_s,
        "control_step_us_p99": float(np.percentile(res.log["step_us"], 99)),
    }
    gt = ctx.ground_truth()
    if gt is not None:
        metrics.update(true_errors(gt, T_h, final.O_T_EE, cfg.delta1_m))
    if not res.converged:
        ctx.log(f"approach did not converge: sigma1 {res.alignment_error_sq:.2e}, "
                f"|p - P1| {res.position_error_m * 1e3:.3f} mm")
    return metrics
