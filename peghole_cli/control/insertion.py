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
from peghole_cli.control import _period as P
from peghole_cli.control.admittance import AdmittanceFilter
from peghole_cli.control.chain import SerialChain
from peghole_cli.control.fastlimit import FastRateLimiter
from peghole_cli.control.filters import LowPass
from peghole_cli.control.model import PandaModel
from peghole_cli.control.observer import WRENCH_DAMPING, MomentumObserver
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
      speed_zones: [(z_lo, z_hi, v_cap)] along the hole axis where the reference is slowed down
        (at most `_period.MAX_ZONES`).
      pause_force_N: (lo, hi): the reference slows down and waits while the force is high.
      seat_z_m, seat_force_N: below this z (Σh), a filtered axial force above seat_force_N means
        the peg is seated: the motion then holds for ``hold_s`` and ends (guarded end).
      probe: optional ``() -> None`` called once per period (simulation metrics only, e.g. to
        log the simulator's true contact wrench; never used by the control law).

    The period itself is one compiled call, `_period.insertion_period`, made of the equation
    kernels above in the order of the module docstring; its constants and state are the
    structured scalars ``self.P`` (`_period.PARAMS`) and ``self.S`` (`_period.STATE`).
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
        self.T_h = np.asarray(T_base_hole, dtype=float).copy()
        self.R_h, self.o_h = self.T_h[:3, :3].copy(), self.T_h[:3, 3].copy()
        self.delta2_m, self.duration_s, self.hold_s = delta2_m, duration_s, hold_s
        self.gains, self.safety = gains, safety
        self.friction = friction
        self.use_admittance = admittance
        self.probe = probe
        self.max_duration_s = max_duration_s
        self.reflex: str = ""
        observer = MomentumObserver(gains.K_o)  # validates the gains
        lowpass = LowPass(gains.lowpass_cutoff_Hz)
        adm = AdmittanceFilter(gains.M_p, gains.D_p, gains.K_p)
        lim = FastRateLimiter()
        path = SpeedCappedPath(Quintic(np.zeros(6), np.zeros(6), duration_s), 2, list(speed_zones))
        if len(path.zones) > P.MAX_ZONES:
            raise ValueError(f"at most {P.MAX_ZONES} speed zones, got {len(path.zones)}")
        chain = SerialChain.from_pinocchio(model.model, model.flange_id)
        self.P = np.zeros(1, P.PARAMS)
        p = self.P[0]
        for name in ("R_pl", "p_pl", "axis", "mass", "com", "I_com", "T_last_flange", "gravity"):
            p[name] = getattr(chain, name)
        p["T_ff"] = np.asarray(T_flange_pegtip, dtype=float)
        p["R_h"], p["o_h"] = self.R_h, self.o_h
        p["K_o"], p["lam2_wrench"] = observer.K_o, WRENCH_DAMPING**2
        p["lowpass_alpha"] = lowpass.alpha
        p["dead_zone_force"], p["dead_zone_moment"] = gains.dead_zone_force_N, gains.dead_zone_moment_Nm
        p["adm_a"], p["adm_b"] = np.stack(adm._a), np.stack(adm._b)
        p["use_admittance"] = bool(admittance)
        p["Lambda"], p["lam2_inversion"] = gains.Lambda, INVERSION_DAMPING**2
        p["max_force"], p["max_moment"] = safety.max_force_N, safety.max_moment_Nm
        p["lateral_max"], p["workspace_margin"] = safety.workspace_lateral_m, safety.workspace_margin_m
        p["tilt_max"], p["delta2"] = safety.max_tilt_rad, delta2_m
        p["lim_J"], p["lim_A"], p["lim_V"], p["lim_dt"] = lim._J, lim._A, lim._V, lim.dt_s
        p["duration"], p["ramp_s"] = duration_s, path.ramp_s
        p["n_zones"] = len(path.zones)
        for k, z in enumerate(path.zones):
            p["zones"][k] = z
        p["pause_lo"], p["pause_hi"] = pause_force_N
        p["has_seat"] = seat_z_m is not None
        p["seat_z"] = 0.0 if seat_z_m is None else seat_z_m
        p["seat_force"], p["hold_s"], p["max_duration"] = seat_force_N, hold_s, max_duration_s
        self.S = np.zeros(1, P.STATE)
        self.S[0]["t_done"] = np.nan
        self.S[0]["R0"] = np.eye(3)
        n_max = int((max_duration_s + hold_s + 1.0) * 1000) + 10
        self._log = np.zeros((n_max, P.LOG_WIDTH))
        # Load the compiled period now (tens of ms the first time in a process), not in the first
        # 1 ms period: a real Panda aborts a motion whose callback misses its deadline.
        z = np.zeros(7)
        P.insertion_period(self.P, self.S.copy(), np.zeros((1, P.LOG_WIDTH)), z, z, z, z, 1e-3)

    # ------------------------------------------------------------------ state, read-only views

    @property
    def t(self) -> float:
        return float(self.S[0]["t"])

    @property
    def n(self) -> int:
        return int(self.S[0]["n"])

    @property
    def R0(self) -> np.ndarray:
        """Peg orientation at the start: the reference of the Euler angles of x."""
        return self.S[0]["R0"].copy()

    @property
    def seated(self) -> bool:
        return bool(self.S[0]["seated"])

    @property
    def stopping(self) -> bool:
        return bool(self.S[0]["stopping"])

    @property
    def t_done(self) -> float | None:
        v = float(self.S[0]["t_done"])
        return None if math.isnan(v) else v

    # ------------------------------------------------------------------ helpers

    def task_pose(self, T_base_tip: np.ndarray) -> np.ndarray:
        """x = [p in Σh; XYZ Euler angles of R_0^T R_p]."""
        return K.task_pose(self.R_h, self.o_h, self.S[0]["R0"], np.ascontiguousarray(T_base_tip))

    def task_wrench(self, h_base: np.ndarray) -> np.ndarray:
        """[f in Σh; mu in Σ0]: the wrench in the axes of x."""
        return K.task_wrench(self.R_h, self.S[0]["R0"], np.asarray(h_base, dtype=float))

    def _reflex_message(self, code: int, value: float, x: np.ndarray) -> str:
        s = self.safety
        if code == 1:
            return f"force reflex: |f_hat| = {value:.1f} N > {s.max_force_N} N"
        if code == 2:
            return f"moment reflex: |mu_hat| = {value:.2f} N m > {s.max_moment_Nm} N m"
        if code == 3:
            return f"workspace: tip at {np.round(x[:3] * 1e3, 2)} mm in the hole frame"
        if code == 4:
            return f"workspace: tilt {math.degrees(value):.1f} deg"
        if code == P.TIMEOUT:
            return f"timeout: the insertion took more than {self.max_duration_s} s"
        return ""

    # ------------------------------------------------------------------ the callback

    def __call__(self, state: RobotState, period_s: float) -> JointVelocities:
        tic = time.perf_counter()
        cpu0 = time.thread_time()
        tau = state.tau_J if self.friction is None else state.tau_J - self.friction(state.dq)
        lg = self._log
        dq, done, code, value, i = P.insertion_period(self.P, self.S, lg, state.q, state.dq, tau,
                                                      state.dq_d, period_s)
        if code > 0:
            self.reflex = self._reflex_message(code, value, self.S[0]["x"])
        cmd = JointVelocities(dq, done)
        if i < len(lg):
            lg[i, P.LOG_STEP_US] = (time.perf_counter() - tic) * 1e6
            lg[i, P.LOG_STEP_US + 1] = (time.thread_time() - cpu0) * 1e6
        if self.probe is not None:
            self.probe()
        return cmd

    def log(self) -> dict:
        return P.split_log(self._log, min(self.n, len(self._log)), P.LOG_COLUMNS)
