"""The approach and the insertion as tasks on a robot: what the approach and insert stages run.

Each takes the robot, the controller's model, the `Target` and the typed config section, runs the
controller through the 1 kHz loop and returns the outcome with its metrics.  Simulator truth
(`SimulatorTruth`, ground truth) only feeds metrics.

`insert_holes` inserts into several holes in turn with the same peg: before each hole it checks
that the hole is localized precisely enough (`target.refusal`); between holes the peg is
withdrawn straight up the axis of the hole it was in: out to P1's height by the insertion
controller run backwards (`insertion.withdrawal_params`: compliant while the peg is in the
hole), then to P0's height (above P1 by ``pre_approach_m``: the path to the next hole passes
above the workpiece), and the next insertion's move to P1 is the approach P(now) -> P0 -> P1.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np

from peghole_cli.config import ApproachConfig, InsertConfig, PegConfig
from peghole_cli.control.approach import ApproachResult, retreat_params, run_approach, run_path
from peghole_cli.control.clik import alignment_error
from peghole_cli.control.evaluation import (
    approach_true_errors,
    eq11_reference,
    insertion_sigma1,
    matching_true_hole,
    rms,
)
from peghole_cli.control.insertion import (
    InsertionController,
    insertion_params,
    withdrawal_params,
)
from peghole_cli.control.model import PandaModel
from peghole_cli.control.realtime import no_gc_pauses
from peghole_cli.control.target import Target, refusal
from peghole_cli.interfaces import ControlException, GroundTruth, Robot, RobotState, SimulatorTruth


@dataclass(frozen=True)
class ApproachOutcome:
    result: ApproachResult
    final: RobotState
    metrics: dict


def approach(robot: Robot, model: PandaModel, target: Target, cfg: ApproachConfig,
             gt: GroundTruth | None) -> ApproachOutcome:
    """§III-C: move the tip to P1, aligned with the insertion direction; its metrics."""
    res, final = run_approach(robot, model, target.T_flange_pegtip, target.T_base_hole, cfg)
    log = res.log
    metrics = {
        "alignment_error_sq": res.alignment_error_sq,
        "position_error_mm": res.position_error_m * 1e3,
        "converged": res.converged,
        "duration_s": res.duration_s,
        "control_step_us_p99": float(np.percentile(log["step_us"], 99)),
        "resynced_periods": res.resyncs,
    }
    if gt is not None:
        metrics.update(approach_true_errors(gt, target.T_base_hole, final.O_T_EE, cfg.delta1_m))
    return ApproachOutcome(res, final, metrics)


@dataclass
class TruthLog:
    """The simulator's true wrenches, one per control period (never seen by the controller)."""

    truth: SimulatorTruth
    peg: list[np.ndarray] = field(default_factory=list)
    tool: list[np.ndarray] = field(default_factory=list)

    def __call__(self) -> None:
        self.peg.append(np.asarray(self.truth.peg_contact_wrench(), dtype=float))
        self.tool.append(np.asarray(self.truth.tool_contact_wrench(), dtype=float))


@dataclass(frozen=True)
class InsertionOutcome:
    log: dict
    final: RobotState
    reflex: str
    moved_to_P1: bool
    R0: np.ndarray
    sigma1: np.ndarray
    metrics: dict
    tare: np.ndarray | None = None  # the tare's sums (`InsertionController.tare_stats`)


def _step_metrics(log: dict, n: int) -> dict:
    def pct(col: str, q: int) -> float:
        return float(np.percentile(log[col], q)) if n else 0.0

    return {"control_step_us_p50": pct("step_us", 50), "control_step_us_p99": pct("step_us", 99),
            "control_step_us_max": float(log["step_us"].max(initial=0.0)),
            "control_step_cpu_us_p50": pct("step_cpu_us", 50),
            "control_step_cpu_us_p99": pct("step_cpu_us", 99)}


