"""The 1 kHz approach controller (paper §III-C): CLIK with task priority (eq. (8)) to P1.

The tip follows quintic segments through the given waypoints (the last one is P1 = O_h + Δ1 a_h)
as the secondary task while the primary task aligns the peg axis with the insertion direction.
Frames: Σp's z axis a_p points out of the peg and Σh's z axis a_h is the OUTWARD hole normal
(DESIGN §3), so the peg is aligned when ``a_p = -a_h``: eq. (6) is evaluated with the insertion
direction ``-a_h`` in the role of the paper's a_h.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from peghole_cli.control import _period as P
from peghole_cli.control.chain import SerialChain
from peghole_cli.control.clik import ALIGN_DAMPING, POSITION_DAMPING, POSITION_THRESHOLD
from peghole_cli.control.fastlimit import FastRateLimiter as RateLimiter
from peghole_cli.control.model import PandaModel
from peghole_cli.interfaces import JointVelocities, RobotState
from peghole_cli.limits import panda_limits


@dataclass(frozen=True)
class ApproachResult:
    converged: bool
    alignment_error_sq: float
    position_error_m: float
    duration_s: float
    log: dict


class ApproachController:
    """Control callback for ``robot.control_joint_velocities``.

    Args:
      model, T_flange_pegtip: the controller's model and the nominal Σp (eqs. 1-2).
      a_insert: unit insertion direction in the base frame (-a_h), the alignment target.
      waypoints: [(p_base (3,), duration_s)], the tip passes through them in order; the last is P1.
      k, K: gains of eq. (8) (Table I: 1 and diag(150)).
      tol_sigma1, tol_position_m: convergence tolerances at P1.
      settle_timeout_s: how long after the last segment to wait for convergence.
      x_hole, k_finger: optional tertiary task (`clik.tertiary_velocity`): turn the gripper about
        the peg axis until its finger direction is perpendicular to ``x_hole``, to whichever of
        the two such directions (half a turn apart) the last joint reaches with
        ``last_joint_margin_rad`` to spare (`clik.choose_finger_direction`): the nearest one can
        lie beyond joint 7's range, and a motion that ends pressed against a joint stop leaves a
        constraint torque that the insertion's observer would read as a contact.

    The period is one compiled call, `_period.approach_period`, made of the `clik` equations
    (tested equal to them period by period in ``tests/test_control_chain.py``); its constants and
    state are the structured scalars ``self.P`` and ``self.S``.
    """

    def __init__(self, model: PandaModel, T_flange_pegtip: np.ndarray, a_insert: np.ndarray,
                 waypoints: list[tuple[np.ndarray, float]], *, k: float = 1.0,
                 K: np.ndarray = (150.0, 150.0, 150.0), tol_sigma1: float = 1e-6,
                 tol_position_m: float = 1e-4, settle_timeout_s: float = 20.0,
                 x_hole: np.ndarray | None = None, k_finger: float = 0.0,
                 last_joint_margin_rad: float = 0.1):
        self.a_insert = np.asarray(a_insert, dtype=float) / np.linalg.norm(a_insert)
        self.waypoints = [(np.asarray(p, dtype=float), float(T)) for p, T in waypoints]
        if not 1 <= len(self.waypoints) <= P.MAX_SEGMENTS:
            raise ValueError(f"1 to {P.MAX_SEGMENTS} waypoints, got {len(self.waypoints)}")
        self.k = float(k)
        self.K = np.asarray(K, dtype=float)
        self.tol_sigma1 = tol_sigma1
        self.tol_position_m = tol_position_m
        self.settle_timeout_s = settle_timeout_s
        self.x_hole = None if x_hole is None else np.asarray(x_hole, dtype=float)
        self.k_finger = float(k_finger)
        lim = panda_limits()  # the robot's range (narrower than the URDF's)
        limiter = RateLimiter()
        chain = SerialChain.from_pinocchio(model.model, model.flange_id)
        self.P = np.zeros(1, P.APPROACH_PARAMS)
        p = self.P[0]
        for name in ("R_pl", "p_pl", "axis", "T_last_flange"):
            p[name] = getattr(chain, name)
        p["T_ff"] = np.asarray(T_flange_pegtip, dtype=float)
        p["a_insert"] = self.a_insert
        p["n_seg"] = len(self.waypoints)
        for i, (pt, T) in enumerate(self.waypoints):
            p["seg_goal"][i], p["seg_T"][i] = pt, T
        p["t_end"] = sum(T for _, T in self.waypoints)
        p["k"], p["K"] = self.k, self.K
        p["tol_sigma1"], p["tol_position"] = tol_sigma1, tol_position_m
        p["settle_timeout"] = settle_timeout_s
        p["has_finger"] = self.x_hole is not None and self.k_finger > 0.0
        p["x_hole"] = np.zeros(3) if self.x_hole is None else self.x_hole
        p["k_finger"] = self.k_finger
        p["q7_lo"] = float(lim.position_min_rad[6]) + last_joint_margin_rad
        p["q7_hi"] = float(lim.position_max_rad[6]) - last_joint_margin_rad
        p["align_damping"] = ALIGN_DAMPING
        p["position_damping"], p["position_threshold"] = POSITION_DAMPING, POSITION_THRESHOLD
        p["lim_J"], p["lim_A"], p["lim_V"], p["lim_dt"] = (limiter._J, limiter._A, limiter._V,
                                                           limiter.dt_s)
        self.S = np.zeros(1, P.APPROACH_STATE)
        self.S[0]["sigma1"] = np.inf
        self.S[0]["position_error"] = np.inf
        T_total = sum(T for _, T in self.waypoints) + settle_timeout_s + 1.0
        self._log = np.zeros((int(T_total * 1000) + 10, P.APPROACH_LOG_WIDTH))
        # Load the compiled period now, not in the first 1 ms period (see `InsertionController`).
        z = np.zeros(7)
        P.approach_period(self.P, self.S.copy(), np.zeros((1, P.APPROACH_LOG_WIDTH)), z, z, 1e-3)

    @property
    def P1(self) -> np.ndarray:
        return self.waypoints[-1][0]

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
        return ApproachResult(self.converged, self.sigma1, self.position_error_m, self.t, log)


def approach_waypoints(p_hole: np.ndarray, a_hole: np.ndarray, delta1_m: float,
                       pre_approach_m: float, duration_s: float,
                       final_duration_s: float) -> list[tuple[np.ndarray, float]]:
    """P0 = O_h + (Δ1 + pre) a_h, then P1 = O_h + Δ1 a_h along the axis (P0 skipped if pre = 0)."""
    P1 = p_hole + delta1_m * a_hole
    if pre_approach_m <= 0.0:
        return [(P1, duration_s)]
    return [(p_hole + (delta1_m + pre_approach_m) * a_hole, duration_s), (P1, final_duration_s)]
