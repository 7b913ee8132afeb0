"""The insertion controller's whole 1 kHz period as ONE compiled call.

`insertion.InsertionController` documents the control law step by step; this module is its body.
Every step is one of the equation kernels of `_kernels` (observer eq. 10, wrench eq. 12, low-pass
and dead zone, admittance eq. 13-14, inversion eq. 15, reflexes, rate limiter) or `chain` (model
terms), called in the same order as before they were fused, plus `path_step`, the compiled
`trajectory.SpeedCappedPath.step`.  Why one call: each Python-to-native call costs 5-15 us when
the caches are cold (the simulator's step runs between two periods), and a period made of a dozen
of them could not stay under its 100 us budget.

The controller's constants and state are numpy structured scalars (`PARAMS`, `STATE`), so the
call passes three arrays and a handful of numbers, and every field keeps its name.
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from peghole_cli.control import _kernels as K
from peghole_cli.control.chain import chain_terms

_JIT = dict(cache=True, nogil=True)

MAX_ZONES = 4

PARAMS = np.dtype([
    # model (chain.SerialChain) and the peg-tip frame on the flange
    ("R_pl", "f8", (7, 3, 3)), ("p_pl", "f8", (7, 3)), ("axis", "i8", (7,)), ("mass", "f8", (7,)),
    ("com", "f8", (7, 3)), ("I_com", "f8", (7, 3, 3)), ("T_last_flange", "f8", (4, 4)),
    ("gravity", "f8", (3,)), ("T_ff", "f8", (4, 4)),
    # task frame: estimated hole frame
    ("R_h", "f8", (3, 3)), ("o_h", "f8", (3,)),
    # observer, wrench, conditioning
    ("K_o", "f8", (7,)), ("lam2_wrench", "f8"), ("lowpass_alpha", "f8"),
    ("dead_zone_force", "f8"), ("dead_zone_moment", "f8"),
    # admittance (ZOH coefficients), inversion
    ("adm_a", "f8", (3, 6)), ("adm_b", "f8", (3, 6)), ("use_admittance", "b1"),
    ("Lambda", "f8", (6,)), ("lam2_inversion", "f8"),
    # safety
    ("max_force", "f8"), ("max_moment", "f8"), ("lateral_max", "f8"), ("workspace_margin", "f8"),
    ("tilt_max", "f8"), ("delta2", "f8"),
    # rate limiter
    ("lim_J", "f8", (7,)), ("lim_A", "f8", (7,)), ("lim_V", "f8", (7,)), ("lim_dt", "f8"),
    # reference path (trajectory.SpeedCappedPath on a Quintic, axis 2)
    ("duration", "f8"), ("zones", "f8", (MAX_ZONES, 3)), ("n_zones", "i8"), ("ramp_s", "f8"),
    ("pause_lo", "f8"), ("pause_hi", "f8"), ("has_seat", "b1"), ("seat_z", "f8"),
    ("seat_force", "f8"), ("hold_s", "f8"), ("max_duration", "f8"),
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
    ("dq_last", "f8", (7,)), ("ddq_last", "f8", (7,)),
    # path
    ("x_start", "f8", (6,)), ("x_goal", "f8", (6,)), ("tau", "f8"), ("rate", "f8"),
    ("last_x", "f8", (6,)), ("last_v", "f8", (6,)), ("has_last", "b1"),
    # this period's task quantities
    ("x", "f8", (6,)), ("x_d", "f8", (6,)), ("dx_d", "f8", (6,)), ("x_r", "f8", (6,)),
    ("T_phi", "f8", (3, 3)), ("dq", "f8", (7,)),
])

# Columns of the log (one row per period), name -> (first column, width).
LOG_FIELDS = (("t_s", 1), ("x", 6), ("x_d", 6), ("x_r", 6), ("h_hat", 6), ("h_filtered", 6),
              ("h_dead_zone", 6), ("q_rad", 7), ("dq_cmd_rad_s", 7), ("tau_e_hat", 7),
              ("step_us", 1), ("step_cpu_us", 1))
LOG_COLUMNS: dict[str, tuple[int, int]] = {}
_c = 0
for _name, _w in LOG_FIELDS:
    LOG_COLUMNS[_name] = (_c, _w)
    _c += _w
LOG_WIDTH = _c
LOG_STEP_US = LOG_COLUMNS["step_us"][0]
# `insertion_period` writes the row with these column numbers:
assert [LOG_COLUMNS[k][0] for k in ("x", "x_d", "x_r", "h_hat", "h_filtered", "h_dead_zone",
                                    "q_rad", "dq_cmd_rad_s", "tau_e_hat", "step_us")] == \
    [1, 7, 13, 19, 25, 31, 37, 44, 51, 58]

# reflex codes returned by `insertion_period` (1-4 as `_kernels.insertion_safety`)
TIMEOUT = 5


@nb.njit(**_JIT)
def quintic_eval(start, goal, T, t, out_x, out_v):
    """`trajectory.Quintic.evaluate` (position and velocity) into out_x, out_v."""
    u = t / T
    if u <= 0.0:
        s, ds = 0.0, 0.0
    elif u >= 1.0:
        s, ds = 1.0, 0.0
    else:
        u2 = u * u
        u3 = u2 * u
        s = u3 * (10.0 - 15.0 * u + 6.0 * u2)
        ds = 30.0 * u2 * (1.0 - 2.0 * u + u2)
    for i in range(start.shape[0]):
        d = goal[i] - start[i]
        out_x[i] = start[i] + s * d
        out_v[i] = (ds / T) * d


@nb.njit(**_JIT)
def path_step(start, goal, T, axis, zones, n_zones, ramp_s, state, last_x, last_v, has_last, dt,
              coordinate, scale, out_x, out_v):
    """`trajectory.SpeedCappedPath.step` compiled: state = [tau, rate] (in place), last_x/last_v
    the previous reference (valid when has_last); returns has_last (True)."""
    if not has_last:
        quintic_eval(start, goal, T, state[0], last_x, last_v)
    c = coordinate
    rate = 1.0
    for k in range(n_zones):
        lo, hi, cap = zones[k, 0], zones[k, 1], zones[k, 2]
        if lo <= c <= hi:
            vv = 0.0
            for i in range(last_v.shape[0]):
                vv += last_v[i] * last_v[i]
            speed = math.sqrt(vv)
            if speed > cap:
                rate = min(rate, cap / speed)
    target = scale * rate
    step = dt / ramp_s if ramp_s > 0.0 else np.inf
    state[1] += min(step, max(-step, target - state[1]))
    state[0] = min(state[0] + dt * state[1], T)
    quintic_eval(start, goal, T, state[0], last_x, last_v)
    for i in range(out_x.shape[0]):
        out_x[i] = last_x[i]
        out_v[i] = last_v[i] * state[1]
    return True


@nb.njit(**_JIT)
def insertion_period(P, S, L, q, dq, tau, dq_d, dt):
    """One period of the insertion (see `insertion.InsertionController`).

    Returns (command dq (a new array, also left in ``S[0].dq``), motion finished (stopping and
    at rest), reflex code, its value, log row index): code 0 none, 1-4 as
    `_kernels.insertion_safety`, 5 timeout, -1 when the motion ended normally this period."""
    p = P[0]
    s = S[0]
    s.t += dt
    chain_terms(q, dq, p.R_pl, p.p_pl, p.axis, p.mass, p.com, p.I_com, p.T_last_flange,
                p.gravity, p.T_ff, s.T_flange, s.T_tip, s.J, s.M, s.Ctdq, s.g, True)
    if not s.started:  # InsertionController._start
        for i in range(7):
            s.dq_last[i] = dq_d[i]
            s.ddq_last[i] = 0.0
        for i in range(3):
            for j in range(3):
                s.R0[i, j] = s.T_tip[i, j]
        s.x_start[:] = K.task_pose(p.R_h, p.o_h, s.R0, s.T_tip)
        s.x_goal[:] = 0.0
        s.x_goal[2] = -p.delta2
        s.tau, s.rate, s.has_last = 0.0, 1.0, False
        s.h_f[:] = 0.0
        s.adm_dx[:] = 0.0
        s.adm_ddx[:] = 0.0
        s.nu0[:] = K.matvec(s.M, dq)  # observer reset at t0 (eq. 9)
        s.integral[:] = 0.0
        s.tau_e_hat[:] = 0.0
        s.started = True
    # steps 2-3: eqs. (10), (12), task axes, low-pass, dead zone; x and T(phi)
    s.tau_e_hat[:] = K.observer_step_ct(p.K_o, s.M, s.Ctdq, s.g, dq, tau, s.nu0, s.integral,
                                        s.tau_e_hat, dt)
    s.h_hat[:] = K.pinv_transpose_apply(s.J, s.tau_e_hat, p.lam2_wrench)
    h_task = K.task_wrench(p.R_h, s.R0, s.h_hat)
    for i in range(6):
        s.h_f[i] += p.lowpass_alpha * (h_task[i] - s.h_f[i])
    s.h_dz[:] = K.dead_zone6(s.h_f, p.dead_zone_force, p.dead_zone_moment)
    s.x[:] = K.task_pose(p.R_h, p.o_h, s.R0, s.T_tip)
    s.T_phi[:, :] = K.euler_rate_matrix(s.x[3:])
    # reference: the speed-capped quintic, paused while the filtered force is high
    scale = 1.0
    if p.pause_hi > p.pause_lo:
        f = math.sqrt(s.h_f[0] * s.h_f[0] + s.h_f[1] * s.h_f[1] + s.h_f[2] * s.h_f[2])
        scale = min(1.0, max(0.0, (p.pause_hi - f) / (p.pause_hi - p.pause_lo)))
    tr = np.empty(2)
    tr[0], tr[1] = s.tau, s.rate
    s.has_last = path_step(s.x_start, s.x_goal, p.duration, 2, p.zones, p.n_zones, p.ramp_s, tr,
                           s.last_x, s.last_v, s.has_last, dt, s.x[2], scale, s.x_d, s.dx_d)
    s.tau, s.rate = tr[0], tr[1]
    if (p.has_seat and not s.seated and s.x[2] <= p.seat_z
            and abs(s.h_f[2]) >= p.seat_force):
        s.seated = True  # guarded end: the seat is felt, stop pushing towards P2
    if (s.tau >= p.duration or s.seated) and math.isnan(s.t_done):
        s.t_done = s.t
    # steps 4-6: admittance, eq. (15), reflexes, rate limiter
    timeout = not s.stopping and s.t >= p.max_duration
    finished = (not s.stopping and not math.isnan(s.t_done) and s.t >= s.t_done + p.hold_s)
    z_bottom = -p.delta2 - p.workspace_margin
    z_top = s.x_start[2] + p.workspace_margin
    check = not s.stopping
    stop_anyway = timeout or finished
    dq_cmd, code, value = K.insertion_act_limited(
        p.use_admittance, s.h_dz, s.T_phi, p.adm_a[0], p.adm_a[1], p.adm_a[2], p.adm_b[0],
        p.adm_b[1], p.adm_b[2], s.adm_dx, s.adm_ddx, s.x_d, s.dx_d, s.x, s.J, p.R_h, s.R0,
        p.Lambda, p.lam2_inversion, s.x_r, check, stop_anyway, s.h_hat,
        p.max_force, p.max_moment, p.lateral_max, z_bottom, z_top, p.tilt_max, s.dq_last,
        s.ddq_last, p.lim_J, p.lim_A, p.lim_V, p.lim_dt)
    s.dq[:] = dq_cmd
    result = 0
    if not s.stopping:
        if code != 0:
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
    at_rest = True
    for k in range(7):
        if s.dq[k] != 0.0:
            at_rest = False
    return s.dq.copy(), s.stopping and at_rest, result, value, i
