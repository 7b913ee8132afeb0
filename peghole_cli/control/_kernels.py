"""The controllers' equations, each once, as numba kernels (the one implementation).

Every equation of the paper that the 1 kHz controllers run (§III-C eqs. (6)-(8), §III-D eqs.
(9)-(15), the §IV signal conditioning) and every control primitive they need (damped
pseudo-inverses, the rate limiter, the quintic, Gaz friction) is one function here, with the
equation in its docstring.  `_period` composes them into the compiled control periods; the numpy
API of `clik`, `observer`, `filters`, `admittance`, `trajectory`, `limits` and `model` are thin
wrappers over them, so what a test or a plot computes is what the robot ran.

No allocation-heavy numpy calls: small dense products are written as loops, because numba's
``@`` calls BLAS, whose per-call dispatch costs several microseconds when the caches are cold (a
dozen such calls a period add up), and these matrices are at most 7x7.  All kernels use strict
IEEE arithmetic (no fastmath), so a recording replays bit-exactly on the same platform.

Typing: ``jit`` is ``numba.njit(cache=True, nogil=True)`` applied once, which numba's stubs type;
the kernels themselves are untyped (numba infers the types from the call).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

jit = nb.njit(cache=True, nogil=True)
"""The decorator of every control kernel (compiled once per process, cached on disk)."""


# --------------------------------------------------------------------------- small linear algebra


@jit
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


@jit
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


@jit
def matvec(A, v):
    """``A v``."""
    out = np.empty(A.shape[0])
    for i in range(A.shape[0]):
        acc = 0.0
        for k in range(A.shape[1]):
            acc += A[i, k] * v[k]
        out[i] = acc
    return out


@jit
def matTvec(A, v):
    """``A^T v``."""
    out = np.empty(A.shape[1])
    for i in range(A.shape[1]):
        acc = 0.0
        for k in range(A.shape[0]):
            acc += A[k, i] * v[k]
        out[i] = acc
    return out


@jit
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


@jit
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


@jit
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


@jit
def dls_apply(A, v, lam2):
    """``A^T (A A^T + lam2 I)^-1 v``: the damped right pseudo-inverse ``A^+ v``."""
    return matTvec(A, chol_solve(cholesky(gram_damped(A, lam2)), v))


@jit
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


@jit
def damped_pinv_row(a, damping, threshold):
    """Right pseudo-inverse of a 1 x n matrix (the row a): ``a^T / (|a|^2 + lambda^2)``, with
    Nakamura's variable damping ``lambda^2 = (1 - (|a|/threshold)^2) damping^2`` below
    ``threshold`` (exact above it)."""
    aa = 0.0
    for i in range(a.shape[0]):
        aa += a[i] * a[i]
    s_min = math.sqrt(aa)
    lam2 = damping * damping
    lam2 = 0.0 if s_min >= threshold else (1.0 - (s_min / threshold) ** 2) * lam2
    return a / (aa + lam2)


@jit
def damped_pinv_wide(A, damping, threshold):
    """``A^T (A A^T + lambda^2 I)^-1`` of a wide m x n matrix (m > 1), with the variable damping
    of `damped_pinv_row` on its smallest singular value."""
    m = A.shape[0]
    G = gram_damped(A, 0.0)
    w, _ = sym_eig(G)
    s_min = math.sqrt(max(w.min(), 0.0))
    lam2 = damping * damping
    lam2 = 0.0 if s_min >= threshold else (1.0 - (s_min / threshold) ** 2) * lam2
    for i in range(m):
        G[i, i] += lam2
    L = cholesky(G)
    out = np.empty((A.shape[1], m))
    e = np.zeros(m)
    for j in range(m):  # A^T (G + lam2 I)^-1, column by column
        e[:] = 0.0
        e[j] = 1.0
        col = chol_solve(L, e)
        for i in range(A.shape[1]):
            acc = 0.0
            for k in range(m):
                acc += A[k, i] * col[k]
            out[i, j] = acc
    return out


@jit
def null_projector(A, rcond):
    """``I - A^+ A`` with ``A^+`` the pseudo-inverse at ``rcond`` (singular values below rcond x
    the largest are dropped, as numpy's pinv), from the eigen-decomposition of ``A A^T``."""
    m, n = A.shape
    G = gram_damped(A, 0.0)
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


# --------------------------------------------------------------------------- the robot's model


@jit
def gaz_friction(dq, phi1, phi2, phi3, out):
    """Gaz et al. 2019 sigmoid joint friction, into ``out``:

        tau_f(dq) = phi1 / (1 + exp(-phi2 (dq + phi3))) - phi1 / (1 + exp(-phi2 phi3)),

    the torque a joint needs to overcome friction (the F term of eq. (3)); zero at rest by
    construction.  The one implementation: the controller's model, the MuJoCo plant and the
    pybullet plant all call it."""
    for i in range(dq.shape[0]):
        out[i] = phi1[i] / (1.0 + math.exp(-phi2[i] * (dq[i] + phi3[i]))) \
            - phi1[i] / (1.0 + math.exp(-phi2[i] * phi3[i]))


@jit
def gaz_friction_slope(dq, phi1, phi2, phi3, out):
    """``d tau_f / d dq = phi1 phi2 s (1 - s)``, ``s = 1 / (1 + exp(-phi2 (dq + phi3)))``: the
    derivative of `gaz_friction` (for an implicit integration of the plant), into ``out``."""
    for i in range(dq.shape[0]):
        s = 1.0 / (1.0 + math.exp(-phi2[i] * (dq[i] + phi3[i])))
        out[i] = phi1[i] * phi2[i] * s * (1.0 - s)


# -------------------------------------------------------------------- approach, eqs. (6)-(8)


@jit
def alignment_error(a_h, a_p):
    """Eq. (6): ``sigma1 = (a_h - a_p)^T (a_h - a_p)``."""
    s1 = 0.0
    for i in range(3):
        e = a_h[i] - a_p[i]
        s1 += e * e
    return s1


@jit
def alignment_jacobian(a_h, a_p, J_O):
    """Eq. (7): ``J1 = 2 (a_h - a_p)^T S(a_p) J_O(q)`` (the row, (n,)), ``d sigma1/dt = J1 dq``;
    evaluated as ``2 (e x a_p)^T J_O`` with ``e = a_h - a_p`` (``e^T S(a) w = (e x a) . w``)."""
    e0, e1, e2 = a_h[0] - a_p[0], a_h[1] - a_p[1], a_h[2] - a_p[2]
    w0, w1, w2 = (2.0 * (e1 * a_p[2] - e2 * a_p[1]), 2.0 * (e2 * a_p[0] - e0 * a_p[2]),
                  2.0 * (e0 * a_p[1] - e1 * a_p[0]))
    n = J_O.shape[1]
    J1 = np.empty(n)
    for j in range(n):
        J1[j] = w0 * J_O[0, j] + w1 * J_O[1, j] + w2 * J_O[2, j]
    return J1


@jit
def task_priority_velocity(sigma1, J1, J_P, p_d, dp_d, p_p, k, Kp, align_damping, pos_damping,
                           pos_threshold):
    """Eq. (8), Null-Space Behavioral control:

        dq = J1^+ (-k sigma1) + (I - J1^+ J1) J2^+ (dp_d + K (p_d - p_p)),

    with ``J1`` the row of eq. (7), ``J2 = J_P`` the positional Jacobian (3, n), ``K`` the
    diagonal ``Kp``; both pseudo-inverses with variable damping (exact away from singularities)."""
    n = J1.shape[0]
    J1p = damped_pinv_row(J1, align_damping, align_damping)
    J2p = damped_pinv_wide(J_P, pos_damping, pos_threshold)
    e = np.empty(3)
    for i in range(3):
        e[i] = dp_d[i] + Kp[i] * (p_d[i] - p_p[i])
    v2 = matvec(J2p, e)
    j1v2 = 0.0
    for i in range(n):
        j1v2 += J1[i] * v2[i]
    out = np.empty(n)
    for i in range(n):  # J1^+ (-k sigma1) + (I - J1^+ J1) v2
        out[i] = J1p[i] * (-k * sigma1) + v2[i] - J1p[i] * j1v2
    return out


@jit
def finger_task_velocity(y_p, a_p, x_h, q7, axis_sign, q_lo, q_hi, prefer, J1, J, k3,
                         align_damping):
    """Tertiary task (beyond the paper): turn the gripper about the peg axis until its finger
    direction y_p is perpendicular to the hole frame's x axis x_h, in the null space of both tasks
    of eq. (8):

        sigma3 = angle about a_p from d to y_p,  d = +-(a_p x x_h) / |a_p x x_h|,
        dq = (I - J12^+ J12) (J3 N12)^+ (-k3 sigma3),  J12 = [J1; J_P],  J3 = a_p^T J_O.

    Of the two directions +-d (half a turn apart, equivalent for a symmetric gripper) it takes the
    one whose end keeps the last joint (turning by ``-axis_sign * angle``) inside [q_lo, q_hi],
    then the one chosen before (``prefer``), then the smaller turn.  Returns (dq (n,), sigma3,
    the chosen sign; 0 when a_p is parallel to x_h)."""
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
    out = matvec(N12, JNp)
    for i in range(n):
        out[i] *= -k3 * sigma3
    return out, sigma3, best_sign


# --------------------------------------------------------------------- reference trajectories


@jit
def quintic_eval(start, goal, T, t, out_x, out_v, out_a):
    """Rest-to-rest quintic ``x(t) = x0 + (x1 - x0) s(t/T)``, ``s(u) = 10u^3 - 15u^4 + 6u^5``
    (zero velocity and acceleration at both ends; held outside [0, T]): position, velocity and
    acceleration into out_x, out_v, out_a (§III-D's x_d(t), eq. (8)'s p_pd(t))."""
    u = t / T
    if u <= 0.0:
        s, ds, dds = 0.0, 0.0, 0.0
    elif u >= 1.0:
        s, ds, dds = 1.0, 0.0, 0.0
    else:
        u2 = u * u
        u3 = u2 * u
        s = u3 * (10.0 - 15.0 * u + 6.0 * u2)
        ds = 30.0 * u2 * (1.0 - 2.0 * u + u2)
        dds = 60.0 * u * (1.0 - 3.0 * u + 2.0 * u2)
    for i in range(start.shape[0]):
        d = goal[i] - start[i]
        out_x[i] = start[i] + s * d
        out_v[i] = (ds / T) * d
        out_a[i] = (dds / (T * T)) * d


@jit
def pause_scale(h, lo, hi):
    """The reference's progress scale while a contact force is high (beyond the paper): 1 below
    ``lo``, 0 above ``hi``, linear between, on the force |h[:3]|; 1 when off (hi <= lo)."""
    if not hi > lo:
        return 1.0
    f = math.sqrt(h[0] * h[0] + h[1] * h[1] + h[2] * h[2])
    return min(1.0, max(0.0, (hi - f) / (hi - lo)))


@jit
def distance(a, b):
    """``|a - b|`` of two 3-vectors."""
    acc = 0.0
    for i in range(3):
        acc += (a[i] - b[i]) ** 2
    return math.sqrt(acc)


@jit
def path_step(start, goal, T, zones, n_zones, ramp_s, state, last_x, last_v, has_last, dt,
              coordinate, scale, out_x, out_v):
    """A quintic whose progress slows down inside zones: ``dtau/dt = rate``, with ``rate`` ramped
    (at most ``dt / ramp_s`` per step, so the reference velocity never steps) towards

        scale * min(1, min over zones (lo, hi, v_cap) holding ``coordinate`` of v_cap / |dx/dtau|),

    then ``x = quintic(tau)``, ``v = dx/dtau * rate``.  ``state = [tau, rate]`` (in place),
    last_x/last_v the previous reference (valid when has_last); returns has_last (True)."""
    acc = np.empty(last_x.shape[0])
    if not has_last:
        quintic_eval(start, goal, T, state[0], last_x, last_v, acc)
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
    quintic_eval(start, goal, T, state[0], last_x, last_v, acc)
    for i in range(out_x.shape[0]):
        out_x[i] = last_x[i]
        out_v[i] = last_v[i] * state[1]
    return True


# ------------------------------------------------------------------- insertion, eqs. (9)-(15)


@jit
def generalized_momentum(M, dq):
    """Eq. (9): ``nu = M(q) dq``."""
    return matvec(M, dq)


@jit
def observer_step(K_o, M, Ctdq, g, dq, tau, nu0, integral, tau_e_hat, dt):
    """Eq. (10) in discrete time, one period (rectangle rule on the integral):

        I += dt (tau + C^T dq - g + tau_e_hat_prev),   tau_e_hat = K_o (M dq - nu(t0) - I),

    the momentum balance ``d nu/dt = tau + tau_e + C^T dq - g`` (the sign before the integral is
    ``-``, see `observer`), given the vector ``C^T dq``.  Updates ``integral`` in place and returns
    the new tau_e_hat; for ``K_o dt << 1`` this is eq. (11) sampled."""
    n = dq.shape[0]
    out = np.empty(n)
    for i in range(n):
        Mdq = 0.0
        for j in range(n):
            Mdq += M[i, j] * dq[j]
        integral[i] += dt * (tau[i] + Ctdq[i] - g[i] + tau_e_hat[i])
        out[i] = K_o[i] * (Mdq - nu0[i] - integral[i])
    return out


@jit
def wrench_estimate(J, tau_e_hat, lam2):
    """Eq. (12): ``h_hat = J^{+T}(q) tau_e_hat = (J J^T + lam2 I)^-1 J tau_e_hat`` (damped)."""
    return chol_solve(cholesky(gram_damped(J, lam2)), matvec(J, tau_e_hat))


@jit
def lowpass_step(alpha, x, y):
    """§IV's digital low-pass filter, first order, per component, in place:
    ``y += alpha (x - y)`` with ``alpha = 1 - exp(-2 pi f_c dt)`` (`filters.lowpass_alpha`).
    The state starts at zero when the insertion starts (the pipeline's behaviour)."""
    for i in range(y.shape[0]):
        y[i] += alpha * (x[i] - y[i])


@jit
def dead_zone6(h, f_thr, m_thr):
    """§IV's dead zone with the threshold subtracted (continuous), on a wrench [f; mu]:
    ``sign(h_i) max(|h_i| - thr_i, 0)``, thr = f_thr for forces, m_thr for moments."""
    out = np.empty(6)
    for i in range(6):
        thr = f_thr if i < 3 else m_thr
        a = abs(h[i]) - thr
        out[i] = 0.0 if a <= 0.0 else (a if h[i] > 0.0 else -a)
    return out


@jit
def euler_xyz(R):
    """phi = (roll, pitch, yaw) with ``R = Rz(yaw) Ry(pitch) Rx(roll)`` (XYZ about fixed axes)."""
    p = -R[2, 0]
    p = min(1.0, max(-1.0, p))
    return np.array([np.arctan2(R[2, 1], R[2, 2]), np.arcsin(p), np.arctan2(R[1, 0], R[0, 0])])


@jit
def euler_rate_matrix(phi):
    """T(phi) of eq. (14): ``w = T(phi) dphi/dt`` for the XYZ angles of `euler_xyz`."""
    cp, sp = np.cos(phi[1]), np.sin(phi[1])
    cy, sy = np.cos(phi[2]), np.sin(phi[2])
    T = np.zeros((3, 3))
    T[0, 0], T[0, 1] = cy * cp, -sy
    T[1, 0], T[1, 1] = sy * cp, cy
    T[2, 0], T[2, 2] = -sp, 1.0
    return T


@jit
def task_pose(R_h, o_h, R0, T_tip):
    """The task-space pose of §III-D: ``x = [R_h^T (p - o_h); euler_xyz(R0^T R_p)]``."""
    x = np.empty(6)
    d = T_tip[:3, 3] - o_h
    x[:3] = matTvec(R_h, d)
    x[3:] = euler_xyz(matTmul(R0, T_tip[:3, :3]))
    return x


@jit
def task_wrench(R_h, R0, h):
    """A base-frame wrench in the axes of x: ``[R_h^T f; R0^T mu]``."""
    out = np.empty(6)
    out[:3] = matTvec(R_h, h[:3])
    out[3:] = matTvec(R0, h[3:])
    return out


@jit
def analytic_jacobian(J, R_h, R0, T_phi):
    """``J_A = diag(R_h^T, T(phi)^-1 R0^T) J`` (eq. (15)'s ``T_A J``): dq -> dx = [dp; dphi]."""
    JA = np.empty((6, J.shape[1]))
    JA[:3] = matTmul(R_h, J[:3])
    # T(phi)^-1 in closed form (from T's own entries; cos(pitch) > 0 away from the singularity).
    cp = np.sqrt(T_phi[0, 0] ** 2 + T_phi[1, 0] ** 2)
    Ti = np.zeros((3, 3))
    Ti[0, 0], Ti[0, 1] = T_phi[1, 1] / cp, -T_phi[0, 1] / cp
    Ti[1, 0], Ti[1, 1] = T_phi[0, 1], T_phi[1, 1]
    Ti[2, 0], Ti[2, 1], Ti[2, 2] = (-T_phi[2, 0] * T_phi[1, 1] / cp,
                                    T_phi[2, 0] * T_phi[0, 1] / cp, 1.0)
    JA[3:] = matmul(Ti, matTmul(R0, J[3:]))
    return JA


@jit
def analytic_wrench(h, T_phi):
    """Eq. (14) on a wrench: ``T_A^T(phi) h = [f; T(phi)^T mu]``."""
    out = np.empty(6)
    out[:3] = h[:3]
    out[3:] = matTvec(T_phi, h[3:])
    return out


@jit
def admittance_step(a, b, dx, ddx, u):
    """Eq. (13) ``M_p dd(Dx) + D_p d(Dx) + K_p Dx = u``, one period, exact zero-order hold per
    axis, in place on (dx, ddx):  ``[Dx; dDx]+ = [[a0, a1, a2], [b0, b1, b2]] [Dx; dDx; u]``
    with the rows of ``expm(A dt)`` (`admittance.zoh_coefficients`); ``a``, ``b`` are (3, 6)."""
    for i in range(dx.shape[0]):
        x_new = a[0, i] * dx[i] + a[1, i] * ddx[i] + a[2, i] * u[i]
        ddx[i] = b[0, i] * dx[i] + b[1, i] * ddx[i] + b[2, i] * u[i]
        dx[i] = x_new


@jit
def inversion_velocity(J_A, dx_r, x_r, x, Lambda, lam2):
    """Eq. (15): ``dq = [T_A J]^+ (dx_r + Lambda (x_r - x))`` (damped least squares)."""
    return dls_apply(J_A, dx_r + Lambda * (x_r - x), lam2)


@jit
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


# --------------------------------------------------------------------------- rate limiter


@jit
def limit_rate(dq_cmd, dq_last, ddq_last, J, A, V, dt):
    """``franka::limitRate`` for joint velocities: the jerk is clamped to +-J, then the
    acceleration to the velocity-dependent safe bounds ``min(J/A (V - v), A)`` and
    ``max(J/A (-V - v), -A)``, so the velocity approaches +-V without an acceleration step."""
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


@jit
def limit_rate_step(dq_cmd, dq_last, ddq_last, J, A, V, dt):
    """`limit_rate`, then the limiter's state (last command and acceleration) updated in place;
    returns the new command (a new array)."""
    out = limit_rate(dq_cmd, dq_last, ddq_last, J, A, V, dt)
    for i in range(out.shape[0]):
        ddq_last[i] = (out[i] - dq_last[i]) / dt
        dq_last[i] = out[i]
    return out


@jit
def limiter_resync(dq_d, dt, dt_nominal, dq_prev, dq_last, ddq_last):
    """Bring the rate limiter's state back to what the ROBOT last executed (libfranka's
    ``limitRate`` works from the state's ``dq_d``/``ddq_d`` for the same reason).  A late
    callback (``dt`` longer than one period) means the robot repeated ``dq_last`` for the missed
    periods: its last acceleration is zero.  A lost command shows as ``dq_d`` equal to the
    command before the last (``dq_prev``) and not the last: the robot repeated that one, at zero
    acceleration.  Otherwise (``dq_d`` is the last command, or something else shaped it, e.g.
    libfranka's own filter) the state is left as it is.  Returns 0 (in sync), 1 (late), 2
    (lost); the limiter state is updated in place."""
    n = dq_d.shape[0]
    same_last = True
    same_prev = True
    for i in range(n):
        if dq_d[i] != dq_last[i]:
            same_last = False
        if dq_d[i] != dq_prev[i]:
            same_prev = False
    if same_last:
        if dt > 1.5 * dt_nominal:
            for i in range(n):
                ddq_last[i] = 0.0
            return 1
        return 0
    if same_prev:
        for i in range(n):
            dq_last[i] = dq_d[i]
            ddq_last[i] = 0.0
        return 2
    return 0


@jit
def tare_add(stats, z, tau):
    """One free-space sample of the observer's estimate ``tau`` (7,) at the height ``z`` along
    the hole axis, into the running sums ``stats = [n, sum z, sum z^2, sum tau (7), sum z tau
    (7)]`` of the tare's least-squares line (`tare_bias`)."""
    n = tau.shape[0]
    stats[0] += 1.0
    stats[1] += z
    stats[2] += z * z
    for i in range(n):
        stats[3 + i] += tau[i]
        stats[3 + n + i] += z * tau[i]


@jit
def tare_bias(stats, z, prior_var, out):
    """The tare: the observer's free-space estimate (the model error: gravity and load error,
    a torque-sensor bias) as a straight line in the height ``z`` along the hole axis, fitted by
    least squares to the samples of `tare_add` and evaluated at ``z``, into ``out``:

        b(z) = mean(tau) + s (z - mean(z)),   s = cov(z, tau) / (var(z) + prior_var),

    the slope shrunk towards 0 by ``prior_var`` [m^2] (a short span of heights gives no slope
    to extrapolate).  Zero without samples."""
    n = out.shape[0]
    cnt = stats[0]
    if cnt <= 0.0:
        for i in range(n):
            out[i] = 0.0
        return
    mz = stats[1] / cnt
    var = max(stats[2] / cnt - mz * mz, 0.0)
    for i in range(n):
        mb = stats[3 + i] / cnt
        cov = stats[3 + n + i] / cnt - mz * mb
        out[i] = mb + cov / (var + prior_var) * (z - mz)