def insert(robot: Robot, model: PandaModel, target: Target, cfg: InsertConfig,
           approach_cfg: ApproachConfig, peg_length_m: float, truth: SimulatorTruth | None,
           gt: GroundTruth | None, log=print) -> InsertionOutcome:
    """§III-D: the admittance insertion from P1 (approaching P1 again first if the tip is not
    there, e.g. the run resumed in a new process); its metrics.  In simulation, success and the
    forces are judged from the truth; on hardware from the estimates."""
    T_h, T_fp = target.T_base_hole, target.T_flange_pegtip
    T_tip = robot.read_once().O_T_EE @ T_fp
    off_m = float(np.linalg.norm(T_tip[:3, 3] - target.P1(approach_cfg.delta1_m)))
    sig = alignment_error(target.a_insert, T_tip[:3, 2])
    moved = off_m > cfg.at_P1_tolerance_m or sig > 100 * approach_cfg.alignment_tolerance
    if moved:
        log(f"tip {off_m * 1e3:.1f} mm from P1 (sigma1 {sig:.1e}): moving to P1 first")
        res, _ = run_approach(robot, model, T_fp, T_h, approach_cfg)
        if not res.converged:
            log("warning: the move to P1 did not fully converge")
    probe = TruthLog(truth) if truth is not None else None
    ctl = InsertionController(insertion_params(cfg, model, T_fp, T_h, peg_length_m), probe)
    backend_reflex = ""
    try:
        with no_gc_pauses():
            final = robot.control_joint_velocities(ctl)
    except ControlException as exc:
        backend_reflex = f"{exc.reason}: {exc.message}"
        robot.automatic_error_recovery()
        final = robot.read_once()
    lg = ctl.log()
    n = len(lg["t_s"])
    reflex = ctl.reflex or backend_reflex
    h_hat = lg["h_hat"]
    m: dict = {
        "max_force_N_estimated": float(np.linalg.norm(h_hat[:, :3], axis=1).max(initial=0.0)),
        "max_moment_Nm_estimated": float(np.linalg.norm(h_hat[:, 3:], axis=1).max(initial=0.0)),
        "duration_s": float(ctl.t),
        **_step_metrics(lg, n),
        "reflex": reflex,
        "moved_to_P1_first": bool(moved),
        "resynced_periods": ctl.resyncs,
        **_tare_metrics(model, T_fp, lg, ctl, cfg),
    }
    depth_est_m = float(-lg["x"][-1, 2]) if n else 0.0
    m["insertion_depth_mm_estimated"] = depth_est_m * 1e3
    m["max_force_N"], m["max_moment_Nm"] = m["max_force_N_estimated"], m["max_moment_Nm_estimated"]
    if probe is not None and probe.peg:
        peg = np.array(probe.peg)[:n]
        m["max_force_N"] = float(np.linalg.norm(peg[:, :3], axis=1).max())
        m["max_moment_Nm"] = float(np.linalg.norm(peg[:, 3:], axis=1).max())
        tool = np.array(probe.tool)[:n]
        m["max_tool_force_N"] = float(np.linalg.norm(tool[:, :3], axis=1).max())
        m["observer_rms_error_N"] = rms(h_hat[:, :3] - tool[:, :3])
        m["observer_rms_error_Nm"] = rms(h_hat[:, 3:] - tool[:, 3:])
        ref = eq11_reference(model, T_fp, lg["q_rad"], tool, np.asarray(cfg.K_o))
        m["observer_rms_error_N_vs_eq11"] = rms(h_hat[:, :3] - ref[:, :3])
        m["observer_rms_error_Nm_vs_eq11"] = rms(h_hat[:, 3:] - ref[:, 3:])
    depth_m = depth_est_m
    if gt is not None:
        T_true = matching_true_hole(gt, T_h)
        d = (final.O_T_EE @ gt.T_flange_pegtip)[:3, 3] - T_true[:3, 3]
        depth_m = float(-d @ T_true[:3, 2])
        m["insertion_depth_mm"] = depth_m * 1e3
        m["lateral_error_mm"] = float(np.linalg.norm(d + depth_m * T_true[:3, 2])) * 1e3
    else:
        m["insertion_depth_mm"] = depth_m * 1e3
    m["success"] = bool(not reflex and depth_m >= peg_length_m - cfg.seat_tolerance_m)
    sigma1 = insertion_sigma1(lg["x"][:, 3:], ctl.R0, target.a_insert) if n else np.zeros(0)
    m["alignment_error_sq_final"] = float(sigma1[-1]) if n else float("nan")
    return InsertionOutcome(lg, final, reflex, moved, ctl.R0, sigma1, m,
                            ctl.tare_stats if cfg.tare else None)


