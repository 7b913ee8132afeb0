"""The controllers' whole 1 kHz periods, each ONE compiled call composed of the `_kernels`.

`insertion_period` runs, in order: the model terms (`chain`), the observer (eq. 10), the wrench
(eq. 12) in the task axes, the low-pass and the dead zone (§IV), the task pose and T(phi) (eq.
14), the speed-capped quintic reference, the admittance (eq. 13-14), the inversion (eq. 15), the
reflexes and the rate limiter.  `approach_period` runs the kinematics, eqs. (6)-(8), the finger
task and the rate limiter.  Nothing here is an equation of its own: every number is computed by a
kernel of `_kernels`.  Why one call: each Python-to-native call costs 5-15 us when the caches are
cold (the simulator's step runs between two periods), and a period made of a dozen of them could
not stay under its 100 us budget.

The controllers' constants and state are numpy structured scalars (`PARAMS`/`STATE`,
`APPROACH_PARAMS`/`APPROACH_STATE`), built by `insertion.insertion_params` and
`approach.approach_params`; every field keeps its name.
"""

from __future__ import annotations

import math

import numpy as np

from peghole_cli.control import _kernels as K
from peghole_cli.control._kernels import jit
from peghole_cli.control.chain import chain_kinematics, chain_terms

MAX_ZONES = 4
TARE_STATS = 3 + 2 * 7  # `_kernels.tare_add`'s running sums

PARAMS = np.dtype([
    # model (chain.SerialChain) and the peg-tip frame on the flange
    ("R_pl", "f8", (7, 3, 3)), ("p_pl", "f8", (7, 3)), ("axis", "i8", (7,)), ("mass", "f8", (7,)),
    ("com", "f8", (7, 3)), ("I_com", "f8", (7, 3, 3)), ("T_last_flange", "f8", (4, 4)),
    ("gravity", "f8", (3,)), ("T_ff", "f8", (4, 4)),
    # task frame: estimated hole frame
    ("R_h", "f8", (3, 3)), ("o_h", "f8", (3,)),
    # observer, wrench, conditioning
    ("K_o", "f8", (7,)), ("lam2_wrench", "f8"), ("lowpass_alpha", "f8"),
    ("subtract_friction", "b1"), ("phi1", "f8", (7,)), ("phi2", "f8", (7,)), ("phi3", "f8", (7,)),
    ("dead_zone_force", "f8"), ("dead_zone_moment", "f8"),
    # admittance (ZOH coefficients), inversion
    ("adm_a", "f8", (3, 6)), ("adm_b", "f8", (3, 6)), ("use_admittance", "b1"),
    ("Lambda", "f8", (6,)), ("lam2_inversion", "f8"),
    # safety
    ("max_force", "f8"), ("max_moment", "f8"), ("lateral_max", "f8"), ("workspace_margin", "f8"),
    ("tilt_max", "f8"), ("delta2", "f8"),
    # rate limiter
    ("lim_J", "f8", (7,)), ("lim_A", "f8", (7,)), ("lim_V", "f8", (7,)), ("lim_dt", "f8"),
    # reference path (`_kernels.path_step` on the quintic, coordinate: the measured x[2])
    ("duration", "f8"), ("zones", "f8", (MAX_ZONES, 3)), ("n_zones", "i8"), ("ramp_s", "f8"),
    ("pause_lo", "f8"), ("pause_hi", "f8"), ("has_seat", "b1"), ("seat_z", "f8"),
    ("seat_force", "f8"), ("hold_s", "f8"), ("max_duration", "f8"),
    # tare (`_kernels.tare_add`/`tare_bias`): height z = (p_tip - tare_o) . tare_a
    ("use_tare", "b1"), ("tare_fit", "b1"), ("tare_settle", "f8"), ("tare_hold", "f8"),
    ("tare_min_z", "f8"), ("tare_contact", "f8"), ("tare_max_force", "f8"),
    ("tare_prior_var", "f8"), ("tare_o", "f8", (3,)), ("tare_a", "f8", (3,)),
    ("tare_init", "f8", (TARE_STATS,)),
])

