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

from peghole_cli.control.clik import (
    alignment_error,
    alignment_jacobian,
    choose_finger_direction,
    finger_angle,
    finger_angle_jacobian,
    task_priority_velocity,
    tertiary_velocity,
)
from peghole_cli.control.fastlimit import FastRateLimiter as RateLimiter
from peghole_cli.control.limits import panda_limits
from peghole_cli.control.model import PandaModel
from peghole_cli.control.motion import SoftStop
from peghole_cli.control.terms import ArmTerms
from peghole_cli.control.trajectory import Quintic
from peghole_cli.interfaces import JointVelocities, RobotState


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
    """

    def __init__(self, model: PandaModel, T_flange_pegtip: np.ndarray, a_insert: np.ndarray,
                 waypoints: list[tuple[np.ndarray, float]], *, k: float = 1.0,
                 K: np.ndarray = (150.0, 150.0, 150.0), tol_sigma1: float = 1e-6,
                 tol_position_m: float = 1e-4, settle_timeout_s: float = 20.0,
                 x_hole: np.ndarray | None = None, k_finger: float = 0.0,
                 last_joint_margin_rad: float = 0.1):
        self.terms = ArmTerms(model, T_flange_pegtip)
        self.a_insert = np.asarray(a_insert, dtype=float) / np.linalg.norm(a_insert)
        self.waypoints = [(np.asarray(p, dtype=float), float(T)) for p, T in waypoints]
        self.k = float(k)
        self.K = np.asarray(K, dtype=float)
        self.tol_sigma1 = tol_sigma1
        self.tol_position_m = tol_position_m
        self.settle_timeout_s = settle_timeout_s
        self.limiter = RateLimiter()
        self.x_hole = None if x_hole is None else np.asarray(x_hole, dtype=float)
        self.k_finger = float(k_finger)
        self.sigma3 = 0.0
        self._finger_sign = 0.0
        lim = panda_limits()  # the robot's range (narrower than the URDF's)
        self._q7_range = (float(lim.position_min_rad[6]) + last_joint_margin_rad,
                          float(lim.position_max_rad[6]) - last_joint_margin_rad)
        self.stopper = SoftStop(self.limiter)
        self.segments: list[tuple[float, Quintic]] = []
        self.t = 0.0
        self.n = 0
        self.stopping = False
        self.converged = False
        self.sigma1 = np.inf
        self.position_error_m = np.inf
        T_total = sum(T for _, T in self.waypoints) + settle_timeout_s + 1.0
        n_max = int(T_total * 1000) + 10
        self._log = {"t_s": np.zeros(n_max), "sigma1": np.zeros(n_max),
                     "p_tip_m": np.zeros((n_max, 3)), "p_d_m": np.zeros((n_max, 3)),
                     "q_rad": np.zeros((n_max, 7)), "dq_cmd_rad_s": np.zeros((n_max, 7)),
                     "step_us": np.zeros(n_max)}

    @property
    def P1(self) -> np.ndarray:
        return self.waypoints[-1][0]

    def _desired(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        for t0, seg in self.segments:
            if t < t0 + seg.duration_s:
                p, v, _ = seg.evaluate(t - t0)
                return p, v
        return self.P1, np.zeros(3)

    def _start(self, state: RobotState, p_tip: np.ndarray) -> None:
        self.limiter.reset(state.dq_d)
        t0, p0 = 0.0, p_tip.copy()
        for p, T in self.waypoints:
            self.segments.append((t0, Quintic(p0, p, T)))
            t0, p0 = t0 + T, p
        self.t_end = t0

    def __call__(self, state: RobotState, period_s: float) -> JointVelocities:
        tic = time.perf_counter()
        self.t += period_s
        tm = self.terms
        tm.update(state.q)
        p_tip = tm.T_base_frame[:3, 3]
        a_p = tm.T_base_frame[:3, 2]
        if not self.segments:
            self._start(state, p_tip)
        self.sigma1 = alignment_error(self.a_insert, a_p)
        self.position_error_m = float(np.linalg.norm(self.P1 - p_tip))
        p_d, dp_d = self._desired(self.t)
        if self.stopping:
            cmd = self.stopper()
        else:
            if self.t >= self.t_end:
                # Half the tolerances: the ramp to a stop must not leave them above.
                self.converged = (self.sigma1 < 0.5 * self.tol_sigma1
                                  and self.position_error_m < 0.5 * self.tol_position_m)
                if self.converged or self.t >= self.t_end + self.settle_timeout_s:
                    self.stopping = True
            J1 = alignment_jacobian(self.a_insert, a_p, tm.J[3:])
            dq = task_priority_velocity(self.sigma1, J1, tm.J[:3], p_d, dp_d, p_tip, self.k, self.K)
            if self.x_hole is not None and self.k_finger > 0.0:
                dq = dq + self._finger_velocity(state.q[6], a_p, J1)
            cmd = self.stopper() if self.stopping else JointVelocities(self.limiter(dq))
        i = self.n
        if i < len(self._log["t_s"]):
            lg = self._log
            lg["t_s"][i], lg["sigma1"][i] = self.t, self.sigma1
            lg["p_tip_m"][i], lg["p_d_m"][i] = p_tip, p_d
            lg["q_rad"][i], lg["dq_cmd_rad_s"][i] = state.q, cmd.dq
            lg["step_us"][i] = (time.perf_counter() - tic) * 1e6
        self.n += 1
        return cmd

    def _finger_velocity(self, q7: float, a_p: np.ndarray, J1: np.ndarray) -> np.ndarray:
        """Tertiary task: turn about a_p to the reachable finger direction (see class doc)."""
        tm = self.terms
        y_p = tm.T_base_frame[:3, 1]
        axis_sign = 1.0 if a_p @ tm.J[3:, 6] >= 0.0 else -1.0
        choice = choose_finger_direction(y_p, a_p, self.x_hole, q7, axis_sign, *self._q7_range,
                                         prefer=self._finger_sign)
        if choice is None:
            self.sigma3 = 0.0
            return np.zeros(7)
        d, self._finger_sign = choice
        self.sigma3 = finger_angle(y_p, a_p, d)
        J3 = finger_angle_jacobian(a_p, tm.J[3:])
        return tertiary_velocity(J1, tm.J[:3], self.sigma3, J3, self.k_finger)

    def result(self) -> ApproachResult:
        n = min(self.n, len(self._log["t_s"]))
        log = {k: v[:n].copy() for k, v in self._log.items()}
        return ApproachResult(bool(self.converged), float(self.sigma1), float(self.position_error_m),
                              float(self.t), log)


def approach_waypoints(p_hole: np.ndarray, a_hole: np.ndarray, delta1_m: float,
                       pre_approach_m: float, duration_s: float,
                       final_duration_s: float) -> list[tuple[np.ndarray, float]]:
    """P0 = O_h + (Δ1 + pre) a_h, then P1 = O_h + Δ1 a_h along the axis (P0 skipped if pre = 0)."""
    P1 = p_hole + delta1_m * a_hole
    if pre_approach_m <= 0.0:
        return [(P1, duration_s)]
    return [(p_hole + (delta1_m + pre_approach_m) * a_hole, duration_s), (P1, final_duration_s)]