def _tare_metrics(model: PandaModel, T_fp: np.ndarray, lg: dict, ctl: InsertionController,
                  cfg: InsertConfig) -> dict:
    """What the tare found: the free-space wrench at P1 (the model error seen as a force), its
    change down to the deepest point reached (the fitted line), the vertical part of the first
    as a load-mass error (heavier than modelled > 0; link-mass error and a torque-sensor bias
    read as load here too), and how many samples it took."""
    if not cfg.tare or len(lg["t_s"]) == 0:
        return {}
    from peghole_cli.control.observer import wrench_estimate

    i0 = int(np.searchsorted(lg["t_s"], float(ctl.P[0]["tare_hold"])))
    i0 = min(i0, len(lg["t_s"]) - 1)
    h0 = wrench_estimate(model.jacobian(lg["q_rad"][i0], T_fp), lg["tau_tare"][i0])
    i1 = int(np.argmin(lg["x"][:, 2]))
    h1 = wrench_estimate(model.jacobian(lg["q_rad"][i1], T_fp), lg["tau_tare"][i1])
    g = np.asarray(model.model.gravity.linear, dtype=float)
    return {"tare_force_N": float(np.linalg.norm(h0[:3])),
            "tare_force_change_N": float(np.linalg.norm(h1[:3] - h0[:3])),
            "tare_equivalent_load_kg": float(h0[:3] @ g / (g @ g)),
            "tare_samples": int(ctl.tare_stats[0]), "tare_frozen_by_contact": ctl.tare_frozen}


@dataclass(frozen=True)
class HoleOutcome:
    """One requested hole of `insert_holes`: refused (``refused`` says why), not attempted
    (``skipped``), or inserted into (``outcome``); ``wall_s`` the wall-clock time it took."""

    target: Target
    outcome: InsertionOutcome | None = None
    refused: str = ""
    skipped: str = ""
    wall_s: float = 0.0
    withdrawal_max_force_N: float | None = None  # true peak on the peg while drawn out

    @property
    def success(self) -> bool:
        return self.outcome is not None and bool(self.outcome.metrics["success"])

    def record(self, seat_depth_mm: float) -> dict:
        """Its ``per_hole`` entry of the insert metrics (``reason`` when not seated)."""
        m = self.outcome.metrics if self.outcome is not None else {}
        r: dict = {"hole_id": self.target.hole_id, "index": self.target.index,
                   "success": self.success, "sigma_lateral_mm": self.target.sigma_lateral_mm}
        for k in ("insertion_depth_mm", "insertion_depth_mm_estimated", "lateral_error_mm",
                  "max_force_N", "max_force_N_estimated", "observer_rms_error_N", "duration_s"):
            if k in m:
                r[k] = m[k]
        r["wall_s"] = self.wall_s
        if self.withdrawal_max_force_N is not None:
            r["withdrawal_max_force_N"] = self.withdrawal_max_force_N
        for k, v in (("refused", self.refused), ("skipped", self.skipped),
                     ("reflex", str(m.get("reflex") or ""))):
            if v:
                r[k] = v
        if not self.success:
            r["reason"] = (self.refused or self.skipped or str(m.get("reflex") or "")
                           or f"not seated: depth {m.get('insertion_depth_mm', 0.0):.2f} mm < "
                              f"{seat_depth_mm:.2f} mm")
        return r