STATE = np.dtype([
    ("t", "f8"), ("n", "i8"), ("started", "b1"), ("stopping", "b1"), ("seated", "b1"),
    ("t_done", "f8"),  # NaN until the path's end or the seat
    ("R0", "f8", (3, 3)),
    # model terms of this period
    ("T_flange", "f8", (4, 4)), ("T_tip", "f8", (4, 4)), ("J", "f8", (6, 7)), ("M", "f8", (7, 7)),
    ("Ctdq", "f8", (7,)), ("g", "f8", (7,)),
    # observer, filters, admittance, limiter
    ("nu0", "f8", (7,)), ("integral", "f8", (7,)), ("tau_e_hat", "f8", (7,)),
    ("h_hat", "f8", (6,)), ("h_f", "f8", (6,)), ("h_dz", "f8", (6,)),
    ("adm_dx", "f8", (6,)), ("adm_ddx", "f8", (6,)),
    ("dq_last", "f8", (7,)), ("ddq_last", "f8", (7,)), ("dq_prev", "f8", (7,)),
    ("resyncs", "i8"),
    # tare: running sums, frozen by a contact, checked once; this period's bias, raw wrench
    ("tare_stats", "f8", (TARE_STATS,)), ("tare_frozen", "b1"), ("tare_checked", "b1"),
    ("tau_tare", "f8", (7,)), ("h_raw", "f8", (6,)),
    # path
    ("x_start", "f8", (6,)), ("x_goal", "f8", (6,)), ("tau", "f8"), ("rate", "f8"),
    ("last_x", "f8", (6,)), ("last_v", "f8", (6,)), ("has_last", "b1"),
    # this period's task quantities
    ("x", "f8", (6,)), ("x_d", "f8", (6,)), ("dx_d", "f8", (6,)), ("x_r", "f8", (6,)),
    ("T_phi", "f8", (3, 3)), ("dq", "f8", (7,)),
])


def log_columns(fields: tuple[tuple[str, int], ...]) -> tuple[dict[str, tuple[int, int]], int]:
    """A log's column layout: name -> (first column, width), and the row width."""
    columns, c = {}, 0
    for name, width in fields:
        columns[name] = (c, width)
        c += width
    return columns, c


def split_log(log: np.ndarray, n: int, columns: dict[str, tuple[int, int]]) -> dict:
    """The first ``n`` rows of a log, one array (copy) per named column group."""
    out = {}
    for name, (c, w) in columns.items():
        v = log[:n, c:c + w]
        out[name] = (v[:, 0] if w == 1 else v).copy()
    return out


# Columns of the log (one row per period), name -> (first column, width).
LOG_FIELDS = (("t_s", 1), ("x", 6), ("x_d", 6), ("x_r", 6), ("h_hat", 6), ("h_filtered", 6),
              ("h_dead_zone", 6), ("q_rad", 7), ("dq_cmd_rad_s", 7), ("tau_e_hat", 7),
              ("tau_tare", 7), ("step_us", 1), ("step_cpu_us", 1))
LOG_COLUMNS, LOG_WIDTH = log_columns(LOG_FIELDS)
LOG_STEP_US = LOG_COLUMNS["step_us"][0]
# `insertion_period` writes the row with these column numbers:
assert [LOG_COLUMNS[k][0] for k in ("x", "x_d", "x_r", "h_hat", "h_filtered", "h_dead_zone",
                                    "q_rad", "dq_cmd_rad_s", "tau_e_hat", "tau_tare",
                                    "step_us")] == \
    [1, 7, 13, 19, 25, 31, 37, 44, 51, 58, 65]

# reflex codes returned by `insertion_period` (1-4 as `_kernels.insertion_safety`)
TIMEOUT = 5
TARE_TOO_LARGE = 6  # the free-space estimate (model error) exceeds ``tare_max_force``


