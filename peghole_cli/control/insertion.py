"""The 1 kHz insertion controller (paper §III-D, eqs. (9)-(15)).

Each period (`_period.insertion_period`, one compiled call of `_kernels` equations):
  1. model terms M, C^T dq, g and the peg-tip Jacobian J at the measured (q, dq);
  2. momentum observer (eq. 10) fed the link-side tau_J -> tau_e_hat; wrench h_hat (eq. 12);
  3. h_hat expressed in the task frame, low-pass filtered, dead zone (3 N / 1 N m, §IV);
  4. admittance filter (eq. 13-14) around the quintic x_d(t) from P1 to P2 -> x_r;
  5. kinematic inversion (eq. 15) ``dq = J_A^+ (dx_r + Lambda (x_r - x))``;
  6. safety: the command is rate-limited; a reflex stops the motion when the ESTIMATED force or
     moment exceeds its limit, or the tip leaves a workspace box around the hole axis.

Beyond the paper (needed on a stiff plant, where the observer's 1/K_o lag is slow next to how
fast a steel-on-steel contact force builds): the quintic's progress is slowed (with a ramp, never
a velocity step) to a contact speed near the rim and before the seat, it waits while the
filtered force is high (so x_d never runs away from a blocked peg), and the motion ends once the
seat is felt (guarded end) instead of pushing on to P2.

Task frame: positions in the estimated hole frame Σh (origin O_h, z = a_h outward: P1 at
z = +Δ1, P2 at z = -Δ2), orientation as XYZ Euler angles relative to the peg orientation at the
start (kept constant, phi_d = 0).  See `admittance` for the sign conventions.

`insertion_params` builds the controller's constants from the typed config (a pure function);
`InsertionController` is the control callback over them.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable

import numpy as np

from peghole_cli.config import InsertConfig
from peghole_cli.control import _period as P
from peghole_cli.control.admittance import zoh_coefficients
from peghole_cli.control.chain import SerialChain
from peghole_cli.control.filters import lowpass_alpha
from peghole_cli.control.limits import rate_limits
from peghole_cli.control.model import PandaModel
from peghole_cli.control.observer import WRENCH_DAMPING, validated_gains
from peghole_cli.interfaces import CONTROL_PERIOD_S, JointVelocities, RobotState

INVERSION_DAMPING = 1e-3
"""Constant damping of J_A^+ in eq. (15): negligible next to the task Jacobian's singular values
(~0.1-1 away from singularities) and it bounds the joint speeds near them."""
PATH_RAMP_S = 0.2
"""The reference's progress rate changes by at most 1/PATH_RAMP_S per second."""

TARE_SETTLE_TIME_CONSTANTS = 5.0
"""The tare's first sample is taken this many observer time constants (1/K_o) after its reset,
when the estimate has converged to the model error (to within e^-5)."""
TARE_SLOPE_PRIOR_M = 0.001
"""`_kernels.tare_bias` shrinks the tare's slope as if the heights sampled had this much more
spread [m]: a descent of centimetres gives the slope, a few millimetres give (almost) none."""

Zone = tuple[float, float, float]


def speed_zones(cfg: InsertConfig, peg_length_m: float) -> list[Zone]:
    """Capped-speed zones (z_lo, z_hi, v_cap) along the hole axis (z in Σh): around the rim and
    before the seat; zones with no cap (0) are left out."""
    above, below = cfg.rim_zone_m
    seat_top = -(peg_length_m - cfg.seat_zone_m)
    zones = [(-below, above, cfg.contact_speed_m_s),
             (-cfg.delta2_m - 0.01, seat_top, cfg.seat_speed_m_s)]
    return [(min(a, b), max(a, b), float(v)) for a, b, v in zones if v > 0.0]


