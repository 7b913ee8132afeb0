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
from peghole_cli.control.chain import chain_kinematics, chain_terms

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
              ("step_us", 1), ("step_cpu_us", 1))
LOG_COLUMNS, LOG_WIDTH = log_columns(LOG_FIELDS)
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
])

APPROACH_LOG_FIELDS = (("t_s", 1), ("sigma1", 1), ("p_tip_m", 3), ("p_d_m", 3), ("q_rad", 7),
                       ("dq_cmd_rad_s", 7), ("step_us", 1))
APPROACH_LOG_COLUMNS, APPROACH_LOG_WIDTH = log_columns(APPROACH_LOG_FIELDS)
assert [APPROACH_LOG_COLUMNS[k][0] for k in ("sigma1", "p_tip_m", "p_d_m", "q_rad",
                                             "dq_cmd_rad_s", "step_us")] == [1, 2, 5, 8, 15, 22]


@nb.njit(**_JIT)
def sym_eig(A):
    """Eigenvalues and eigenvectors (columns) of a small symmetric matrix, cyclic Jacobi sweeps
    (converged to machine precision; no LAPACK call).  Eigenvalues unsorted."""
    n = A.shape[0]
    a = A.copy()
    V = np.eye(n)
    for _sweep in range(50):
        off = 0.0
        scale = 0.0
        for i in range(n):
            scale += a[i, i] * a[i, i]
            for j in range(i + 1, n):
                off += a[i, j] * a[i, j]
        if off <= 1e-32 * scale or off == 0.0:
            break
        for p in range(n - 1):
            for q in range(p + 1, n):
                if a[p, q] == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * a[p, q])
                t = (1.0 if theta >= 0.0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):  # A <- A G
                    akp, akq = a[k, p], a[k, q]
                    a[k, p], a[k, q] = c * akp - s * akq, s * akp + c * akq
                for k in range(n):  # A <- G^T A
                    apk, aqk = a[p, k], a[q, k]
                    a[p, k], a[q, k] = c * apk - s * aqk, s * apk + c * aqk
                for k in range(n):
                    vkp, vkq = V[k, p], V[k, q]
                    V[k, p], V[k, q] = c * vkp - s * vkq, s * vkp + c * vkq
    w = np.empty(n)
    for i in range(n):
        w[i] = a[i, i]
    return w, V


@nb.njit(**_JIT)
def damped_pinv_row(a, damping, threshold):
    """`linalg.damped_pinv` of a 1 x n matrix (the row a): ``a^T / (|a|^2 + lambda^2)`` with the
    variable damping faded in below ``threshold``."""
    aa = 0.0
    for i in range(a.shape[0]):
        aa += a[i] * a[i]
    s_min = math.sqrt(aa)
    lam2 = damping * damping
    lam2 = 0.0 if s_min >= threshold else (1.0 - (s_min / threshold) ** 2) * lam2
    return a / (aa + lam2)


@nb.njit(**_JIT)
def damped_pinv_wide(A, damping, threshold):
    """`linalg.damped_pinv` of a wide m x n matrix (m > 1), variable damping."""
    m = A.shape[0]
    G = K.gram_damped(A, 0.0)
    w, _ = sym_eig(G)
    s_min = math.sqrt(max(w.min(), 0.0))
    lam2 = damping * damping
    lam2 = 0.0 if s_min >= threshold else (1.0 - (s_min / threshold) ** 2) * lam2
    for i in range(m):
        G[i, i] += lam2
    L = K.cholesky(G)
    out = np.empty((A.shape[1], m))
    e = np.zeros(m)
    for j in range(m):  # A^T (G + lam2 I)^-1, column by column
        e[:] = 0.0
        e[j] = 1.0
        col = K.chol_solve(L, e)
        for i in range(A.shape[1]):
            acc = 0.0
            for k in range(m):
                acc += A[k, i] * col[k]
            out[i, j] = acc
    return out


@nb.njit(**_JIT)
def null_projector(A, rcond):
    """``I - A^+ A`` with ``A^+`` numpy's pinv at ``rcond`` (singular values below rcond x the
    largest are dropped), from the eigen-decomposition of ``A A^T``."""
    m, n = A.shape
    G = K.gram_damped(A, 0.0)
    w, U = sym_eig(G)
    lam_max = w.max()
    N = np.eye(n)
    for i in range(m):
        if not w[i] > (rcond * rcond) * lam_max:
            continue
        v = np.zeros(n)  # A^T u_i / s_i: a unit right singular vector
        for j in range(n):
            acc = 0.0
            for k in range(m):
                acc += A[k, j] * U[k, i]
            v[j] = acc
        inv = 1.0 / w[i]
        for r in range(n):
            for c in range(n):
                N[r, c] -= v[r] * v[c] * inv
    return N


@nb.njit(**_JIT)
def task_priority_step(sigma1, J1, J_P, p_d, dp_d, p_p, k, Kp, align_damping, pos_damping,
                       pos_threshold):
    """`clik.task_priority_velocity` (eq. 8) compiled; ``J1`` is the row (n,)."""
    n = J1.shape[0]
    J1p = damped_pinv_row(J1, align_damping, align_damping)
    J2p = damped_pinv_wide(J_P, pos_damping, pos_threshold)
    e = np.empty(3)
    for i in range(3):
        e[i] = dp_d[i] + Kp[i] * (p_d[i] - p_p[i])
    v2 = K.matvec(J2p, e)
    j1v2 = 0.0
    for i in range(n):
        j1v2 += J1[i] * v2[i]
    out = np.empty(n)
    for i in range(n):  # J1^+ (-k sigma1) + (I - J1^+ J1) v2
        out[i] = J1p[i] * (-k * sigma1) + v2[i] - J1p[i] * j1v2
    return out