@jit
def _start_insertion(p, s, dq, dq_d):
    """The first period: limiter from the last command, x_start, the path and filters at zero,
    the observer reset at t0 (eq. 9: nu(t0) = M dq, so dq(t0) need not be zero)."""
    for i in range(7):
        s.dq_last[i] = dq_d[i]
        s.dq_prev[i] = dq_d[i]
        s.ddq_last[i] = 0.0
    for i in range(3):
        for j in range(3):
            s.R0[i, j] = s.T_tip[i, j]
    s.tare_stats[:] = p.tare_init
    s.x_start[:] = K.task_pose(p.R_h, p.o_h, s.R0, s.T_tip)
    s.x_goal[:] = 0.0
    s.x_goal[2] = -p.delta2
    s.tau, s.rate, s.has_last = 0.0, 1.0, False
    s.h_f[:] = 0.0
    s.adm_dx[:] = 0.0
    s.adm_ddx[:] = 0.0
    s.nu0[:] = K.generalized_momentum(s.M, dq)
    s.integral[:] = 0.0
    s.tau_e_hat[:] = 0.0
    s.started = True


@jit
def _reference(p, s, dt):
    """x_d, dx_d: the speed-capped quintic, paused while the filtered force is high; the seat."""
    if s.t < p.tare_hold:  # the tare's first samples: at rest at the start
        s.x_d[:] = s.x_start
        s.dx_d[:] = 0.0
        return
    scale = K.pause_scale(s.h_f, p.pause_lo, p.pause_hi)
    tr = np.empty(2)
    tr[0], tr[1] = s.tau, s.rate
    s.has_last = K.path_step(s.x_start, s.x_goal, p.duration, p.zones, p.n_zones, p.ramp_s, tr,
                             s.last_x, s.last_v, s.has_last, dt, s.x[2], scale, s.x_d, s.dx_d)
    s.tau, s.rate = tr[0], tr[1]
    if (p.has_seat and not s.seated and s.x[2] <= p.seat_z
            and s.h_f[2] >= p.seat_force):
        # guarded end: deep enough AND the surface pushes the peg back out along the axis
        # (the tared estimate: a model error cannot fake it); stop pushing towards P2
        s.seated = True
    if (s.tau >= p.duration or s.seated) and math.isnan(s.t_done):
        s.t_done = s.t


@jit
def _act(p, s, h_safety, check_safety, stop_anyway):
    """Admittance (eqs. 13-14, state in place) -> x_r, eq. (15), the reflexes (when
    ``check_safety``), then the rate limiter towards that command, or towards zero when stopping
    (a reflex now, ``stop_anyway``, or stopped before).  Returns (command, reflex code, value)."""
    dx_r = s.dx_d.copy()
    if p.use_admittance:
        u = -K.analytic_wrench(s.h_dz, s.T_phi)
        K.admittance_step(p.adm_a, p.adm_b, s.adm_dx, s.adm_ddx, u)
        for i in range(6):
            s.x_r[i] = s.x_d[i] - s.adm_dx[i]
            dx_r[i] = s.dx_d[i] - s.adm_ddx[i]
    else:
        s.x_r[:] = s.x_d
    JA = K.analytic_jacobian(s.J, p.R_h, s.R0, s.T_phi)
    dq = K.inversion_velocity(JA, dx_r, s.x_r, s.x, p.Lambda, p.lam2_inversion)
    code, value = 0, 0.0
    if check_safety:
        code, value = K.insertion_safety(h_safety, s.x, p.max_force, p.max_moment, p.lateral_max,
                                         -p.delta2 - p.workspace_margin,
                                         s.x_start[2] + p.workspace_margin, p.tilt_max)
    if code != 0 or stop_anyway or not check_safety:
        for i in range(dq.shape[0]):
            dq[i] = 0.0
    s.dq_prev[:] = s.dq_last
    return K.limit_rate_step(dq, s.dq_last, s.ddq_last, p.lim_J, p.lim_A, p.lim_V, p.lim_dt), \
        code, value


