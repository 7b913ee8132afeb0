"""numba kernels behind the 1 kHz controllers' equation functions (no allocation-heavy numpy
calls in the loop).  The public, documented functions live in `observer`, `filters`,
`admittance` and `insertion`; these are their compiled bodies."""

from __future__ import annotations

import math

import numba as nb
import numpy as np

_JIT = dict(cache=True, nogil=True)


# Small dense products written as loops: numba's ``@`` calls BLAS, whose per-call dispatch costs
# several microseconds when the caches are cold (a dozen such calls a period add up), and these
# matrices are at most 7x7.


@nb.njit(**_JIT)
def matmul(A, B):
    """``A B``."""
    n, m, p = A.shape[0], A.shape[1], B.shape[1]
    out = np.empty((n, p))
    for i in range(n):
        for j in range(p):
            acc = 0.0
            for k in range(m):
                acc += A[i, k] * B[k, j]
            out[i, j] = acc
    return out


@nb.njit(**_JIT)
def matTmul(A, B):
    """``A^T B``."""
    n, m, p = A.shape[1], A.shape[0], B.shape[1]
    out = np.empty((n, p))
    for i in range(n):
        for j in range(p):
            acc = 0.0
            for k in range(m):
                acc += A[k, i] * B[k, j]
            out[i, j] = acc
    return out


@nb.njit(**_JIT)
def matvec(A, v):
    """``A v``."""
    out = np.empty(A.shape[0])
    for i in range(A.shape[0]):
        acc = 0.0
        for k in range(A.shape[1]):
            acc += A[i, k] * v[k]
        out[i] = acc
    return out


@nb.njit(**_JIT)
def matTvec(A, v):
    """``A^T v``."""
    out = np.empty(A.shape[1])
    for i in range(A.shape[1]):
        acc = 0.0
        for k in range(A.shape[0]):
            acc += A[k, i] * v[k]
        out[i] = acc
    return out