def insertion_params(cfg: InsertConfig, model: PandaModel, T_flange_pegtip: np.ndarray,
                     T_base_hole: np.ndarray, peg_length_m: float, *,
                     admittance: bool = True) -> np.ndarray:
    """The insertion's constants (`_period.PARAMS`, shape (1,)) from the config.

    Args:
      cfg: the insert section (Table I gains, §IV conditioning, reference, safety).
      model, T_flange_pegtip: the controller's model and nominal Σp.
      T_base_hole: the ESTIMATED hole frame (z = outward axis a_h).
      peg_length_m: δ; the seat is felt below ``-(δ - seat_zone_m)`` in Σh.
      admittance: False gives the rigid (pure position) insertion, for comparison.
    """
    zones = speed_zones(cfg, peg_length_m)
    if len(zones) > P.MAX_ZONES:
        raise ValueError(f"at most {P.MAX_ZONES} speed zones, got {len(zones)}")
    chain = SerialChain.from_pinocchio(model.model, model.flange_id)
    T_h = np.asarray(T_base_hole, dtype=float)
    out = np.zeros(1, P.PARAMS)
    p = out[0]
    for name in ("R_pl", "p_pl", "axis", "mass", "com", "I_com", "T_last_flange", "gravity"):
        p[name] = getattr(chain, name)
    p["T_ff"] = np.asarray(T_flange_pegtip, dtype=float)
    p["R_h"], p["o_h"] = T_h[:3, :3], T_h[:3, 3]
    p["K_o"], p["lam2_wrench"] = validated_gains(cfg.K_o), WRENCH_DAMPING**2
    p["lowpass_alpha"] = lowpass_alpha(cfg.lowpass_cutoff_Hz, CONTROL_PERIOD_S)
    d = model.dynamics
    p["subtract_friction"] = cfg.observer_subtract_friction
    p["phi1"], p["phi2"], p["phi3"] = d.phi1_Nm, d.phi2_s_per_rad, d.phi3_rad_per_s
    p["dead_zone_force"], p["dead_zone_moment"] = cfg.dead_zone_force_N, cfg.dead_zone_moment_Nm
    p["adm_a"], p["adm_b"] = zoh_coefficients(cfg.M_p, cfg.D_p, cfg.K_p, CONTROL_PERIOD_S)
    p["use_admittance"] = bool(admittance)
    p["Lambda"], p["lam2_inversion"] = np.asarray(cfg.Lambda, dtype=float), INVERSION_DAMPING**2
    p["max_force"], p["max_moment"] = cfg.max_force_N, cfg.max_moment_Nm
    p["lateral_max"], p["workspace_margin"] = cfg.workspace_lateral_m, cfg.workspace_margin_m
    p["tilt_max"], p["delta2"] = np.deg2rad(cfg.max_tilt_deg), cfg.delta2_m
    p["lim_J"], p["lim_A"], p["lim_V"] = rate_limits(ride_through=True)
    p["lim_dt"] = CONTROL_PERIOD_S
    p["duration"], p["ramp_s"] = cfg.duration_s, PATH_RAMP_S
    p["n_zones"] = len(zones)
    for k, z in enumerate(zones):
        p["zones"][k] = z
    p["pause_lo"], p["pause_hi"] = cfg.pause_force_N
    p["has_seat"] = True
    p["seat_z"] = -(peg_length_m - cfg.seat_zone_m)
    p["seat_force"], p["hold_s"] = cfg.dead_zone_force_N, cfg.hold_s
    p["max_duration"] = cfg.max_duration_s
    K_o = validated_gains(cfg.K_o)
    settle = TARE_SETTLE_TIME_CONSTANTS / float(K_o.min())
    p["use_tare"], p["tare_fit"] = bool(cfg.tare), True
    p["tare_settle"] = settle
    p["tare_hold"] = max(cfg.tare_hold_s, settle) if cfg.tare else 0.0
    p["tare_min_z"], p["tare_contact"] = cfg.tare_above_m, cfg.tare_contact_N
    p["tare_max_force"], p["tare_prior_var"] = cfg.tare_max_force_N, TARE_SLOPE_PRIOR_M**2
    p["tare_o"], p["tare_a"] = T_h[:3, 3], T_h[:3, 2]
    return out