@jit
def _tare(p, s):
    """The tared wrench into ``s.h_hat`` (eq. (12) on ``tau_e_hat - tau_tare``); returns the
    wrench the reflexes check.

    Until the observer has settled (``tare_settle``, a few 1/K_o after its reset) nothing is
    known of the model error: the controller sees no wrench and the reflexes see the raw one.
    Then, while fitting (``tare_fit``), every period with the tip at least ``tare_min_z`` above
    the hole is a free-space sample of the model error, unless the tared force of the last
    period exceeded ``tare_contact`` (something touched: the fit freezes for good), and the
    tare is the line `_kernels.tare_bias` of the samples at this height.  Without fitting the
    tare is the line of ``tare_init`` (e.g. the insertion's, for the withdrawal)."""
    if not p.use_tare:
        s.tau_tare[:] = 0.0
        s.h_hat[:] = K.wrench_estimate(s.J, s.tau_e_hat, p.lam2_wrench)
        return s.h_hat
    if s.t < p.tare_settle:
        s.tau_tare[:] = s.tau_e_hat
        s.h_hat[:] = 0.0
        s.h_raw[:] = K.wrench_estimate(s.J, s.tau_e_hat, p.lam2_wrench)
        return s.h_raw
    z = 0.0
    for i in range(3):
        z += (s.T_tip[i, 3] - p.tare_o[i]) * p.tare_a[i]
    if p.tare_fit and not s.tare_frozen and z >= p.tare_min_z:
        if s.tare_stats[0] > 0.0 and (s.h_hat[0] ** 2 + s.h_hat[1] ** 2 + s.h_hat[2] ** 2
                                      > p.tare_contact ** 2):
            s.tare_frozen = True
        else:
            K.tare_add(s.tare_stats, z, s.tau_e_hat)
    K.tare_bias(s.tare_stats, z, p.tare_prior_var, s.tau_tare)
    s.h_hat[:] = K.wrench_estimate(s.J, s.tau_e_hat - s.tau_tare, p.lam2_wrench)
    return s.h_hat


@jit
def insertion_period(P, S, L, q, dq, tau_J, dq_d, dt):
    """One period of the insertion (see `insertion`).

    Returns (command dq (a new array, also left in ``S[0].dq``), motion finished (stopping and
    at rest), reflex code, its value, log row index): code 0 none, 1-4 as
    `_kernels.insertion_safety`, 5 timeout, -1 when the motion ended normally this period."""
    p = P[0]
    s = S[0]
    s.t += dt
    chain_terms(q, dq, p.R_pl, p.p_pl, p.axis, p.mass, p.com, p.I_com, p.T_last_flange,
                p.gravity, p.T_ff, s.T_flange, s.T_tip, s.J, s.M, s.Ctdq, s.g, True)
    if not s.started:
        _start_insertion(p, s, dq, dq_d)
    elif K.limiter_resync(dq_d, dt, p.lim_dt, s.dq_prev, s.dq_last, s.ddq_last) != 0:
        s.resyncs += 1
    tau = tau_J
    if p.subtract_friction:  # eq. (10)'s -F dq, for motor-side torques only (see `observer`)
        tau_f = np.empty(7)
        K.gaz_friction(dq, p.phi1, p.phi2, p.phi3, tau_f)
        tau = tau_J - tau_f
    # eq. (10): the raw estimate (the observer's own state)
    s.tau_e_hat[:] = K.observer_step(p.K_o, s.M, s.Ctdq, s.g, dq, tau, s.nu0, s.integral,
                                     s.tau_e_hat, dt)
    # the tare: in free space the estimate is the model error; subtract its fit (`_tare`)
    h_safety = _tare(p, s)
    K.lowpass_step(p.lowpass_alpha, K.task_wrench(p.R_h, s.R0, s.h_hat), s.h_f)
    s.h_dz[:] = K.dead_zone6(s.h_f, p.dead_zone_force, p.dead_zone_moment)
    s.x[:] = K.task_pose(p.R_h, p.o_h, s.R0, s.T_tip)
    s.T_phi[:, :] = K.euler_rate_matrix(s.x[3:])
    _reference(p, s, dt)
    # admittance, eq. (15), reflexes, rate limiter
    timeout = not s.stopping and s.t >= p.max_duration
    finished = (not s.stopping and not math.isnan(s.t_done) and s.t >= s.t_done + p.hold_s)
    tare_code, tare_value = 0, 0.0
    if p.use_tare and not s.tare_checked and s.t >= p.tare_hold:
        s.tare_checked = True
        h_bias = K.wrench_estimate(s.J, s.tau_tare, p.lam2_wrench)
        tare_value = math.sqrt(h_bias[0] ** 2 + h_bias[1] ** 2 + h_bias[2] ** 2)
        if tare_value > p.tare_max_force:
            tare_code = TARE_TOO_LARGE
    dq_cmd, code, value = _act(p, s, h_safety, not s.stopping,
                               timeout or finished or tare_code != 0)
    s.dq[:] = dq_cmd
    result = 0
    if not s.stopping:
        if tare_code != 0:
            result, value = tare_code, tare_value
        elif code != 0:
            result = code
        elif timeout:
            result = TIMEOUT
        elif finished:
            result = -1
        if result != 0:
            s.stopping = True
    # the log row (step times are written by the caller)
    i = s.n
    s.n += 1
    if i < L.shape[0]:
        row = L[i]
        row[0] = s.t
        row[1:7] = s.x
        row[7:13] = s.x_d
        row[13:19] = s.x_r
        row[19:25] = s.h_hat
        row[25:31] = s.h_f
        row[31:37] = s.h_dz
        row[37:44] = q
        row[44:51] = s.dq
        row[51:58] = s.tau_e_hat
        row[58:65] = s.tau_tare
    at_rest = True
    for k in range(7):
        if s.dq[k] != 0.0:
            at_rest = False
    return s.dq.copy(), s.stopping and at_rest, result, value, i


