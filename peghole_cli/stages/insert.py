"""Stage insert (paper §III-D, eqs. (9)-(15)): admittance insertion from P1 to P2 = O_h - Δ2 a_h.

Inputs: ``localize/holes.json`` (format in `peghole_cli.stages.approach`) and
``approach/result.json``.  If the tip is not at P1 when the stage starts (e.g. the run resumed
in a new process and the robot is elsewhere), it first runs the approach controller again.

The controller is `control.insertion.InsertionController` (observer → wrench → low-pass → dead
zone → admittance → eq. (15)).  The reference x_d(t) is the paper's quintic to P2, slowed to
``contact_speed_m_s`` where contact is expected (around the rim and before the seat).

Outputs: ``log.npz`` (the 1 kHz log; in simulation with the true contact wrenches),
``fig7_wrench.png`` (estimated, filtered wrench), ``fig8_admittance_error.png`` (x_d - x_r),
``fig9_alignment.png`` (sigma1 over approach + insertion), ``result.json``.  Output files hold
only what the controller computed from the robot states (replayable bit-exactly); timings and
the simulator's true wrenches go into the metrics only.

Metrics: ``success``; ``insertion_depth_mm``; ``max_force_N`` / ``max_moment_Nm`` (in
simulation the TRUE contact wrench on the peg, ``backend.contact_wrench()``; on hardware the
estimate), with ``*_estimated`` beside them; ``max_tool_force_N`` (every arm/tool contact, e.g. the
fingers landing on the sheet at the seat; simulation only); ``duration_s``;
``control_step_us_p99``; ``observer_rms_error_N`` / ``_Nm`` (|h_hat - h_true| over the insertion,
against the wrench of all tool contacts, which is what the joint torques see).  In simulation,
success is judged from ground truth: the true tip at least δ − seat_tolerance below the true hole's
top surface, no reflex.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from peghole_cli.control.realtime import no_gc_pauses
from peghole_cli.errors import InputError
from peghole_cli.interfaces import ControlException
from peghole_cli.stages.approach import (
    load_target,
    matching_true_hole,
    plot_alignment,
    run_approach,
)

VERSION = "3"


def speed_zones(cfg, peg_length_m: float) -> list[tuple[float, float, float]]:
    """Capped-speed zones along the hole axis (z in Σh): around the rim and before the seat."""
    above, below = cfg.rim_zone_m
    seat_top = -(peg_length_m - cfg.seat_zone_m)
    return [(-below, above, cfg.contact_speed_m_s), (-cfg.delta2_m - 0.01, seat_top, cfg.seat_speed_m_s)]


def make_controller(model, T_fp, T_h, cfg, peg_length_m: float, *, admittance: bool = True,
                    probe=None):
    from peghole_cli.control.insertion import InsertionController, InsertionGains, Safety

    safety = Safety(cfg.max_force_N, cfg.max_moment_Nm, cfg.workspace_lateral_m,
                    cfg.workspace_margin_m, np.deg2rad(cfg.max_tilt_deg))
    return InsertionController(
        model, T_fp, T_h, delta2_m=cfg.delta2_m, duration_s=cfg.duration_s,
        gains=InsertionGains.from_config(cfg), safety=safety, hold_s=cfg.hold_s,
        friction=model.friction if cfg.observer_subtract_friction else None,
        admittance=admittance, probe=probe, speed_zones=speed_zones(cfg, peg_length_m),
        pause_force_N=tuple(cfg.pause_force_N),
        seat_z_m=-(peg_length_m - cfg.seat_zone_m), seat_force_N=cfg.dead_zone_force_N,
        max_duration_s=cfg.max_duration_s)


# --------------------------------------------------------------------------- simulator truth


def tool_contact_wrench(backend) -> np.ndarray | None:
    """Wrench of ALL world contacts on the arm and tool (peg, fingers, camera), at the peg tip.

    Simulation metrics only.  Uses ``backend.tool_contact_wrench()`` when the backend offers it,
    else MuJoCo's contacts directly (arm geoms have contype 2 in the MuJoCo backend).
    """
    fn = getattr(backend, "tool_contact_wrench", None)
    if fn is not None:
        return np.asarray(fn(), dtype=float)
    m, d = getattr(backend, "model", None), getattr(backend, "data", None)
    if m is None or d is None or not hasattr(backend, "T_base_pegtip"):
        return None
    import mujoco

    p_tip = backend.T_base_pegtip()[:3, 3]
    h, f6 = np.zeros(6), np.zeros(6)
    for i in range(d.ncon):
        c = d.contact[i]
        arm1, arm2 = m.geom_contype[c.geom1] == 2, m.geom_contype[c.geom2] == 2
        if arm1 == arm2:
            continue
        mujoco.mj_contactForce(m, d, i, f6)
        frame = c.frame.reshape(3, 3)
        f, tau = frame.T @ f6[:3], frame.T @ f6[3:]
        if arm1:  # the contact force acts on geom2
            f, tau = -f, -tau
        h[:3] += f
        h[3:] += tau + np.cross(c.pos - p_tip, f)
    return h


class TruthProbe:
    """Logs the simulator's true wrenches each period (never seen by the controller)."""

    def __init__(self, backend):
        self.backend = backend
        self.has_peg = hasattr(backend, "contact_wrench")
        self.has_tool = tool_contact_wrench(backend) is not None
        self.peg: list[np.ndarray] = []
        self.tool: list[np.ndarray] = []

    @property
    def active(self) -> bool:
        return self.has_peg or self.has_tool

    def __call__(self) -> None:
        if self.has_peg:
            self.peg.append(np.asarray(self.backend.contact_wrench(), dtype=float))
        if self.has_tool:
            self.tool.append(tool_contact_wrench(self.backend))


