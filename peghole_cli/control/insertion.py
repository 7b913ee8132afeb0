"""The 1 kHz insertion controller (paper §III-D, eqs. (9)-(15)).

Each period:
  1. model terms M, C, g and the peg-tip Jacobian J at the measured (q, dq);
  2. momentum observer (eq. 10) fed the link-side tau_J -> tau_e_hat; wrench h_hat (eq. 12);
  3. h_hat expressed in the task frame, low-pass filtered, dead zone (3 N / 1 N m, §IV);
  4. admittance filter (eq. 13-14) around the quintic x_d(t) from P1 to P2 -> x_r;
  5. kinematic inversion (eq. 15) ``dq = J_A^+ (dx_r + Lambda (x_r - x))``;
  6. safety: the command is rate-limited; a reflex stops the motion when the ESTIMATED force or
     moment exceeds its limit, or the tip leaves a workspace box around the hole axis.

Beyond the paper (needed on a stiff plant, where the observer's 1/K_o ~ 0.1 s lag is slow next to
how fast a steel-on-steel contact force builds): the quintic's progress is slowed (with a ramp,
never a velocity step) to a contact speed near the rim and before the seat, it waits while the
filtered force is high (so x_d never runs away from a blocked peg), and the motion ends once the
seat is felt (guarded end) instead of pushing on to P2.

Task frame: positions in the estimated hole frame Σh (origin O_h, z = a_h outward: P1 at
z = +Δ1, P2 at z = -Δ2), orientation as XYZ Euler angles relative to the peg orientation at the
start (kept constant, phi_d = 0).  See `admittance` for the sign conventions.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from peghole_cli.control import _kernels as K
from peghole_cli.control.admittance import (
    AdmittanceFilter,
)
from peghole_cli.control.fastlimit import FastRateLimiter
from peghole_cli.control.filters import LowPass
from peghole_cli.control.model import PandaModel
from peghole_cli.control.observer import WRENCH_DAMPING, MomentumObserver
from peghole_cli.control.terms import ArmTerms
from peghole_cli.control.trajectory import Quintic, SpeedCappedPath
from peghole_cli.interfaces import JointVelocities, RobotState

INVERSION_DAMPING = 1e-3
"""Constant damping of J_A^+ in eq. (15): negligible next to the task Jacobian's singular values
(~0.1-1 away from singularities) and it bounds the joint speeds near them."""


@dataclass(frozen=True)
class InsertionGains:
    """Table I gains and the §IV signal conditioning (diagonals)."""

    K_o: np.ndarray
    M_p: np.ndarray
    D_p: np.ndarray
    K_p: np.ndarray
    Lambda: np.ndarray
    lowpass_cutoff_Hz: float = 20.0
    dead_zone_force_N: float = 3.0
    dead_zone_moment_Nm: float = 1.0

    @classmethod
    def from_config(cls, c) -> InsertionGains:
        return cls(*(np.asarray(v, dtype=float) for v in (c.K_o, c.M_p, c.D_p, c.K_p, c.Lambda)),
                   c.lowpass_cutoff_Hz, c.dead_zone_force_N, c.dead_zone_moment_Nm)


@dataclass(frozen=True)
class Safety:
    max_force_N: float = 40.0
    max_moment_Nm: float = 4.0
    workspace_lateral_m: float = 0.01
    workspace_margin_m: float = 0.01
    max_tilt_rad: float = np.deg2rad(10.0)


def analytic_jacobian(J: np.ndarray, R_task_pos: np.ndarray, R_task_rot: np.ndarray,
                      T_phi: np.ndarray) -> np.ndarray:
    """``J_A = diag(R_h^T, T(phi)^-1 R_0^T) J``: maps dq to dx = [dp; dphi] in the task frame."""
    return K.analytic_jacobian(J, R_task_pos, R_task_rot, T_phi)


def inversion_velocity(J_A: np.ndarray, dx_r: np.ndarray, x_r: np.ndarray, x: np.ndarray,
                       Lambda: np.ndarray) -> np.ndarray:
    """Eq. (15): ``dq = J_A^+ (dx_r + Lambda (x_r - x))`` (damped near singularities)."""
    return K.dls_apply(J_A, dx_r + Lambda * (x_r - x), INVERSION_DAMPING**2)


class InsertionController:
    """Control callback of the insertion.

    Args:
      model, T_flange_pegtip: the controller's model and nominal Σp.
      T_base_hole: the ESTIMATED hole frame (z = outward axis a_h).
      delta2_m, duration_s: P2 = O_h - Δ2 a_h reached by a quintic of this duration.
      gains, safety: see `InsertionGains`, `Safety`.
      hold_s: time at P2 before the motion ends.
      friction: passed to the observer (None for link-side tau_J, see `observer`).
      admittance: False gives the rigid (pure position) insertion, for comparison.
      speed_zones: [(z_lo, z_hi, v_cap)] along the hole axis where the reference is slowed down.
      pause_force_N: (lo, hi): the reference slows down and waits while the force is high.
      seat_z_m, seat_force_N: below this z (Σh), a filtered axial force above seat_force_N means
        the peg is seated: the motion then holds for ``hold_s`` and ends (guarded end).
      probe: optional ``() -> None`` called once per period (simulation metrics only, e.g. to
        log the simulator's true contact wrench; never used by the control law).
    """

    def __init__(self, model: PandaModel, T_flange_pegtip: np.ndarray, T_base_hole: np.ndarray,
                 *, delta2_m: float, duration_s: float, gains: InsertionGains,
                 safety: Safety = Safety(), hold_s: float = 0.5,
                 friction: Callable[[np.ndarray], np.ndarray] | None = None,
                 admittance: bool = True, probe: Callable[[], None] | None = None,
                 speed_zones: list[tuple[float, float, float]] = (),
                 pause_force_N: tuple[float, float] = (0.0, 0.0),
                 seat_z_m: float | None = None, seat_force_N: float = 3.0,
                 max_duration_s: float = 120.0):
        self.terms = ArmTerms(model, T_flange_pegtip)
        self.T_h = np.asarray(T_base_hole, dtype=float).copy()
        self.R_h, self.o_h = self.T_h[:3, :3].copy(), self.T_h[:3, 3].copy()
        self.delta2_m, self.duration_s, self.hold_s = delta2_m, duration_s, hold_s
        self.gains, self.safety = gains, safety
        self.observer = MomentumObserver(gains.K_o, friction)
        self.lowpass = LowPass(gains.lowpass_cutoff_Hz)
        self.admittance = AdmittanceFilter(gains.M_p, gains.D_p, gains.K_p)
        self.use_admittance = admittance
        self.limiter = FastRateLimiter()
        self.probe = probe
        self.traj: SpeedCappedPath | None = None
        self.speed_zones = list(speed_zones)
        self.pause_force_N = pause_force_N
        self.seat_z_m, self.seat_force_N = seat_z_m, seat_force_N
        self.seated = False
        self.t_done: float | None = None
        self.R0 = np.eye(3)
        self.t = 0.0
        self.n = 0
        self.stopping = False
        self.reflex: str = ""
        self.max_duration_s = max_duration_s
        self._buf = {"h_hat": np.zeros(6), "h_dz": np.zeros(6), "x": np.zeros(6),
                     "x_r": np.zeros(6), "T_phi": np.eye(3)}
        n_max = int((max_duration_s + hold_s + 1.0) * 1000) + 10
        z6 = lambda: np.zeros((n_max, 6))  # noqa: E731
        self._log = {"t_s": np.zeros(n_max), "x": z6(), "x_d": z6(), "x_r": z6(),
                     "h_hat": z6(), "h_filtered": z6(), "h_dead_zone": z6(),
                     "q_rad": np.zeros((n_max, 7)), "dq_cmd_rad_s": np.zeros((n_max, 7)),
                     "tau_e_hat": np.zeros((n_max, 7)), "step_us": np.zeros(n_max),
                     "step_cpu_us": np.zeros(n_max)}

    # ------------------------------------------------------------------ helpers

    def task_pose(self, T_base_tip: np.ndarray) -> np.ndarray:
        """x = [p in Σh; XYZ Euler angles of R_0^T R_p]."""
        return K.task_pose(self.R_h, self.o_h, self.R0, np.ascontiguousarray(T_base_tip))

    def task_wrench(self, h_base: np.ndarray) -> np.ndarray:
        """[f in Σh; mu in Σ0]: the wrench in the axes of x."""
        return K.task_wrench(self.R_h, self.R0, np.asarray(h_base, dtype=float))

    def _start(self, state: RobotState, T_tip: np.ndarray) -> None:
        self.limiter.reset(state.dq_d)
        self.R0 = T_tip[:3, :3].copy()
        x0 = self.task_pose(T_tip)
        goal = np.zeros(6)
        goal[2] = -self.delta2_m
        self.traj = SpeedCappedPath(Quintic(x0, goal, self.duration_s), 2, self.speed_zones)
        self.lowpass.reset(np.zeros(6))
        self.admittance.reset()

    def _progress_scale(self, h_task_filtered: np.ndarray) -> float:
        """1 below ``pause_force_N[0]``, 0 above ``pause_force_N[1]`` (filtered |f|), linear between:
        the reference waits while the contact force is high instead of running away from the peg."""
        lo, hi = self.pause_force_N
        if hi <= lo:
            return 1.0
        h = h_task_filtered
        f = math.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
        return min(1.0, max(0.0, (hi - f) / (hi - lo)))

    def _z_range(self) -> tuple[float, float]:
        s = self.safety
        return (-self.delta2_m - s.workspace_margin_m,
                self.traj.path.start[2] + s.workspace_margin_m)

    def _reflex_message(self, code: int, value: float, x: np.ndarray) -> str:
        s = self.safety
        if code == 0:
            return ""
        if code == 1:
            return f"force reflex: |f_hat| = {value:.1f} N > {s.max_force_N} N"
        if code == 2:
            return f"moment reflex: |mu_hat| = {value:.2f} N m > {s.max_moment_Nm} N m"
        if code == 3:
            return f"workspace: tip at {np.round(x[:3] * 1e3, 2)} mm in the hole frame"
        return f"workspace: tilt {math.degrees(value):.1f} deg"

    # ------------------------------------------------------------------ the callback

    def __call__(self, state: RobotState, period_s: float) -> JointVelocities:
        tic = time.perf_counter()
        cpu0 = time.thread_time()
        self.t += period_s
        tm = self.terms
        tm.update(state.q, state.dq, dynamics=True)
        T_tip = tm.T_base_frame
        if self.traj is None:
            self._start(state, T_tip)
        g = self.gains
        obs = self.observer
        tau = state.tau_J if obs.friction is None else state.tau_J - obs.friction(state.dq)
        if not obs.started:
            obs.reset(tm.M, state.dq)
        b = self._buf
        K.insertion_sense(obs.K_o, tm.M, tm.C, tm.g, state.dq, tau, obs.nu0, obs.integral,
                          obs.tau_e_hat, period_s, tm.J, WRENCH_DAMPING**2, self.R_h, self.o_h,
                          self.R0, T_tip, self.lowpass.alpha, self.lowpass.y,
                          g.dead_zone_force_N, g.dead_zone_moment_Nm, b["h_hat"], b["h_dz"],
                          b["x"], b["T_phi"])
        h_hat, h_f, h_dz, x, T_phi = b["h_hat"], self.lowpass.y, b["h_dz"], b["x"], b["T_phi"]
        x_d, dx_d = self.traj.step(period_s, x[2], self._progress_scale(h_f))
        if (self.seat_z_m is not None and not self.seated and x[2] <= self.seat_z_m
                and abs(h_f[2]) >= self.seat_force_N):
            self.seated = True  # guarded end: the seat is felt, stop pushing towards P2
        if (self.traj.done or self.seated) and self.t_done is None:
            self.t_done = self.t
        # Admittance, eq. (15), reflex checks and the rate limiter in one compiled call (see
        # `_kernels.insertion_act_limited`); the same as
        # `insertion_act`, then the reflex checks, then the limiter towards dq or towards zero.
        timeout = not self.stopping and self.t >= self.max_duration_s
        finished = (not self.stopping and self.t_done is not None
                    and self.t >= self.t_done + self.hold_s)
        adm, s, lim = self.admittance, self.safety, self.limiter
        dq, code, value = K.insertion_act_limited(
            self.use_admittance, h_dz, T_phi, *adm._a, *adm._b, adm.dx, adm.ddx, x_d, dx_d, x,
            tm.J, self.R_h, self.R0, g.Lambda, INVERSION_DAMPING**2, b["x_r"],
            not self.stopping, timeout or finished, h_hat, s.max_force_N, s.max_moment_Nm,
            s.workspace_lateral_m, *self._z_range(), s.max_tilt_rad,
            lim.dq_last, lim.ddq_last, lim._J, lim._A, lim._V, lim.dt_s)
        x_r = b["x_r"]
        if not self.stopping:
            self.reflex = self._reflex_message(code, value, x)
            if not self.reflex and timeout:
                self.reflex = f"timeout: the insertion took more than {self.max_duration_s} s"
            if self.reflex or finished:
                self.stopping = True
        if self.stopping and not dq.any():
            cmd = JointVelocities.finished(dq)
        else:
            cmd = JointVelocities(dq)
        tau_e_hat = obs.tau_e_hat
        self._record(state, tic, cpu0, x, x_d, x_r, h_hat, h_f, h_dz, tau_e_hat, cmd)
        return cmd

    def _record(self, state, tic, cpu0, x, x_d, x_r, h_hat, h_f, h_dz, tau_e_hat, cmd) -> None:
        i = self.n
        self.n += 1
        lg = self._log
        if i >= len(lg["t_s"]):
            return
        lg["t_s"][i] = self.t
        lg["x"][i], lg["x_d"][i], lg["x_r"][i] = x, x_d, x_r
        lg["h_hat"][i], lg["h_filtered"][i], lg["h_dead_zone"][i] = h_hat, h_f, h_dz
        lg["tau_e_hat"][i], lg["q_rad"][i], lg["dq_cmd_rad_s"][i] = tau_e_hat, state.q, cmd.dq
        lg["step_us"][i] = (time.perf_counter() - tic) * 1e6
        lg["step_cpu_us"][i] = (time.thread_time() - cpu0) * 1e6
        if self.probe is not None:
            self.probe()

    def log(self) -> dict:
        n = min(self.n, len(self._log["t_s"]))
        return {k: v[:n].copy() for k, v in self._log.items()}