# --------------------------------------------------------------------------- the approach (CLIK)

MAX_SEGMENTS = 4

APPROACH_PARAMS = np.dtype([
    ("R_pl", "f8", (7, 3, 3)), ("p_pl", "f8", (7, 3)), ("axis", "i8", (7,)),
    ("T_last_flange", "f8", (4, 4)), ("T_ff", "f8", (4, 4)),
    ("a_insert", "f8", (3,)), ("seg_goal", "f8", (MAX_SEGMENTS, 3)),
    ("seg_T", "f8", (MAX_SEGMENTS,)), ("n_seg", "i8"), ("t_end", "f8"),
    ("k", "f8"), ("K", "f8", (3,)), ("tol_sigma1", "f8"), ("tol_position", "f8"),
    ("settle_timeout", "f8"),
    ("has_finger", "b1"), ("x_hole", "f8", (3,)), ("k_finger", "f8"), ("q7_lo", "f8"),
    ("q7_hi", "f8"),
    ("align_damping", "f8"), ("position_damping", "f8"), ("position_threshold", "f8"),
    ("lim_J", "f8", (7,)), ("lim_A", "f8", (7,)), ("lim_V", "f8", (7,)), ("lim_dt", "f8"),
])

APPROACH_STATE = np.dtype([
    ("t", "f8"), ("n", "i8"), ("started", "b1"), ("stopping", "b1"), ("converged", "b1"),
    ("sigma1", "f8"), ("position_error", "f8"), ("sigma3", "f8"), ("finger_sign", "f8"),
    ("seg_start", "f8", (MAX_SEGMENTS, 3)),
    ("T_flange", "f8", (4, 4)), ("T_tip", "f8", (4, 4)), ("J", "f8", (6, 7)),
    ("R", "f8", (7, 3, 3)), ("p", "f8", (7, 3)),
    ("dq_last", "f8", (7,)), ("ddq_last", "f8", (7,)), ("dq", "f8", (7,)),
    ("dq_prev", "f8", (7,)), ("resyncs", "i8"),
])

APPROACH_LOG_FIELDS = (("t_s", 1), ("sigma1", 1), ("p_tip_m", 3), ("p_d_m", 3), ("q_rad", 7),
                       ("dq_cmd_rad_s", 7), ("step_us", 1))
APPROACH_LOG_COLUMNS, APPROACH_LOG_WIDTH = log_columns(APPROACH_LOG_FIELDS)
assert [APPROACH_LOG_COLUMNS[k][0] for k in ("sigma1", "p_tip_m", "p_d_m", "q_rad",
                                             "dq_cmd_rad_s", "step_us")] == [1, 2, 5, 8, 15, 22]