# --------------------------------------------------------------------------- plots


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_wrench(path: Path, t: np.ndarray, h: np.ndarray, h_true: np.ndarray | None) -> None:
    """Fig. 7: filtered estimated forces (a) and moments (b), task axes (z = hole axis)."""
    plt = _plt()
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), dpi=100, sharex=True)
    for ax, sl, unit, name in ((axes[0], slice(0, 3), "N", "f"), (axes[1], slice(3, 6), "N m", r"\mu")):
        for k, lab in enumerate("xyz"):
            ax.plot(t, h[:, sl][:, k], label=f"${name}_{lab}$ est.")
        if h_true is not None:
            for k, lab in enumerate("xyz"):
                ax.plot(t, h_true[:, sl][:, k], "--", lw=0.8, label=f"${name}_{lab}$ true")
        ax.set_ylabel(unit)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=2)
    axes[0].set_title("Estimated external wrench (filtered), task frame")
    axes[1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_admittance_error(path: Path, t: np.ndarray, x_d: np.ndarray, x_r: np.ndarray) -> None:
    """Fig. 8: x_d - x_r, position [mm] (a) and Euler angles [deg] (b)."""
    plt = _plt()
    e = x_d - x_r
    fig, axes = plt.subplots(2, 1, figsize=(7, 5), dpi=100, sharex=True)
    for k, lab in enumerate("xyz"):
        axes[0].plot(t, e[:, k] * 1e3, label=f"$\\Delta p_{lab}$")
        axes[1].plot(t, np.rad2deg(e[:, 3 + k]), label=f"$\\Delta\\phi_{k + 1}$")
    axes[0].set_ylabel("mm")
    axes[1].set_ylabel("deg")
    axes[1].set_xlabel("t [s]")
    axes[0].set_title("Admittance: desired minus reference pose")
    for ax in axes:
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


# --------------------------------------------------------------------------- metrics


def insertion_sigma1(log: dict, R0: np.ndarray, a_insert: np.ndarray) -> np.ndarray:
    """sigma1 (eq. 6) during the insertion, from the logged Euler angles (a_p = R0 R(phi) e_z)."""
    from peghole_cli.control.admittance import euler_xyz_matrix

    out = np.empty(len(log["t_s"]))
    for i, phi in enumerate(log["x"][:, 3:]):
        a_p = R0 @ euler_xyz_matrix(phi)[:, 2]
        out[i] = float((a_insert - a_p) @ (a_insert - a_p))
    return out


def eq11_reference(model, T_fp: np.ndarray, q_log: np.ndarray, h_true: np.ndarray,
                   K_o: np.ndarray, dt_s: float = 1e-3) -> np.ndarray:
    """What an ideal observer would estimate: tau_e = J^T h_true through eq. (11)'s first-order
    lag (exact per 1 ms sample), mapped back by eq. (12).  Separates the observer's designed lag
    from its errors."""
    from peghole_cli.control.observer import wrench_estimate
    from peghole_cli.control.terms import ArmTerms

    terms = ArmTerms(model, T_fp)
    decay = np.exp(-np.asarray(K_o, dtype=float) * dt_s)
    r = np.zeros(7)
    out = np.zeros_like(h_true)
    for i, (q, h) in enumerate(zip(q_log, h_true)):
        terms.update(q)
        tau_e = terms.J.T @ h
        out[i] = wrench_estimate(terms.J, r)
        r = tau_e + (r - tau_e) * decay
    return out


def _rms(e: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1)))) if len(e) else 0.0


