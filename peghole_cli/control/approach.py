"""The 1 kHz approach controller (paper §III-C): CLIK with task priority (eq. (8)) to P1.

The tip follows quintic segments through the given waypoints (the last one is P1 = O_h + Δ1 a_h)
as the secondary task while the primary task aligns the peg axis with the insertion direction.
Frames: Σp's z axis a_p points out of the peg and Σh's z axis a_h is the OUTWARD hole normal
(DESIGN §3), so the peg is aligned when ``a_p = -a_h``: eq. (6) is evaluated with the insertion
direction ``-a_h`` in the role of the paper's a_h.

`approach_params` builds the controller's constants from the typed config (a pure function),
`ApproachController` is the control callback over them (`_period.approach_period`), and
`run_approach` runs it on a robot; `retreat_params` is the move back up a hole's axis.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from peghole_cli.config import ApproachConfig
from peghole_cli.control import _period as P
from peghole_cli.control.chain import SerialChain
from peghole_cli.control.clik import ALIGN_DAMPING, POSITION_DAMPING, POSITION_THRESHOLD
from peghole_cli.control.limits import rate_limits
from peghole_cli.control.model import PandaModel
from peghole_cli.control.realtime import no_gc_pauses
from peghole_cli.interfaces import CONTROL_PERIOD_S, JointVelocities, Robot, RobotState
from peghole_cli.limits import panda_limits

LAST_JOINT_MARGIN_RAD = 0.1
"""The finger task turns to the direction the last joint reaches with this much to spare: a
motion that ends pressed against a joint stop leaves a constraint torque that the insertion's
observer would read as a contact."""

Waypoints = list[tuple[np.ndarray, float]]


@dataclass(frozen=True)
class ApproachResult:
    converged: bool
    alignment_error_sq: float
    position_error_m: float
    duration_s: float
    log: dict
    resyncs: int = 0  # late or lost periods the limiter resynchronised after


def approach_waypoints(p_hole: np.ndarray, a_hole: np.ndarray, delta1_m: float,
                       pre_approach_m: float, duration_s: float,
                       final_duration_s: float) -> Waypoints:
    """P0 = O_h + (Δ1 + pre) a_h, then P1 = O_h + Δ1 a_h along the axis (P0 skipped if pre = 0)."""
    P1 = p_hole + delta1_m * a_hole
    if pre_approach_m <= 0.0:
        return [(P1, duration_s)]
    return [(p_hole + (delta1_m + pre_approach_m) * a_hole, duration_s), (P1, final_duration_s)]


def approach_params(cfg: ApproachConfig, model: PandaModel, T_flange_pegtip: np.ndarray,
                    T_base_hole: np.ndarray) -> np.ndarray:
    """The approach's constants (`_period.APPROACH_PARAMS`, shape (1,)) from the config.

    The tip passes P0 and stops at P1 of `approach_waypoints`; the alignment target is the
    insertion direction ``-a_h``; with ``k_finger_alignment`` > 0 the finger task turns the
    gripper until its fingers are perpendicular to the hole frame's x axis.
    """
    T_h = np.asarray(T_base_hole, dtype=float)
    p_h, a_h = T_h[:3, 3], T_h[:3, 2]
    waypoints = approach_waypoints(p_h, a_h, cfg.delta1_m, cfg.pre_approach_m, cfg.duration_s,
                                   cfg.final_duration_s)
    return _params(model, T_flange_pegtip, -a_h, waypoints, k=cfg.k_alignment,
                   K=np.asarray(cfg.K_position, dtype=float), tol_sigma1=cfg.alignment_tolerance,
                   tol_position_m=cfg.position_tolerance_m,
                   settle_timeout_s=cfg.settle_timeout_s, x_hole=T_h[:3, 0],
                   k_finger=cfg.k_finger_alignment)


def retreat_params(cfg: ApproachConfig, model: PandaModel, T_flange_pegtip: np.ndarray,
                   T_base_hole: np.ndarray, p_tip_base: np.ndarray) -> np.ndarray:
    """Constants of a free-space move straight up the hole axis from the tip at ``p_tip_base``
    (out of the hole: `insertion.withdrawal_params` takes it there) to the height of P0, in
    ``final_duration_s``.  The tip keeps its lateral offset from the axis, its alignment with
    the insertion direction and its turn about the axis (no finger task).  From P0's height the
    approach to another hole passes above the workpiece."""
    T_h = np.asarray(T_base_hole, dtype=float)
    a_h = T_h[:3, 2]
    p = np.asarray(p_tip_base, dtype=float)
    up = cfg.delta1_m + cfg.pre_approach_m - float((p - T_h[:3, 3]) @ a_h)
    return _params(model, T_flange_pegtip, -a_h, [(p + up * a_h, cfg.final_duration_s)],
                   k=cfg.k_alignment, K=np.asarray(cfg.K_position, dtype=float),
                   tol_sigma1=cfg.alignment_tolerance, tol_position_m=cfg.position_tolerance_m,
                   settle_timeout_s=cfg.settle_timeout_s, x_hole=None, k_finger=0.0)


def _params(model: PandaModel, T_flange_pegtip: np.ndarray, a_insert: np.ndarray,
            waypoints: Waypoints, *, k: float, K: np.ndarray, tol_sigma1: float,
            tol_position_m: float, settle_timeout_s: float, x_hole: np.ndarray | None,
            k_finger: float) -> np.ndarray:
    if not 1 <= len(waypoints) <= P.MAX_SEGMENTS:
        raise ValueError(f"1 to {P.MAX_SEGMENTS} waypoints, got {len(waypoints)}")
    lim = panda_limits()  # the robot's range (narrower than the URDF's)
    chain = SerialChain.from_pinocchio(model.model, model.flange_id)
    out = np.zeros(1, P.APPROACH_PARAMS)
    p = out[0]
    for name in ("R_pl", "p_pl", "axis", "T_last_flange"):
        p[name] = getattr(chain, name)
    p["T_ff"] = np.asarray(T_flange_pegtip, dtype=float)
    p["a_insert"] = np.asarray(a_insert, dtype=float) / np.linalg.norm(a_insert)
    p["n_seg"] = len(waypoints)
    for i, (pt, T) in enumerate(waypoints):
        p["seg_goal"][i], p["seg_T"][i] = pt, T
    p["t_end"] = sum(float(T) for _, T in waypoints)
    p["k"], p["K"] = float(k), K
    p["tol_sigma1"], p["tol_position"] = tol_sigma1, tol_position_m
    p["settle_timeout"] = settle_timeout_s
    p["has_finger"] = x_hole is not None and k_finger > 0.0
    p["x_hole"] = np.zeros(3) if x_hole is None else x_hole
    p["k_finger"] = float(k_finger)
    q_min = model.q_min_rad if lim.position_min_rad is None else lim.position_min_rad
    q_max = model.q_max_rad if lim.position_max_rad is None else lim.position_max_rad
    p["q7_lo"] = float(q_min[6]) + LAST_JOINT_MARGIN_RAD
    p["q7_hi"] = float(q_max[6]) - LAST_JOINT_MARGIN_RAD
    p["align_damping"] = ALIGN_DAMPING
    p["position_damping"], p["position_threshold"] = POSITION_DAMPING, POSITION_THRESHOLD
    p["lim_J"], p["lim_A"], p["lim_V"] = rate_limits(ride_through=True)
    p["lim_dt"] = CONTROL_PERIOD_S
    return out


class ApproachController:
    """Control callback for ``robot.control_joint_velocities`` over `approach_params`.

    Its state is the structured scalar ``self.S`` (`_period.APPROACH_STATE`).
    """

    def __init__(self, params: np.ndarray):
        self.P = params
        p = params[0]
        self.S = np.zeros(1, P.APPROACH_STATE)
        self.S[0]["sigma1"] = np.inf
        self.S[0]["position_error"] = np.inf
        T_total = float(p["t_end"]) + float(p["settle_timeout"]) + 1.0
        self._log = np.zeros((int(T_total * 1000) + 10, P.APPROACH_LOG_WIDTH))
        # Load the compiled period now, not in the first 1 ms period (see `InsertionController`).
        z = np.zeros(7)
        P.approach_period(self.P, self.S.copy(), np.zeros((1, P.APPROACH_LOG_WIDTH)), z, z, 1e-3)

    @property
    def P1(self) -> np.ndarray:
        p = self.P[0]
        return p["seg_goal"][int(p["n_seg"]) - 1].copy()

    @property
    def t(self) -> float:
        return float(self.S[0]["t"])

    @property
    def n(self) -> int:
        return int(self.S[0]["n"])

    @property
    def sigma1(self) -> float:
        """Eq. (6) at the last period."""
        return float(self.S[0]["sigma1"])

    @property
    def sigma3(self) -> float:
        """The finger angle (tertiary task) at the last period."""
        return float(self.S[0]["sigma3"])

    @property
    def position_error_m(self) -> float:
        return float(self.S[0]["position_error"])

    @property
    def converged(self) -> bool:
        return bool(self.S[0]["converged"])

    @property
    def stopping(self) -> bool:
        return bool(self.S[0]["stopping"])

    def __call__(self, state: RobotState, period_s: float) -> JointVelocities:
        tic = time.perf_counter()
        lg = self._log
        dq, done, i = P.approach_period(self.P, self.S, lg, state.q, state.dq_d, period_s)
        cmd = JointVelocities(dq, done)
        if i < len(lg):
            lg[i, P.APPROACH_LOG_COLUMNS["step_us"][0]] = (time.perf_counter() - tic) * 1e6
        return cmd

    def result(self) -> ApproachResult:
        log = P.split_log(self._log, min(self.n, len(self._log)), P.APPROACH_LOG_COLUMNS)
        return ApproachResult(self.converged, self.sigma1, self.position_error_m, self.t, log,
                              int(self.S[0]["resyncs"]))



def run_approach(robot: Robot, model: PandaModel, T_flange_pegtip: np.ndarray,
                 T_base_hole: np.ndarray, cfg: ApproachConfig) -> tuple[ApproachResult, RobotState]:
    """Run the approach to P1 of ``T_base_hole``; (its result, the final robot state)."""
    return run_path(robot, approach_params(cfg, model, T_flange_pegtip, T_base_hole))


def run_path(robot: Robot, params: np.ndarray) -> tuple[ApproachResult, RobotState]:
    """Run the approach controller over ``params`` (`approach_params`, `retreat_params`)."""
    ctl = ApproachController(params)
    with no_gc_pauses():
        final = robot.control_joint_velocities(ctl)
    return ctl.result(), final