@jit
def approach_period(P, S, L, q, dq_d, dt):
    """One period of the approach (see `approach`).  Returns (command dq (new
    array), motion finished, log row index)."""
    p = P[0]
    s = S[0]
    s.t += dt
    chain_kinematics(q, p.R_pl, p.p_pl, p.axis, p.T_last_flange, p.T_ff, s.R, s.p, s.T_flange,
                     s.T_tip, s.J)
    p_tip = s.T_tip[:3, 3]
    a_p = np.empty(3)
    y_p = np.empty(3)
    for i in range(3):
        a_p[i] = s.T_tip[i, 2]
        y_p[i] = s.T_tip[i, 1]
    if not s.started:  # the limiter from the last command; segments from the tip
        for i in range(7):
            s.dq_last[i] = dq_d[i]
            s.dq_prev[i] = dq_d[i]
            s.ddq_last[i] = 0.0
        for r in range(3):
            s.seg_start[0, r] = p_tip[r]
        for k in range(1, p.n_seg):
            s.seg_start[k] = p.seg_goal[k - 1]
        s.started = True
    elif K.limiter_resync(dq_d, dt, p.lim_dt, s.dq_prev, s.dq_last, s.ddq_last) != 0:
        s.resyncs += 1  # a late or lost period: continue from what the robot executed
    P1 = p.seg_goal[p.n_seg - 1]
    s.sigma1 = K.alignment_error(p.a_insert, a_p)
    s.position_error = K.distance(P1, p_tip)
    # desired tip position: the quintic segment at t, P1 after the last one
    p_d = P1.copy()
    dp_d = np.zeros(3)
    ddp_d = np.empty(3)
    t0 = 0.0
    for k in range(p.n_seg):
        if s.t < t0 + p.seg_T[k]:
            K.quintic_eval(s.seg_start[k], p.seg_goal[k], p.seg_T[k], s.t - t0, p_d, dp_d,
                           ddp_d)
            break
        t0 += p.seg_T[k]
    zero = np.zeros(7)
    s.dq_prev[:] = s.dq_last
    if s.stopping:
        dq = K.limit_rate_step(zero, s.dq_last, s.ddq_last, p.lim_J, p.lim_A, p.lim_V, p.lim_dt)
    else:
        if s.t >= p.t_end:
            # Half the tolerances: the ramp to a stop must not leave them above.
            s.converged = (s.sigma1 < 0.5 * p.tol_sigma1
                           and s.position_error < 0.5 * p.tol_position)
            if s.converged or s.t >= p.t_end + p.settle_timeout:
                s.stopping = True
        J1 = K.alignment_jacobian(p.a_insert, a_p, s.J[3:])
        dq = K.task_priority_velocity(s.sigma1, J1, s.J[:3], p_d, dp_d, p_tip, p.k, p.K,
                                      p.align_damping, p.position_damping, p.position_threshold)
        if p.has_finger:
            axis_sign = 1.0 if (a_p[0] * s.J[3, 6] + a_p[1] * s.J[4, 6]
                                + a_p[2] * s.J[5, 6]) >= 0.0 else -1.0
            dq3, sigma3, sign = K.finger_task_velocity(y_p, a_p, p.x_hole, q[6], axis_sign,
                                                       p.q7_lo, p.q7_hi, s.finger_sign, J1, s.J,
                                                       p.k_finger, p.align_damping)
            s.sigma3 = sigma3
            if sign != 0.0:
                s.finger_sign = sign
            for i in range(7):
                dq[i] += dq3[i]
        if s.stopping:
            dq = zero
        dq = K.limit_rate_step(dq, s.dq_last, s.ddq_last, p.lim_J, p.lim_A, p.lim_V, p.lim_dt)
    s.dq[:] = dq
    at_rest = True
    for k in range(7):
        if dq[k] != 0.0:
            at_rest = False
    done = s.stopping and at_rest
    i = s.n
    s.n += 1
    if i < L.shape[0]:
        row = L[i]
        row[0] = s.t
        row[1] = s.sigma1
        row[2:5] = p_tip
        row[5:8] = p_d
        row[8:15] = q
        row[15:22] = dq
    return dq.copy(), done, i