def withdrawal_params(cfg: InsertConfig, model: PandaModel, T_flange_pegtip: np.ndarray,
                      T_base_hole: np.ndarray, p_tip_base: np.ndarray, peg_length_m: float,
                      height_m: float, tare: np.ndarray | None = None) -> np.ndarray:
    """The insertion controller run backwards: the peg drawn out of the hole, straight up its
    axis from where the tip is, to ``height_m`` above the hole (Δ1: P1's height), with the same
    observer, admittance and reflexes, so that a peg that rubs the wall yields to it instead of
    loading it (a kinematic move drifts ~0.1 mm across the axis in simulation: the clearance).

    The task frame Σw has its origin at the tip and z = -a_h (x_goal = (0, 0, -Δ) of the
    insertion then lies Δ up the hole axis); the reference is a quintic whose peak speed is
    ``withdraw_speed_m_s``; there is no seat and no speed zone.

    ``tare``: the insertion's tare (`InsertionController.tare_stats`, heights along this hole's
    axis): the withdrawal subtracts the same line and fits none of its own (the peg is in the
    hole); without one it runs untared."""
    T_h = np.asarray(T_base_hole, dtype=float)
    a_h = T_h[:3, 2]
    p = np.asarray(p_tip_base, dtype=float)
    up = max(height_m - float((p - T_h[:3, 3]) @ a_h), 1e-3)
    T_w = np.eye(4)
    T_w[:3, 0], T_w[:3, 1], T_w[:3, 2] = T_h[:3, 0], -T_h[:3, 1], -a_h
    T_w[:3, 3] = p
    duration = max(1.875 * up / cfg.withdraw_speed_m_s, 0.5)  # a quintic peaks at 15/8 its mean
    out_cfg = cfg.model_copy(update={"delta2_m": up, "duration_s": duration,
                                     "contact_speed_m_s": 0.0, "seat_speed_m_s": 0.0})
    params = insertion_params(out_cfg, model, T_flange_pegtip, T_w, peg_length_m)
    p0 = params[0]
    p0["has_seat"] = False
    p0["tare_fit"] = False
    p0["tare_o"], p0["tare_a"] = T_h[:3, 3], a_h
    if tare is None or not cfg.tare:
        p0["use_tare"], p0["tare_hold"] = False, 0.0
    else:
        p0["tare_init"] = np.asarray(tare, dtype=float)
    return params


class InsertionController:
    """Control callback of the insertion over the constants of `insertion_params`.

    Args:
      params: `_period.PARAMS` (shape (1,)).
      probe: optional ``() -> None`` called once per period (simulation metrics only, e.g. to
        log the simulator's true contact wrench; never used by the control law).

    Its state is the structured scalar ``self.S`` (`_period.STATE`), its log ``log()``.
    """

    def __init__(self, params: np.ndarray, probe: Callable[[], None] | None = None):
        self.P = params
        self.probe = probe
        self.reflex: str = ""
        self.S = np.zeros(1, P.STATE)
        self.S[0]["t_done"] = np.nan
        self.S[0]["R0"] = np.eye(3)
        p = params[0]
        n_max = int((float(p["max_duration"]) + float(p["hold_s"]) + 1.0) * 1000) + 10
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
    def T_h(self) -> np.ndarray:
        """The estimated hole frame Σh the controller works in (4x4)."""
        p = self.P[0]
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = p["R_h"], p["o_h"]
        return T

    @property
    def R0(self) -> np.ndarray:
        """Peg orientation at the start: the reference of the Euler angles of x."""
        return self.S[0]["R0"].copy()

    @property
    def tare_stats(self) -> np.ndarray:
        """The tare's running sums (`_kernels.tare_add`; heights along the hole axis)."""
        return self.S[0]["tare_stats"].copy()

    @property
    def tare_frozen(self) -> bool:
        """The tare stopped sampling because a force appeared above the rim."""
        return bool(self.S[0]["tare_frozen"])

    @property
    def resyncs(self) -> int:
        """Late or lost periods the rate limiter resynchronised after."""
        return int(self.S[0]["resyncs"])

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

    def _reflex_message(self, code: int, value: float, x: np.ndarray) -> str:
        p = self.P[0]
        if code == 1:
            return f"force reflex: |f_hat| = {value:.1f} N > {float(p['max_force'])} N"
        if code == 2:
            return f"moment reflex: |mu_hat| = {value:.2f} N m > {float(p['max_moment'])} N m"
        if code == 3:
            return f"workspace: tip at {np.round(x[:3] * 1e3, 2)} mm in the hole frame"
        if code == 4:
            return f"workspace: tilt {math.degrees(value):.1f} deg"
        if code == P.TARE_TOO_LARGE:
            return (f"tare: the estimated wrench in free space is {value:.1f} N "
                    f"(> {float(p['tare_max_force'])} N): the robot's model or its torque "
                    "sensors are too far off to insert under force control")
        if code == P.TIMEOUT:
            return f"timeout: the insertion took more than {float(p['max_duration'])} s"
        return ""

    # ------------------------------------------------------------------ the callback

    def __call__(self, state: RobotState, period_s: float) -> JointVelocities:
        tic = time.perf_counter()
        cpu0 = time.thread_time()
        lg = self._log
        dq, done, code, value, i = P.insertion_period(self.P, self.S, lg, state.q, state.dq,
                                                      state.tau_J, state.dq_d, period_s)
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