@nb.njit(**_JIT)
def finger_step(y_p, a_p, x_h, q7, axis_sign, q_lo, q_hi, prefer, J1, J, k3, align_damping):
    """`clik.choose_finger_direction`, `finger_angle` and `tertiary_velocity` compiled.
    Returns (dq (n,), sigma3, chosen sign; 0 when a_p is parallel to x_h)."""
    n = J.shape[1]
    c0, c1, c2 = (a_p[1] * x_h[2] - a_p[2] * x_h[1], a_p[2] * x_h[0] - a_p[0] * x_h[2],
                  a_p[0] * x_h[1] - a_p[1] * x_h[0])
    cn = math.sqrt(c0 * c0 + c1 * c1 + c2 * c2)
    if cn < 1e-6:
        return np.zeros(n), 0.0, 0.0
    c0, c1, c2 = c0 / cn, c1 / cn, c2 / cn
    best_key = (2.0, 2.0, np.inf)
    best_sign, best_angle = 0.0, 0.0
    for sign in (1.0, -1.0):
        d0, d1, d2 = sign * c0, sign * c1, sign * c2
        x0, x1, x2 = d1 * y_p[2] - d2 * y_p[1], d2 * y_p[0] - d0 * y_p[2], d0 * y_p[1] - d1 * y_p[0]
        angle = math.atan2(x0 * a_p[0] + x1 * a_p[1] + x2 * a_p[2],
                           d0 * y_p[0] + d1 * y_p[1] + d2 * y_p[2])
        target = q7 - axis_sign * angle
        feasible = q_lo <= target <= q_hi
        key = (0.0 if feasible else 1.0, 0.0 if sign == prefer else 1.0, abs(angle))
        if key < best_key:
            best_key, best_sign, best_angle = key, sign, angle
    sigma3 = best_angle
    J12 = np.empty((4, n))
    for j in range(n):
        J12[0, j] = J1[j]
        for r in range(3):
            J12[1 + r, j] = J[r, j]
    N12 = null_projector(J12, 1e-6)
    JN = np.empty(n)  # J3 N12 with J3 = a_p^T J_O
    for j in range(n):
        acc = 0.0
        for i in range(n):
            acc += (a_p[0] * J[3, i] + a_p[1] * J[4, i] + a_p[2] * J[5, i]) * N12[i, j]
        JN[j] = acc
    JNp = damped_pinv_row(JN, align_damping, align_damping)
    out = K.matvec(N12, JNp)
    for i in range(n):
        out[i] *= -k3 * sigma3
    return out, sigma3, best_sign


@nb.njit(**_JIT)
def approach_period(P, S, L, q, dq_d, dt):
    """One period of the approach (see `approach.ApproachController`).  Returns (command dq (new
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
    if not s.started:  # ApproachController._start
        for i in range(7):
            s.dq_last[i] = dq_d[i]
            s.ddq_last[i] = 0.0
        for r in range(3):
            s.seg_start[0, r] = p_tip[r]
        for k in range(1, p.n_seg):
            s.seg_start[k] = p.seg_goal[k - 1]
        s.started = True
    e = np.empty(3)
    s1 = 0.0
    pe = 0.0
    P1 = p.seg_goal[p.n_seg - 1]
    for i in range(3):
        e[i] = p.a_insert[i] - a_p[i]
        s1 += e[i] * e[i]
        pe += (P1[i] - p_tip[i]) ** 2
    s.sigma1 = s1  # eq. (6)
    s.position_error = math.sqrt(pe)
    # desired tip position: the quintic segment at t, P1 after the last one
    p_d = P1.copy()
    dp_d = np.zeros(3)
    t0 = 0.0
    for k in range(p.n_seg):
        if s.t < t0 + p.seg_T[k]:
            quintic_eval(s.seg_start[k], p.seg_goal[k], p.seg_T[k], s.t - t0, p_d, dp_d)
            break
        t0 += p.seg_T[k]
    zero = np.zeros(7)
    if s.stopping:
        dq = K.limit_rate_step(zero, s.dq_last, s.ddq_last, p.lim_J, p.lim_A, p.lim_V, p.lim_dt)
    else:
        if s.t >= p.t_end:
            # Half the tolerances: the ramp to a stop must not leave them above.
            s.converged = (s.sigma1 < 0.5 * p.tol_sigma1
                           and s.position_error < 0.5 * p.tol_position)
            if s.converged or s.t >= p.t_end + p.settle_timeout:
                s.stopping = True
        # eq. (7): J1 = 2 (a - a_p)^T S(a_p) J_O = 2 (e x a_p)^T J_O
        w0, w1, w2 = (2.0 * (e[1] * a_p[2] - e[2] * a_p[1]), 2.0 * (e[2] * a_p[0] - e[0] * a_p[2]),
                      2.0 * (e[0] * a_p[1] - e[1] * a_p[0]))
        J1 = np.empty(7)
        for j in range(7):
            J1[j] = w0 * s.J[3, j] + w1 * s.J[4, j] + w2 * s.J[5, j]
        dq = task_priority_step(s.sigma1, J1, s.J[:3], p_d, dp_d, p_tip, p.k, p.K,
                                p.align_damping, p.position_damping, p.position_threshold)
        if p.has_finger:
            axis_sign = 1.0 if (a_p[0] * s.J[3, 6] + a_p[1] * s.J[4, 6]
                                + a_p[2] * s.J[5, 6]) >= 0.0 else -1.0
            dq3, sigma3, sign = finger_step(y_p, a_p, p.x_hole, q[6], axis_sign, p.q7_lo,
                                            p.q7_hi, s.finger_sign, J1, s.J, p.k_finger,
                                            p.align_damping)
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