@nb.njit(**_JIT)
def cholesky(A):
    """Lower Cholesky factor of a small SPD matrix."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        L[j, j] = np.sqrt(s)
        for i in range(j + 1, n):
            s = A[i, j]
            for k in range(j):
                s -= L[i, k] * L[j, k]
            L[i, j] = s / L[j, j]
    return L


@nb.njit(**_JIT)
def chol_solve(L, b):
    """Solve ``L L^T x = b`` (vector b)."""
    n = L.shape[0]
    y = np.empty(n)
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * y[k]
        y[i] = s / L[i, i]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = y[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]
    return x


@nb.njit(**_JIT)
def gram_damped(A, lam2):
    """``A A^T + lam2 I``."""
    m = A.shape[0]
    G = np.empty((m, m))
    for i in range(m):
        for j in range(m):
            acc = 0.0
            for k in range(A.shape[1]):
                acc += A[i, k] * A[j, k]
            G[i, j] = acc
    for i in range(m):
        G[i, i] += lam2
    return G


@nb.njit(**_JIT)
def pinv_transpose_apply(J, tau, lam2):
    """``(J J^T + lam2 I)^-1 J tau``: the damped ``J^{+T} tau``."""
    return chol_solve(cholesky(gram_damped(J, lam2)), matvec(J, tau))


@nb.njit(**_JIT)
def dls_apply(A, v, lam2):
    """``A^T (A A^T + lam2 I)^-1 v``: the damped ``A^+ v``."""
    return matTvec(A, chol_solve(cholesky(gram_damped(A, lam2)), v))


@nb.njit(**_JIT)
def observer_step(K_o, M, C, g, dq, tau, nu0, integral, tau_e_hat, dt):
    """Eq. (10), one period; updates ``integral`` in place and returns the new tau_e_hat."""
    n = dq.shape[0]
    Ctdq = matTvec(C, dq)
    Mdq = matvec(M, dq)
    out = np.empty(n)
    for i in range(n):
        integral[i] += dt * (tau[i] + Ctdq[i] - g[i] + tau_e_hat[i])
        out[i] = K_o[i] * (Mdq[i] - nu0[i] - integral[i])
    return out


@nb.njit(**_JIT)
def observer_step_ct(K_o, M, Ctdq, g, dq, tau, nu0, integral, tau_e_hat, dt):
    """`observer_step` given the vector ``C^T dq`` (`chain.chain_dynamics`) instead of C."""
    n = dq.shape[0]
    out = np.empty(n)
    for i in range(n):
        Mdq = 0.0
        for j in range(n):
            Mdq += M[i, j] * dq[j]
        integral[i] += dt * (tau[i] + Ctdq[i] - g[i] + tau_e_hat[i])
        out[i] = K_o[i] * (Mdq - nu0[i] - integral[i])
    return out


@nb.njit(**_JIT)
def dead_zone6(h, f_thr, m_thr):
    out = np.empty(6)
    for i in range(6):
        thr = f_thr if i < 3 else m_thr
        a = abs(h[i]) - thr
        out[i] = 0.0 if a <= 0.0 else (a if h[i] > 0.0 else -a)
    return out


@nb.njit(**_JIT)
def euler_xyz(R):
    p = -R[2, 0]
    p = min(1.0, max(-1.0, p))
    return np.array([np.arctan2(R[2, 1], R[2, 2]), np.arcsin(p), np.arctan2(R[1, 0], R[0, 0])])


@nb.njit(**_JIT)
def euler_rate_matrix(phi):
    cp, sp = np.cos(phi[1]), np.sin(phi[1])
    cy, sy = np.cos(phi[2]), np.sin(phi[2])
    T = np.zeros((3, 3))
    T[0, 0], T[0, 1] = cy * cp, -sy
    T[1, 0], T[1, 1] = sy * cp, cy
    T[2, 0], T[2, 2] = -sp, 1.0
    return T


@nb.njit(**_JIT)
def task_pose(R_h, o_h, R0, T_tip):
    """x = [R_h^T (p - o_h); euler_xyz(R0^T R_p)]."""
    x = np.empty(6)
    d = T_tip[:3, 3] - o_h
    x[:3] = matTvec(R_h, d)
    x[3:] = euler_xyz(matTmul(R0, T_tip[:3, :3]))
    return x


@nb.njit(**_JIT)
def task_wrench(R_h, R0, h):
    out = np.empty(6)
    out[:3] = matTvec(R_h, h[:3])
    out[3:] = matTvec(R0, h[3:])
    return out


@nb.njit(**_JIT)
def analytic_jacobian(J, R_h, R0, T_phi):
    """diag(R_h^T, T(phi)^-1 R0^T) J."""
    JA = np.empty((6, J.shape[1]))
    JA[:3] = matTmul(R_h, J[:3])
    # T(phi)^-1 in closed form (from T's own entries; cos(pitch) > 0 away from the singularity).
    cp = np.sqrt(T_phi[0, 0] ** 2 + T_phi[1, 0] ** 2)
    Ti = np.zeros((3, 3))
    Ti[0, 0], Ti[0, 1] = T_phi[1, 1] / cp, -T_phi[0, 1] / cp
    Ti[1, 0], Ti[1, 1] = T_phi[0, 1], T_phi[1, 1]
    Ti[2, 0], Ti[2, 1], Ti[2, 2] = -T_phi[2, 0] * T_phi[1, 1] / cp, T_phi[2, 0] * T_phi[0, 1] / cp, 1.0
    JA[3:] = matmul(Ti, matTmul(R0, J[3:]))
    return JA


@nb.njit(**_JIT)
def limit_rate(dq_cmd, dq_last, ddq_last, J, A, V, dt):
    """`peghole_cli.control.limits.limit_rate` compiled (same operations, same order)."""
    n = dq_cmd.shape[0]
    out = np.empty(n)
    for i in range(n):
        jerk = ((dq_cmd[i] - dq_last[i]) / dt - ddq_last[i]) / dt
        jerk = min(max(jerk, -J[i]), J[i])
        acc = ddq_last[i] + jerk * dt
        safe_max = min(J[i] / A[i] * (V[i] - dq_last[i]), A[i])
        safe_min = max(J[i] / A[i] * (-V[i] - dq_last[i]), -A[i])
        acc = min(max(acc, safe_min), safe_max)
        out[i] = dq_last[i] + acc * dt
    return out


@nb.njit(**_JIT)
def limit_rate_step(dq_cmd, dq_last, ddq_last, J, A, V, dt):
    """`limit_rate`, then the limiter's state (last command and acceleration) updated in place;
    returns the new command (a new array)."""
    out = limit_rate(dq_cmd, dq_last, ddq_last, J, A, V, dt)
    for i in range(out.shape[0]):
        ddq_last[i] = (out[i] - dq_last[i]) / dt
        dq_last[i] = out[i]
    return out


@nb.njit(**_JIT)
def analytic_wrench(h, T_phi):
    out = np.empty(6)
    out[:3] = h[:3]
    out[3:] = matTvec(T_phi, h[3:])
    return out


@nb.njit(**_JIT)
def admittance_step(a0, a1, a2, b0, b1, b2, dx, ddx, u):
    """Exact ZOH step of eq. (13) per axis, in place on (dx, ddx)."""
    for i in range(dx.shape[0]):
        x_new = a0[i] * dx[i] + a1[i] * ddx[i] + a2[i] * u[i]
        ddx[i] = b0[i] * dx[i] + b1[i] * ddx[i] + b2[i] * u[i]
        dx[i] = x_new


@nb.njit(**_JIT)
def insertion_act(use_admittance, h_dz, T_phi, a0, a1, a2, b0, b1, b2, adm_dx, adm_ddx, x_d,
                  dx_d, x, J, R_h, R0, Lambda, lam2, out_x_r):
    """Steps 4-5: admittance (eqs. 13-14, state in place), x_r, and eq. (15); returns dq."""
    dx_r = dx_d.copy()
    if use_admittance:
        u = -analytic_wrench(h_dz, T_phi)
        admittance_step(a0, a1, a2, b0, b1, b2, adm_dx, adm_ddx, u)
        for i in range(6):
            out_x_r[i] = x_d[i] - adm_dx[i]
            dx_r[i] = dx_d[i] - adm_ddx[i]
    else:
        out_x_r[:] = x_d
    JA = analytic_jacobian(J, R_h, R0, T_phi)
    return dls_apply(JA, dx_r + Lambda * (out_x_r - x), lam2)


@nb.njit(**_JIT)
def insertion_safety(h, x, f_max, mu_max, lateral_max, z_bottom, z_top, tilt_max):
    """The insertion's reflex checks on one period: 0 = fine, 1 = force, 2 = moment,
    3 = workspace (lateral or axial), 4 = tilt; with the offending value."""
    f = math.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
    if f > f_max:
        return 1, f
    mu = math.sqrt(h[3] * h[3] + h[4] * h[4] + h[5] * h[5])
    if mu > mu_max:
        return 2, mu
    lat = math.sqrt(x[0] * x[0] + x[1] * x[1])
    if lat > lateral_max or not (z_bottom <= x[2] <= z_top):
        return 3, lat
    tilt = math.sqrt(x[3] * x[3] + x[4] * x[4] + x[5] * x[5])
    if tilt > tilt_max:
        return 4, tilt
    return 0, 0.0



@nb.njit(**_JIT)
def insertion_act_limited(use_admittance, h_dz, T_phi, a0, a1, a2, b0, b1, b2, adm_dx, adm_ddx,
                          x_d, dx_d, x, J, R_h, R0, Lambda, lam2, out_x_r,
                          check_safety, stop_anyway, h_hat, f_max, mu_max, lateral_max, z_bottom,
                          z_top, tilt_max, dq_last, ddq_last, J_lim, A_lim, V_lim, dt):
    """Steps 4-6 of the insertion period in one call: `insertion_act` (eqs. 13-15), the reflex
    checks (`insertion_safety`, when ``check_safety``), then the rate limiter towards that
    command, or towards zero when stopping (a reflex now, ``stop_anyway``, or stopped before:
    ``check_safety`` False).  Returns (command, reflex code, reflex value)."""
    dq = insertion_act(use_admittance, h_dz, T_phi, a0, a1, a2, b0, b1, b2, adm_dx, adm_ddx, x_d,
                       dx_d, x, J, R_h, R0, Lambda, lam2, out_x_r)
    code, value = 0, 0.0
    if check_safety:
        code, value = insertion_safety(h_hat, x, f_max, mu_max, lateral_max, z_bottom, z_top,
                                       tilt_max)
    if code != 0 or stop_anyway or not check_safety:
        for i in range(dq.shape[0]):
            dq[i] = 0.0
    return limit_rate_step(dq, dq_last, ddq_last, J_lim, A_lim, V_lim, dt), code, value