def run(ctx) -> dict:
    from peghole_cli.control.clik import alignment_error
    from peghole_cli.control.model import PandaModel

    cfg = ctx.section
    peg_len = ctx.config.scene.peg.length_m
    target, T_h, T_fp = load_target(ctx)
    try:
        approach = json.loads((Path(ctx.input_dir("approach")) / "result.json").read_text())
    except (OSError, ValueError) as exc:
        raise InputError(f"approach/result.json: cannot read ({exc})") from None
    model = PandaModel.from_config(ctx.config)
    backend = ctx.backend
    robot = backend.robot

    # Start at P1: if not there (new process, robot moved), approach again first.
    acfg = ctx.config.approach
    P1 = T_h[:3, 3] + acfg.delta1_m * T_h[:3, 2]
    s = robot.read_once()
    T_tip = s.O_T_EE @ T_fp
    off_m = float(np.linalg.norm(T_tip[:3, 3] - P1))
    sig = alignment_error(-T_h[:3, 2], T_tip[:3, 2])
    moved_to_P1 = off_m > cfg.at_P1_tolerance_m or sig > 100 * acfg.alignment_tolerance
    if moved_to_P1:
        ctx.log(f"tip {off_m * 1e3:.1f} mm from P1 (sigma1 {sig:.1e}): moving to P1 first")
        res, _ = run_approach(robot, model, T_fp, T_h, acfg)
        if not res.converged:
            ctx.log("warning: the move to P1 did not fully converge")

    probe = TruthProbe(backend)
    ctl = make_controller(model, T_fp, T_h, cfg, peg_len, probe=probe if probe.active else None)
    backend_reflex = ""
    try:
        with no_gc_pauses():
            final = robot.control_joint_velocities(ctl)
    except ControlException as exc:
        backend_reflex = f"{exc.reason}: {exc.message}"
        robot.automatic_error_recovery()
        final = robot.read_once()
    log = ctl.log()
    n = len(log["t_s"])
    reflex = ctl.reflex or backend_reflex
    if reflex:
        ctx.log(f"insertion stopped: {reflex}")

    # --- metrics
    h_hat = log["h_hat"]
    metrics: dict = {
        "max_force_N_estimated": float(np.linalg.norm(h_hat[:, :3], axis=1).max(initial=0.0)),
        "max_moment_Nm_estimated": float(np.linalg.norm(h_hat[:, 3:], axis=1).max(initial=0.0)),
        "duration_s": float(ctl.t),
        "control_step_us_p50": float(np.percentile(log["step_us"], 50)) if n else 0.0,
        "control_step_us_p99": float(np.percentile(log["step_us"], 99)) if n else 0.0,
        "control_step_us_max": float(log["step_us"].max(initial=0.0)),
        "control_step_cpu_us_p50": float(np.percentile(log["step_cpu_us"], 50)) if n else 0.0,
        "control_step_cpu_us_p99": float(np.percentile(log["step_cpu_us"], 99)) if n else 0.0,
        "reflex": reflex,
        "moved_to_P1_first": bool(moved_to_P1),
    }
    depth_est_m = float(-log["x"][-1, 2]) if n else 0.0
    metrics["insertion_depth_mm_estimated"] = depth_est_m * 1e3
    gt = ctx.ground_truth()
    if probe.has_peg and probe.peg:
        peg = np.array(probe.peg)[:n]
        metrics["max_force_N"] = float(np.linalg.norm(peg[:, :3], axis=1).max())
        metrics["max_moment_Nm"] = float(np.linalg.norm(peg[:, 3:], axis=1).max())
    else:
        metrics["max_force_N"] = metrics["max_force_N_estimated"]
        metrics["max_moment_Nm"] = metrics["max_moment_Nm_estimated"]
    if probe.has_tool and probe.tool:
        tool = np.array(probe.tool)[:n]
        metrics["max_tool_force_N"] = float(np.linalg.norm(tool[:, :3], axis=1).max())
        metrics["observer_rms_error_N"] = _rms(h_hat[:, :3] - tool[:, :3])
        metrics["observer_rms_error_Nm"] = _rms(h_hat[:, 3:] - tool[:, 3:])
        ref = eq11_reference(model, T_fp, log["q_rad"], tool, np.asarray(cfg.K_o))
        metrics["observer_rms_error_N_vs_eq11"] = _rms(h_hat[:, :3] - ref[:, :3])
        metrics["observer_rms_error_Nm_vs_eq11"] = _rms(h_hat[:, 3:] - ref[:, 3:])
    if gt is not None:
        T_true = matching_true_hole(gt, T_h)
        d = (final.O_T_EE @ gt.T_flange_pegtip)[:3, 3] - T_true[:3, 3]
        depth_m = float(-d @ T_true[:3, 2])
        lateral_m = float(np.linalg.norm(d + depth_m * T_true[:3, 2]))
        metrics["insertion_depth_mm"] = depth_m * 1e3
        metrics["lateral_error_mm"] = lateral_m * 1e3
    else:
        depth_m = depth_est_m
        metrics["insertion_depth_mm"] = depth_m * 1e3
    metrics["success"] = bool(not reflex and depth_m >= peg_len - cfg.seat_tolerance_m)

    # --- artefacts (replayable: no wall-clock values, nothing only a simulator can give)
    np.savez(ctx.out_dir / "log.npz", **{k: v for k, v in log.items()
                                          if k not in ("step_us", "step_cpu_us")})
    R0 = (np.asarray(approach.get("T_base_pegtip"), dtype=float)[:3, :3]
          if not moved_to_P1 else ctl.R0)
    R0 = ctl.R0 if n else R0
    sig_ins = insertion_sigma1(log, R0, -T_h[:3, 2]) if n else np.zeros(0)
    t_ins = log["t_s"]
    plot_wrench(ctx.out_dir / "fig7_wrench.png", t_ins, log["h_filtered"], None)
    plot_admittance_error(ctx.out_dir / "fig8_admittance_error.png", t_ins, log["x_d"], log["x_r"])
    t_all, s_all = t_ins, sig_ins
    app_log = Path(ctx.input_dir("approach")) / "log.npz"
    if app_log.exists() and not moved_to_P1:
        with np.load(app_log) as a:
            t0 = float(a["t_s"][-1]) if len(a["t_s"]) else 0.0
            t_all = np.concatenate([a["t_s"], t0 + t_ins])
            s_all = np.concatenate([a["sigma1"], sig_ins])
    plot_alignment(ctx.out_dir / "fig9_alignment.png", t_all, s_all,
                   "Peg alignment error: approach, then insertion")
    ctx.write_json("result.json", {"target": target, "reflex": reflex, "q_final_rad": final.q.tolist(),
                                   "T_base_pegtip": (final.O_T_EE @ T_fp).tolist(),
                                   "success": metrics["success"]})
    metrics["alignment_error_sq_final"] = float(sig_ins[-1]) if n else float("nan")
    return metrics