def insert_holes(robot: Robot, model: PandaModel, targets: list[Target], cfg: InsertConfig,
                 approach_cfg: ApproachConfig, peg: PegConfig, hole_diameter_m: float,
                 truth: SimulatorTruth | None, gt: GroundTruth | None,
                 log=print) -> list[HoleOutcome]:
    """Insert the peg into each of ``targets`` in turn (the first is where the approach went).

    A hole whose lateral uncertainty is above ``cfg.max_uncertainty_fraction`` of the radial
    clearance is refused (not touched); after an insertion the peg is withdrawn up that hole's
    axis (`insertion.withdrawal_params`, then `approach.retreat_params`) before the next.  A
    reflex during a withdrawal stops the sequence: the holes left are recorded as not
    attempted."""
    out: list[HoleOutcome] = []
    visited = targets[0] if targets else None  # the approach stage went to the first's P1
    for k, t in enumerate(targets):
        tic = time.perf_counter()
        why = refusal(t, peg.diameter_m, hole_diameter_m, cfg.max_uncertainty_fraction)
        if why:
            log(f"refusing hole {t.hole_id}: {why}: not inserting into it")
            out.append(HoleOutcome(t, refused=why))
            continue
        if visited is not None and k > 0:
            j = next((i for i, h in enumerate(out) if h.target is visited), None)
            prev = out[j].outcome if j is not None else None
            stop, peak = _retreat(robot, model, visited, cfg, approach_cfg, peg.length_m, truth,
                                  log, prev.tare if prev is not None else None)
            if j is not None and peak is not None:
                out[j] = replace(out[j], withdrawal_max_force_N=peak)
            if stop:
                out += [HoleOutcome(u, skipped=f"not attempted: {stop}") for u in targets[k:]]
                return out
        log(f"inserting into hole {t.hole_id} ({k + 1} of {len(targets)})")
        res = insert(robot, model, t, cfg, approach_cfg, peg.length_m, truth, gt, log=log)
        visited = t
        out.append(HoleOutcome(t, res, wall_s=time.perf_counter() - tic))
    return out


def _retreat(robot: Robot, model: PandaModel, t: Target, cfg: InsertConfig,
             approach_cfg: ApproachConfig, peg_length_m: float, truth: SimulatorTruth | None,
             log, tare: np.ndarray | None = None) -> tuple[str, float | None]:
    """Withdraw the peg from ``t`` to P1's height (admittance, `withdrawal_params`), then up its
    axis to P0's height (`retreat_params`).  ("" or why it stopped, the peak true force on the
    peg while it was drawn out (simulation; None otherwise))."""
    T_fp, T_h = t.T_flange_pegtip, t.T_base_hole
    p_tip = (robot.read_once().O_T_EE @ T_fp)[:3, 3]
    what = f"the withdrawal from hole {t.hole_id}"
    peak = None
    if float((p_tip - T_h[:3, 3]) @ T_h[:3, 2]) < approach_cfg.delta1_m - cfg.at_P1_tolerance_m:
        probe = TruthLog(truth) if truth is not None else None
        ctl = InsertionController(withdrawal_params(cfg, model, T_fp, T_h, p_tip, peg_length_m,
                                                    approach_cfg.delta1_m, tare), probe)
        stop = ""
        try:
            with no_gc_pauses():
                robot.control_joint_velocities(ctl)
        except ControlException as exc:
            robot.automatic_error_recovery()
            stop = f"{what} stopped ({exc.reason}: {exc.message})"
        if probe is not None:
            peak = max((float(np.linalg.norm(f[:3])) for f in probe.peg), default=0.0)
        if stop or ctl.reflex:
            return stop or f"{what} stopped ({ctl.reflex})", peak
        p_tip = (robot.read_once().O_T_EE @ T_fp)[:3, 3]
    try:
        res, _ = run_path(robot, retreat_params(approach_cfg, model, T_fp, T_h, p_tip))
    except ControlException as exc:
        robot.automatic_error_recovery()
        return f"{what} stopped above the hole ({exc.reason}: {exc.message})", peak
    if not res.converged:
        log(f"warning: the move up from hole {t.hole_id} did not fully converge")
    return "", peak
