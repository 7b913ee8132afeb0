"""numba kernels of the subset DIC engine: reference precompute, IC-GN, integer search, chains.

Parameter vector ``p`` (length 12, the affine case uses the first six slots of each half only
through `_idx`): ``[u, ux, uy, uxx, uxy, uyy, v, vx, vy, vxx, vxy, vyy]``; the warp of a
subset point at local offset (xi, eta) around the reference centre (x0, y0) is

    x' = x0 + xi  + u + ux xi + uy eta + uxx xi^2 / 2 + uxy xi eta + uyy eta^2 / 2
    y' = y0 + eta + v + vx xi + vy eta + vxx xi^2 / 2 + vxy xi eta + vyy eta^2 / 2

The inverse-compositional Gauss-Newton update (Baker & Matthews 2004; Pan et al. 2013 for
ZNSSD) minimises  sum_i ( f^(W(xi_i; dp)) - (df/dg) g^(W(xi_i; p)) )^2  where ^ means
"minus the subset mean" and df, dg are the subsets' norms; the Hessian only involves the
reference subset and is computed and factorised once per point.  The warp is updated by
W(p) <- W(p) o W(dp)^-1, with the 3x3 affine matrix or the 6x6 lifted quadratic matrix
(Gao et al. 2015).
"""

from __future__ import annotations

import math

import numba as nb
import numpy as np

from peghole_cli.dic.bspline import interp, interp_grad

# reason codes (see correlate.Reason)
OK = 0
OUTSIDE = 1
LOW_TEXTURE = 2
MASKED = 3
NOT_CONVERGED = 4
LOW_ZNCC = 5
NO_INITIAL = 6

MAX_DRIFT_PX = 3.0

# Strict IEEE arithmetic, on purpose. With LLVM's fast-math flags (reassociation, FMA
# contraction) the result of a kernel depended on how it was compiled -- a cold JIT compile,
# which inlines its callees, and a load from numba's cache gave different last bits -- so the
# same images reconstructed differently in a fresh checkout and replay could not be bit-exact.
FAST = False
_jit = nb.njit(cache=True, fastmath=FAST, nogil=True)


@_jit
def _cholesky(H, L, n):
    """Cholesky factor of the n x n leading block of H into L; False if not positive."""
    for j in range(n):
        s = H[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if s <= 1e-12 * max(H[j, j], 1e-300):
            return False
        L[j, j] = math.sqrt(s)
        for i in range(j + 1, n):
            t = H[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / L[j, j]
    return True


@_jit
def _chol_solve(L, b, x, n):
    for i in range(n):
        s = b[i]
        for k in range(i):
            s -= L[i, k] * x[k]
        x[i] = s / L[i, i]
    for i in range(n - 1, -1, -1):
        s = x[i]
        for k in range(i + 1, n):
            s -= L[k, i] * x[k]
        x[i] = s / L[i, i]


@_jit
def _expand(q, p, quad):
    """Compact solver vector q (6 or 12) -> full parameter vector p (12)."""
    if quad:
        for k in range(12):
            p[k] = q[k]
    else:
        p[0] = q[0]
        p[1] = q[1]
        p[2] = q[2]
        p[3] = 0.0
        p[4] = 0.0
        p[5] = 0.0
        p[6] = q[3]
        p[7] = q[4]
        p[8] = q[5]
        p[9] = 0.0
        p[10] = 0.0
        p[11] = 0.0


# monomials of the shape-function Jacobian: (power of xi, power of eta, coefficient)
_MONO_P = np.array([0, 1, 0, 2, 1, 0], np.int64)
_MONO_Q = np.array([0, 0, 1, 0, 1, 2], np.int64)
_MONO_C = np.array([1.0, 1.0, 1.0, 0.5, 1.0, 0.5])


@_jit
def _moments(fh, fxb, fyb, M, quad, Jsum, Jf, H):
    """Hessian, sum J and sum J f^ from image moments.  Every Hessian entry is a gradient
    product (gx gx, gx gy, gy gy) summed with a monomial xi^p eta^q (p + q <= 4), so one
    pass accumulates 3 x 15 moments instead of n_par^2 / 2 products per pixel."""
    side = 2 * M + 1
    nm = 6 if quad else 3
    deg = 4 if quad else 2
    mom = np.zeros((3, 5, 5))  # [product, p, q]
    gmo = np.zeros((2, 3, 3))  # sum g_c xi^p eta^q, p + q <= 2
    fmo = np.zeros((2, 3, 3))  # sum f^ g_c xi^p eta^q
    r = np.zeros((3, 5))
    rg = np.zeros((2, 3))
    rf = np.zeros((2, 3))
    k = 0
    for j in range(side):
        eta = float(j - M)
        r[:, :] = 0.0
        rg[:, :] = 0.0
        rf[:, :] = 0.0
        for i in range(side):
            xi = float(i - M)
            gx = fxb[k]
            gy = fyb[k]
            f = fh[k]
            a = gx * gx
            b = gx * gy
            c = gy * gy
            w = 1.0
            for pp in range(deg + 1):
                r[0, pp] += a * w
                r[1, pp] += b * w
                r[2, pp] += c * w
                if pp <= 2:
                    rg[0, pp] += gx * w
                    rg[1, pp] += gy * w
                    rf[0, pp] += f * gx * w
                    rf[1, pp] += f * gy * w
                w *= xi
            k += 1
        e = 1.0
        for q in range(deg + 1):
            for pp in range(deg + 1 - q):
                for cc in range(3):
                    mom[cc, pp, q] += r[cc, pp] * e
            if q <= 2:
                for pp in range(3 - q):
                    for g in range(2):
                        gmo[g, pp, q] += rg[g, pp] * e
                        fmo[g, pp, q] += rf[g, pp] * e
            e *= eta
    for ga in range(2):
        for a in range(nm):
            ia = ga * nm + a
            Jsum[ia] = _MONO_C[a] * gmo[ga, _MONO_P[a], _MONO_Q[a]]
            Jf[ia] = _MONO_C[a] * fmo[ga, _MONO_P[a], _MONO_Q[a]]
            for gb in range(2):
                for b in range(nm):
                    H[ia, gb * nm + b] = (
                        _MONO_C[a] * _MONO_C[b]
                        * mom[ga + gb, _MONO_P[a] + _MONO_P[b], _MONO_Q[a] + _MONO_Q[b]]
                    )  # fmt: skip


@_jit
def _affine_moments(fh, fxb, fyb, M, Jsum, Jf, H):
    """Affine Hessian, sum J and sum J f^ from moments: every entry is a gradient product
    (gx gx, gx gy, gy gy) summed with a weight in {1, xi, eta, xi^2, xi eta, eta^2}."""
    side = 2 * M + 1
    # m[c, w]: c = gxx, gxy, gyy ; w = 1, xi, eta, xi2, xieta, eta2
    m = np.zeros((3, 6))
    sj = np.zeros((2, 3))  # gx / gy  x  {1, xi, eta}
    sf = np.zeros((2, 3))
    k = 0
    for j in range(side):
        eta = float(j - M)
        r = np.zeros(9)
        rs = np.zeros(4)
        rf = np.zeros(4)
        for i in range(side):
            xi = float(i - M)
            gx = fxb[k]
            gy = fyb[k]
            f = fh[k]
            a = gx * gx
            b = gx * gy
            c = gy * gy
            r[0] += a
            r[1] += a * xi
            r[2] += a * xi * xi
            r[3] += b
            r[4] += b * xi
            r[5] += b * xi * xi
            r[6] += c
            r[7] += c * xi
            r[8] += c * xi * xi
            rs[0] += gx
            rs[1] += gx * xi
            rs[2] += gy
            rs[3] += gy * xi
            rf[0] += f * gx
            rf[1] += f * gx * xi
            rf[2] += f * gy
            rf[3] += f * gy * xi
            k += 1
        for cc in range(3):
            s0 = r[3 * cc]
            s1 = r[3 * cc + 1]
            s2 = r[3 * cc + 2]
            m[cc, 0] += s0
            m[cc, 1] += s1
            m[cc, 2] += s0 * eta
            m[cc, 3] += s2
            m[cc, 4] += s1 * eta
            m[cc, 5] += s0 * eta * eta
        for g in range(2):
            sj[g, 0] += rs[2 * g]
            sj[g, 1] += rs[2 * g + 1]
            sj[g, 2] += rs[2 * g] * eta
            sf[g, 0] += rf[2 * g]
            sf[g, 1] += rf[2 * g + 1]
            sf[g, 2] += rf[2 * g] * eta
    for g in range(2):
        for w in range(3):
            Jsum[3 * g + w] = sj[g, w]
            Jf[3 * g + w] = sf[g, w]
    # weight index of the product of monomials (1, xi, eta)_a x (1, xi, eta)_b
    widx = ((0, 1, 2), (1, 3, 4), (2, 4, 5))
    for ga in range(2):
        for gb in range(2):
            cc = ga + gb  # 0: gx gx, 1: gx gy, 2: gy gy
            for wa in range(3):
                for wb in range(3):
                    H[3 * ga + wa, 3 * gb + wb] = m[cc, widx[wa][wb]]


@_jit
def prepare_reference(
    fimg, fgx, fgy, fcoef, x0, y0, M, quad, min_std, fh, fxb, fyb, Jsum, Jf, H, L, J
):
    """Reference subset around (x0, y0): zero-mean values, gradients, Hessian and its
    Cholesky factor.  Integer centres read the pixels, others the interpolant.
    Returns (ok, norm of the zero-mean subset)."""
    n_par = 12 if quad else 6
    side = 2 * M + 1
    npx = side * side
    ix = int(math.floor(x0))
    iy = int(math.floor(y0))
    s = 0.0
    k = 0
    if ix == x0 and iy == y0:
        for j in range(side):
            for i in range(side):
                v = fimg[iy - M + j, ix - M + i]
                fh[k] = v
                fxb[k] = fgx[iy - M + j, ix - M + i]
                fyb[k] = fgy[iy - M + j, ix - M + i]
                s += v
                k += 1
    else:
        for j in range(side):
            for i in range(side):
                v, gx, gy = interp_grad(fcoef, x0 + (i - M), y0 + (j - M))
                fh[k] = v
                fxb[k] = gx
                fyb[k] = gy
                s += v
                k += 1
    fm = s / npx
    ss = 0.0
    for k in range(npx):
        fh[k] -= fm
        ss += fh[k] * fh[k]
    if ss < npx * min_std * min_std:
        return False, 0.0
    if not quad:
        _affine_moments(fh, fxb, fyb, M, Jsum, Jf, H)
    else:
        _moments(fh, fxb, fyb, M, quad, Jsum, Jf, H)
    if not _cholesky(H, L, n_par):
        return False, 0.0
    return True, math.sqrt(ss)


@_jit
def _warp_point(p, x0, y0, xi, eta):
    x = x0 + xi + p[0] + p[1] * xi + p[2] * eta
    y = y0 + eta + p[6] + p[7] * xi + p[8] * eta
    if p[3] != 0.0 or p[4] != 0.0 or p[5] != 0.0 or p[9] != 0.0 or p[10] != 0.0 or p[11] != 0:
        x += 0.5 * p[3] * xi * xi + p[4] * xi * eta + 0.5 * p[5] * eta * eta
        y += 0.5 * p[9] * xi * xi + p[10] * xi * eta + 0.5 * p[11] * eta * eta
    return x, y


@_jit
def _inside(p, x0, y0, M, quad, W, H):
    """Whether the warped subset stays where the interpolant is defined (corners, and for
    the quadratic warp also the edge midpoints)."""
    m = float(M)
    # the pixel footprints reach half a pixel past the outer centres; the mirror-padded
    # coefficients define the interpolant there
    lim_x = W - 0.5
    lim_y = H - 0.5
    n = 3 if quad else 2
    for a in range(n):
        for b in range(n):
            xi = -m + a * (2.0 * m / (n - 1))
            eta = -m + b * (2.0 * m / (n - 1))
            x, y = _warp_point(p, x0, y0, xi, eta)
            if not (x >= -0.5 and x <= lim_x and y >= -0.5 and y <= lim_y):
                return False
    return True


@_jit
def _lift(p, A):
    """6x6 matrix of the quadratic warp acting on (xi^2, xi eta, eta^2, xi, eta, 1)."""
    a1 = 0.5 * p[3]
    a2 = p[4]
    a3 = 0.5 * p[5]
    a4 = 1.0 + p[1]
    a5 = p[2]
    a6 = p[0]
    b1 = 0.5 * p[9]
    b2 = p[10]
    b3 = 0.5 * p[11]
    b4 = p[7]
    b5 = 1.0 + p[8]
    b6 = p[6]
    # x'^2, x'y', y'^2 truncated to second order in (xi, eta)
    A[0, 0] = a4 * a4 + 2 * a1 * a6
    A[0, 1] = 2 * a4 * a5 + 2 * a2 * a6
    A[0, 2] = a5 * a5 + 2 * a3 * a6
    A[0, 3] = 2 * a4 * a6
    A[0, 4] = 2 * a5 * a6
    A[0, 5] = a6 * a6
    A[1, 0] = a4 * b4 + a1 * b6 + b1 * a6
    A[1, 1] = a4 * b5 + a5 * b4 + a2 * b6 + b2 * a6
    A[1, 2] = a5 * b5 + a3 * b6 + b3 * a6
    A[1, 3] = a4 * b6 + b4 * a6
    A[1, 4] = a5 * b6 + b5 * a6
    A[1, 5] = a6 * b6
    A[2, 0] = b4 * b4 + 2 * b1 * b6
    A[2, 1] = 2 * b4 * b5 + 2 * b2 * b6
    A[2, 2] = b5 * b5 + 2 * b3 * b6
    A[2, 3] = 2 * b4 * b6
    A[2, 4] = 2 * b5 * b6
    A[2, 5] = b6 * b6
    A[3, 0] = a1
    A[3, 1] = a2
    A[3, 2] = a3
    A[3, 3] = a4
    A[3, 4] = a5
    A[3, 5] = a6
    A[4, 0] = b1
    A[4, 1] = b2
    A[4, 2] = b3
    A[4, 3] = b4
    A[4, 4] = b5
    A[4, 5] = b6
    for k in range(5):
        A[5, k] = 0.0
    A[5, 5] = 1.0


@_jit
def _inv6(A, Ainv):
    """Gauss-Jordan inverse of a 6x6 matrix with partial pivoting; False if singular."""
    n = 6
    T = np.empty((6, 12))
    for i in range(n):
        for j in range(n):
            T[i, j] = A[i, j]
            T[i, j + 6] = 1.0 if i == j else 0.0
    for c in range(n):
        piv = c
        best = abs(T[c, c])
        for r in range(c + 1, n):
            if abs(T[r, c]) > best:
                best = abs(T[r, c])
                piv = r
        if best < 1e-14:
            return False
        if piv != c:
            for j in range(12):
                tmp = T[c, j]
                T[c, j] = T[piv, j]
                T[piv, j] = tmp
        d = 1.0 / T[c, c]
        for j in range(12):
            T[c, j] *= d
        for r in range(n):
            if r != c:
                f = T[r, c]
                if f != 0.0:
                    for j in range(12):
                        T[r, j] -= f * T[c, j]
    for i in range(n):
        for j in range(n):
            Ainv[i, j] = T[i, j + 6]
    return True


@_jit
def _compose_inverse(p, dp, quad):
    """p <- p o dp^-1 (in place).  Returns False if the increment warp is singular."""
    if not quad:
        # A(p) = [[1+ux, uy, u], [vx, 1+vy, v], [0, 0, 1]]
        a11 = 1.0 + dp[1]
        a12 = dp[2]
        a13 = dp[0]
        a21 = dp[7]
        a22 = 1.0 + dp[8]
        a23 = dp[6]
        det = a11 * a22 - a12 * a21
        if abs(det) < 1e-12:
            return False
        i11 = a22 / det
        i12 = -a12 / det
        i21 = -a21 / det
        i22 = a11 / det
        i13 = -(i11 * a13 + i12 * a23)
        i23 = -(i21 * a13 + i22 * a23)
        b11 = 1.0 + p[1]
        b12 = p[2]
        b13 = p[0]
        b21 = p[7]
        b22 = 1.0 + p[8]
        b23 = p[6]
        p[1] = b11 * i11 + b12 * i21 - 1.0
        p[2] = b11 * i12 + b12 * i22
        p[0] = b11 * i13 + b12 * i23 + b13
        p[7] = b21 * i11 + b22 * i21
        p[8] = b21 * i12 + b22 * i22 - 1.0
        p[6] = b21 * i13 + b22 * i23 + b23
        return True
    A = np.empty((6, 6))
    D = np.empty((6, 6))
    Dinv = np.empty((6, 6))
    _lift(p, A)
    _lift(dp, D)
    if not _inv6(D, Dinv):
        return False
    # rows 3 and 4 of A @ Dinv hold the new (x', y') polynomials
    r3 = np.zeros(6)
    r4 = np.zeros(6)
    for j in range(6):
        for k in range(6):
            r3[j] += A[3, k] * Dinv[k, j]
            r4[j] += A[4, k] * Dinv[k, j]
    p[3] = 2.0 * r3[0]
    p[4] = r3[1]
    p[5] = 2.0 * r3[2]
    p[1] = r3[3] - 1.0
    p[2] = r3[4]
    p[0] = r3[5]
    p[9] = 2.0 * r4[0]
    p[10] = r4[1]
    p[11] = 2.0 * r4[2]
    p[7] = r4[3]
    p[8] = r4[4] - 1.0
    p[6] = r4[5]
    return True


@_jit
def icgn(
    gcoef, Wt, Ht, x0, y0, M, quad, fh, fxb, fyb, fnorm, Jsum, Jf, L, J, p, max_iter, tol,
    tol_first,
):  # fmt: skip
    """Run IC-GN from the full parameter vector ``p`` (updated in place).

    ``tol_first`` may accept the first step with a looser bound: a start predicted from a
    converged neighbour is already within noise of the optimum, so one Gauss-Newton step
    lands on it (the remaining error is the convergence factor times the step).

    Returns (reason, zncc, iterations); reason is OK, OUTSIDE, LOW_TEXTURE or NOT_CONVERGED.
    """
    n_par = 12 if quad else 6
    side = 2 * M + 1
    npx = side * side
    SJg = np.empty(12)
    b = np.empty(12)
    q = np.empty(12)
    dp = np.empty(12)
    m = float(M)
    zncc = -1.0
    u_start = p[0]
    v_start = p[6]
    for it in range(1, max_iter + 1):
        if not _inside(p, x0, y0, M, quad, Wt, Ht):
            return OUTSIDE, zncc, it
        # a start inside the basin of convergence moves by about a pixel at most; drifting
        # further (or matching nothing after a few steps) means a wrong start: give up early
        if abs(p[0] - u_start) > MAX_DRIFT_PX or abs(p[6] - v_start) > MAX_DRIFT_PX:
            return NOT_CONVERGED, zncc, it
        if it > 3 and zncc < 0.5:
            return LOW_ZNCC, zncc, it
        for a in range(n_par):
            SJg[a] = 0.0
        sg = 0.0
        sgg = 0.0
        sfg = 0.0
        k = 0
        for j in range(side):
            eta = float(j - M)
            # row start and per-column increments of the warp (exact for the affine part)
            xr = x0 + p[0] + (-m) * (1.0 + p[1]) + eta * p[2]
            yr = y0 + eta + p[6] + (-m) * p[7] + eta * p[8]
            dxr = 1.0 + p[1]
            dyr = p[7]
            rx = 0.0
            rxx = 0.0
            ry = 0.0
            ryx = 0.0
            rxq = 0.0
            ryq = 0.0
            for i in range(side):
                xi = float(i - M)
                xw = xr + i * dxr
                yw = yr + i * dyr
                if quad:
                    xw += 0.5 * p[3] * xi * xi + p[4] * xi * eta + 0.5 * p[5] * eta * eta
                    yw += 0.5 * p[9] * xi * xi + p[10] * xi * eta + 0.5 * p[11] * eta * eta
                g = interp(gcoef, xw, yw)
                sg += g
                sgg += g * g
                sfg += fh[k] * g
                gx = fxb[k] * g
                gy = fyb[k] * g
                rx += gx
                rxx += gx * xi
                ry += gy
                ryx += gy * xi
                if quad:
                    rxq += gx * xi * xi
                    ryq += gy * xi * xi
                k += 1
            if quad:
                # compact order: gx*[1, xi, eta, xi^2/2, xi eta, eta^2/2], gy*[...]
                SJg[0] += rx
                SJg[1] += rxx
                SJg[2] += rx * eta
                SJg[3] += 0.5 * rxq
                SJg[4] += rxx * eta
                SJg[5] += 0.5 * rx * eta * eta
                SJg[6] += ry
                SJg[7] += ryx
                SJg[8] += ry * eta
                SJg[9] += 0.5 * ryq
                SJg[10] += ryx * eta
                SJg[11] += 0.5 * ry * eta * eta
            else:
                SJg[0] += rx
                SJg[1] += rxx
                SJg[2] += rx * eta
                SJg[3] += ry
                SJg[4] += ryx
                SJg[5] += ry * eta
        gm = sg / npx
        var = sgg - sg * gm
        if var <= 1e-9 * npx:
            return LOW_TEXTURE, zncc, it
        gnorm = math.sqrt(var)
        zncc = sfg / (fnorm * gnorm)
        s = fnorm / gnorm
        for a in range(n_par):
            b[a] = Jf[a] - s * (SJg[a] - gm * Jsum[a])
        _chol_solve(L, b, q, n_par)
        for a in range(n_par):
            q[a] = -q[a]
        _expand(q, dp, quad)
        if not _compose_inverse(p, dp, quad):
            return NOT_CONVERGED, zncc, it
        nrm = dp[0] * dp[0] + dp[6] * dp[6]
        nrm += m * m * (dp[1] * dp[1] + dp[2] * dp[2] + dp[7] * dp[7] + dp[8] * dp[8])
        if quad:
            h = 0.5 * m * m
            nrm += h * h * (
                dp[3] * dp[3] + dp[4] * dp[4] + dp[5] * dp[5]
                + dp[9] * dp[9] + dp[10] * dp[10] + dp[11] * dp[11]
            )  # fmt: skip
        if nrm < tol * tol or (it == 1 and nrm < tol_first * tol_first):
            return OK, zncc, it
    return NOT_CONVERGED, zncc, max_iter


@_jit
def _zncc_at(fr, fn, ns, M, gimg, tx, ty):
    side = 2 * M + 1
    sg = 0.0
    sgg = 0.0
    sfg = 0.0
    k = 0
    for j in range(0, side, 2):
        for i in range(0, side, 2):
            g = gimg[ty + j, tx + i]
            sg += g
            sgg += g * g
            sfg += fr[k] * g
            k += 1
    var = sgg - sg * sg / ns
    if var <= 1e-9:
        return -2.0
    return sfg / (fn * math.sqrt(var))


@_jit
def integer_search(fh, M, gimg, x0, y0, cu, cv, S):
    """Best integer displacement of the subset at integer (x0, y0) by ZNCC over the window
    (cu +- S, cv +- S): the subset subsampled by 2, offsets first on a step-2 lattice (the
    correlation peak of a speckle is several pixels wide), then +-1 around the best.
    Returns (du, dv, zncc); zncc = -2 if no offset keeps the subset inside the image."""
    Ht = gimg.shape[0]
    Wt = gimg.shape[1]
    side = 2 * M + 1
    ns = ((side + 1) // 2) ** 2
    fr = np.empty(ns)
    k = 0
    fs = 0.0
    for j in range(0, side, 2):
        for i in range(0, side, 2):
            fr[k] = fh[j * side + i]
            fs += fr[k]
            k += 1
    fm = fs / ns
    fn = 0.0
    for k in range(ns):
        fr[k] -= fm
        fn += fr[k] * fr[k]
    fn = math.sqrt(fn)
    best = -2.0
    bu = cu
    bv = cv
    if fn <= 0.0:
        return bu, bv, best
    for stage in range(2):
        if stage == 0:
            u0, u1, v0, v1, step = cu - S, cu + S, cv - S, cv + S, 2
        else:
            if best <= -2.0:
                break
            u0, u1, v0, v1, step = bu - 1, bu + 1, bv - 1, bv + 1, 1
        for dv in range(v0, v1 + 1, step):
            ty = y0 + dv - M
            if ty < 0 or ty + side > Ht:
                continue
            for du in range(u0, u1 + 1, step):
                tx = x0 + du - M
                if tx < 0 or tx + side > Wt:
                    continue
                z = _zncc_at(fr, fn, ns, M, gimg, tx, ty)
                if z > best:
                    best = z
                    bu = du
                    bv = dv
    return bu, bv, best


@_jit
def _extrapolate(prev, dx, dy, p):
    """Neighbour's converged warp re-expanded about a point offset by (dx, dy)."""
    for k in range(12):
        p[k] = prev[k]
    for o in (0, 6):
        u = prev[o]
        ux = prev[o + 1]
        uy = prev[o + 2]
        uxx = prev[o + 3]
        uxy = prev[o + 4]
        uyy = prev[o + 5]
        p[o] = u + ux * dx + uy * dy + 0.5 * uxx * dx * dx + uxy * dx * dy + 0.5 * uyy * dy * dy
        p[o + 1] = ux + uxx * dx + uxy * dy
        p[o + 2] = uy + uxy * dx + uyy * dy


@nb.njit(cache=True, fastmath=FAST, nogil=True, parallel=True)
def correlate_chains(
    fimg, fgx, fgy, fcoef, gimg, gcoef, pts, order, chain_start, init, pre_reason,
    M, quad, max_iter, tol, warm_tol, zncc_min, min_std, search_px, max_gap, init_tol,
    init_search_px,
    out_p, out_zncc, out_reason, out_iter,
):  # fmt: skip
    """Correlate every point; chains (grid rows) run in parallel, each point of a chain
    starts from its predecessor's converged warp (reliability-guided along the chain)."""
    Ht = gimg.shape[0]
    Wt = gimg.shape[1]
    side = 2 * M + 1
    npx = side * side
    n_chain = chain_start.shape[0] - 1
    for c in nb.prange(n_chain):
        fh = np.empty(npx)
        fxb = np.empty(npx)
        fyb = np.empty(npx)
        Jsum = np.empty(12)
        Jf = np.empty(12)
        H = np.empty((12, 12))
        L = np.zeros((12, 12))
        J = np.empty(12)
        p = np.zeros(12)
        prev = np.zeros(12)
        have_prev = False
        px = 0.0
        py = 0.0
        for kk in range(chain_start[c], chain_start[c + 1]):
            i = order[kk]
            x0 = pts[i, 0]
            y0 = pts[i, 1]
            for a in range(12):
                out_p[i, a] = 0.0
            out_zncc[i] = 0.0
            out_iter[i] = 0
            if pre_reason[i] != OK:
                out_reason[i] = pre_reason[i]
                continue
            ok, fnorm = prepare_reference(
                fimg, fgx, fgy, fcoef, x0, y0, M, quad, min_std, fh, fxb, fyb, Jsum, Jf, H, L, J
            )
            if not ok:
                out_reason[i] = LOW_TEXTURE
                have_prev = False
                continue
            has_init = math.isfinite(init[i, 0]) and math.isfinite(init[i, 6])
            reason = NO_INITIAL
            zncc = -1.0
            iters = 0
            done = False
            # 1) the neighbour's warp, if it is close and agrees with any given guess
            if have_prev and abs(x0 - px) <= max_gap and abs(y0 - py) <= max_gap:
                _extrapolate(prev, x0 - px, y0 - py, p)
                if not has_init or (
                    abs(p[0] - init[i, 0]) <= init_tol and abs(p[6] - init[i, 6]) <= init_tol
                ):
                    reason, zncc, it = icgn(
                        gcoef, Wt, Ht, x0, y0, M, quad, fh, fxb, fyb, fnorm, Jsum, Jf, L, J,
                        p, max_iter, tol, max(tol, warm_tol),
                    )  # fmt: skip
                    iters += it
                    if reason == OK and zncc < zncc_min:
                        reason = LOW_ZNCC
                    done = reason == OK
            # 2) the given guess as it is, then 3) an integer ZNCC search around it (or
            # around the last good neighbour / zero)
            if not done and has_init:
                for a in range(12):
                    p[a] = init[i, a]
                reason, zncc, it = icgn(
                    gcoef, Wt, Ht, x0, y0, M, quad, fh, fxb, fyb, fnorm, Jsum, Jf, L, J,
                    p, max_iter, tol, tol,
                )  # fmt: skip
                iters += it
                if reason == OK and zncc < zncc_min:
                    reason = LOW_ZNCC
                done = reason == OK
            if not done:
                if has_init:
                    cu = int(round(init[i, 0]))
                    cv = int(round(init[i, 6]))
                    radius = init_search_px
                elif have_prev:
                    cu = int(round(prev[0]))
                    cv = int(round(prev[6]))
                    radius = search_px
                else:
                    cu = 0
                    cv = 0
                    radius = search_px
                du, dv, zs = integer_search(
                    fh, M, gimg, int(round(x0)), int(round(y0)), cu, cv, radius
                )
                if zs > -2.0:
                    for a in range(12):
                        p[a] = 0.0
                    p[0] = du
                    p[6] = dv
                    reason, zncc, it = icgn(
                        gcoef, Wt, Ht, x0, y0, M, quad, fh, fxb, fyb, fnorm, Jsum, Jf, L, J,
                        p, max_iter, tol, tol,
                    )  # fmt: skip
                    iters += it
                    if reason == OK and zncc < zncc_min:
                        reason = LOW_ZNCC
                elif reason == NO_INITIAL or not has_init:
                    reason = NO_INITIAL
            for a in range(12):
                out_p[i, a] = p[a]
            out_zncc[i] = zncc
            out_reason[i] = reason
            out_iter[i] = iters
            if reason == OK:
                for a in range(12):
                    prev[a] = p[a]
                have_prev = True
                px = x0
                py = y0
            # a failed point keeps the last good neighbour (within max_gap)


# --------------------------------------------------------------- reliability-guided growth

EPIPOLAR = 7  # converged, but the match is farther from the epipolar line than allowed
BAD_PIXELS = 8  # the subset covers NaN / infinite pixels (reference or target)
SATURATED = 9  # the reference subset covers saturated pixels

# point states of the growth
_PENDING = 0
_DONE = 1
_FINAL = 2  # rejected before correlating (pre-reason, no texture): never tried again


@_jit
def _undistort(u, v, K, dist):
    """Undistorted normalised coordinates of pixel (u, v): OpenCV's iteration for the
    (k1, k2, p1, p2, k3, k4, k5, k6) model (``dist`` zero-padded to 8)."""
    y0 = (v - K[1, 2]) / K[1, 1]
    x0 = (u - K[0, 2] - K[0, 1] * y0) / K[0, 0]
    k1 = dist[0]
    k2 = dist[1]
    p1 = dist[2]
    p2 = dist[3]
    k3 = dist[4]
    k4 = dist[5]
    k5 = dist[6]
    k6 = dist[7]
    x = x0
    y = y0
    for _ in range(20):
        r2 = x * x + y * y
        icd = (1.0 + ((k6 * r2 + k5) * r2 + k4) * r2) / (1.0 + ((k3 * r2 + k2) * r2 + k1) * r2)
        dx = 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
        dy = p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
        x = (x0 - dx) * icd
        y = (y0 - dy) * icd
    return x, y


@_jit
def _epipolar_px(line, K, dist, u, v):
    """Distance (pixels of the target camera) of target pixel (u, v) from the epipolar line
    ``line`` (a, b, c with a^2 + b^2 = 1, in the target's undistorted normalised plane)."""
    x, y = _undistort(u, v, K, dist)
    return abs(line[0] * x + line[1] * y + line[2]) * 0.5 * (K[0, 0] + K[1, 1])


@_jit
def _target_clean(tbad, p, x0, y0, M, quad):
    """Whether the warped subset's footprint (bounding box of its corners and edge midpoints,
    grown by the spline's support) holds no bad target pixel (``tbad``: integral image)."""
    Hp = tbad.shape[0] - 1
    Wp = tbad.shape[1] - 1
    m = float(M)
    xa = 1e300
    xb = -1e300
    ya = 1e300
    yb = -1e300
    for a in range(3):
        for b in range(3):
            x, y = _warp_point(p, x0, y0, -m + a * m, -m + b * m)
            xa = min(xa, x)
            xb = max(xb, x)
            ya = min(ya, y)
            yb = max(yb, y)
    c0 = min(max(int(math.floor(xa)) - 2, 0), Wp)
    c1 = min(max(int(math.ceil(xb)) + 3, 0), Wp)
    r0 = min(max(int(math.floor(ya)) - 2, 0), Hp)
    r1 = min(max(int(math.ceil(yb)) + 3, 0), Hp)
    return tbad[r1, c1] - tbad[r0, c1] - tbad[r1, c0] + tbad[r0, c0] == 0


@_jit
def _judge(reason, zncc, need_zncc, p, i, x0, y0, M, quad, epi_on, epi_lines, epi_K, epi_dist,
           epi_tol, tbad_on, tbad):  # fmt: skip
    """Final verdict on a converged IC-GN run: ZNCC, epipolar distance, bad target pixels."""
    if reason != OK:
        return reason
    if zncc < need_zncc:
        return LOW_ZNCC
    if epi_on and _epipolar_px(epi_lines[i], epi_K, epi_dist, x0 + p[0], y0 + p[6]) > epi_tol:
        return EPIPOLAR
    if tbad_on and not _target_clean(tbad, p, x0, y0, M, quad):
        return BAD_PIXELS
    return OK


@_jit
def _heap_push(hk, hi, n, key, idx):
    """Max-heap on (key, -idx) in arrays hk/hi holding n items; returns the new size."""
    k = n
    hk[k] = key
    hi[k] = idx
    while k > 0:
        par = (k - 1) // 2
        if hk[par] > hk[k] or (hk[par] == hk[k] and hi[par] < hi[k]):
            break
        t = hk[par]
        hk[par] = hk[k]
        hk[k] = t
        ti = hi[par]
        hi[par] = hi[k]
        hi[k] = ti
        k = par
    return n + 1


@_jit
def _heap_pop(hk, hi, n):
    """Remove the top of the heap; returns (idx, new size)."""
    top = hi[0]
    n -= 1
    hk[0] = hk[n]
    hi[0] = hi[n]
    k = 0
    while True:
        a = 2 * k + 1
        b = a + 1
        best = k
        if a < n and (hk[a] > hk[best] or (hk[a] == hk[best] and hi[a] < hi[best])):
            best = a
        if b < n and (hk[b] > hk[best] or (hk[b] == hk[best] and hi[b] < hi[best])):
            best = b
        if best == k:
            break
        t = hk[best]
        hk[best] = hk[k]
        hk[k] = t
        ti = hi[best]
        hi[best] = hi[k]
        hi[k] = ti
        k = best
    return top, n


@_jit
def _key(zncc):
    """Heap key: the ZNCC to 1e-3 (finer differences are noise), so that among equally
    reliable points the lower index -- row-major order -- goes first: the growth then sweeps
    the image like a raster and stays in cache instead of hopping about."""
    return math.floor(zncc * 1000.0)


@_jit
def _store(i, p, zncc, reason, iters, out_p, out_zncc, out_reason, out_iter):
    for a in range(12):
        out_p[i, a] = p[a]
    out_zncc[i] = zncc
    out_reason[i] = reason
    out_iter[i] += iters


@_jit
def _grow(band, heap_k, heap_i, n_heap, state, attempts, tried_own, band_of, nbr_start, nbr_idx,
          fimg, fgx, fgy, fcoef, gcoef, Wt, Ht, pts, init, M, quad, max_iter, tol, warm_tol,
          zncc_min, min_std, init_tol, max_attempts, epi_on, epi_lines, epi_K, epi_dist,
          epi_tol, tbad_on, tbad, fh, fxb, fyb, Jsum, Jf, H, L, J, p, q,
          out_p, out_zncc, out_reason, out_iter, out_from):  # fmt: skip
    """Grow from the heap's points in order of ZNCC: each converged point offers its warp,
    re-expanded about every pending neighbour, as that neighbour's start.  ``band`` >= 0
    keeps the growth inside that band (the parallel phase); -1 lets it cross bands."""
    while n_heap > 0:
        i, n_heap = _heap_pop(heap_k, heap_i, n_heap)
        xi0 = pts[i, 0]
        yi0 = pts[i, 1]
        for e in range(nbr_start[i], nbr_start[i + 1]):
            j = nbr_idx[e]
            if state[j] != _PENDING or attempts[j] >= max_attempts:
                continue
            if band >= 0 and band_of[j] != band:
                continue
            x0 = pts[j, 0]
            y0 = pts[j, 1]
            ok, fnorm = prepare_reference(
                fimg, fgx, fgy, fcoef, x0, y0, M, quad, min_std, fh, fxb, fyb, Jsum, Jf, H, L, J
            )
            if not ok:
                state[j] = _FINAL
                out_reason[j] = LOW_TEXTURE
                continue
            attempts[j] += 1
            for a in range(12):
                q[a] = out_p[i, a]
            _extrapolate(q, x0 - xi0, y0 - yi0, p)
            reason, zncc, it = icgn(gcoef, Wt, Ht, x0, y0, M, quad, fh, fxb, fyb, fnorm, Jsum,
                                    Jf, L, J, p, max_iter, tol, max(tol, warm_tol))  # fmt: skip
            reason = _judge(reason, zncc, zncc_min, p, j, x0, y0, M, quad, epi_on, epi_lines,
                            epi_K, epi_dist, epi_tol, tbad_on, tbad)  # fmt: skip
            iters = it
            if (reason != OK and not tried_own[j] and math.isfinite(init[j, 0])
                    and math.isfinite(init[j, 6])):
                # the point's own guess, where it disagrees with the neighbour's warp
                _extrapolate(q, x0 - xi0, y0 - yi0, p)
                if abs(p[0] - init[j, 0]) > init_tol or abs(p[6] - init[j, 6]) > init_tol:
                    tried_own[j] = True
                    for a in range(12):
                        p[a] = init[j, a]
                    reason, zncc, it = icgn(gcoef, Wt, Ht, x0, y0, M, quad, fh, fxb, fyb,
                                            fnorm, Jsum, Jf, L, J, p, max_iter, tol,
                                            tol)  # fmt: skip
                    reason = _judge(reason, zncc, zncc_min, p, j, x0, y0, M, quad, epi_on,
                                    epi_lines, epi_K, epi_dist, epi_tol, tbad_on, tbad)  # fmt: skip
                    iters += it
            _store(j, p, zncc, reason, iters, out_p, out_zncc, out_reason, out_iter)
            if reason == OK:
                state[j] = _DONE
                out_from[j] = i
                n_heap = _heap_push(heap_k, heap_i, n_heap, _key(zncc), j)
    return n_heap


@_jit
def _seed(i, gimg, gcoef, Wt, Ht, pts, init, M, quad, max_iter, tol, seed_zncc, search_px,
          init_search_px, epi_on, epi_lines, epi_K, epi_dist, epi_tol, tbad_on, tbad,
          fh, fxb, fyb, fnorm, Jsum, Jf, L, J, p):  # fmt: skip
    """A point on its own: its guess, then an integer ZNCC search around it (or around zero
    without a guess); valid only at the seed's stricter ZNCC.  Returns (reason, zncc, iters)."""
    x0 = pts[i, 0]
    y0 = pts[i, 1]
    has_init = math.isfinite(init[i, 0]) and math.isfinite(init[i, 6])
    reason = NO_INITIAL
    zncc = -1.0
    iters = 0
    if has_init:
        for a in range(12):
            p[a] = init[i, a]
        reason, zncc, it = icgn(gcoef, Wt, Ht, x0, y0, M, quad, fh, fxb, fyb, fnorm, Jsum, Jf,
                                L, J, p, max_iter, tol, tol)  # fmt: skip
        reason = _judge(reason, zncc, seed_zncc, p, i, x0, y0, M, quad, epi_on, epi_lines,
                        epi_K, epi_dist, epi_tol, tbad_on, tbad)  # fmt: skip
        iters += it
        if reason == OK:
            return reason, zncc, iters
        cu = int(round(init[i, 0]))
        cv = int(round(init[i, 6]))
        radius = init_search_px
    else:
        cu = 0
        cv = 0
        radius = search_px
    # the integer search reads pixels around the rounded centre; IC-GN refines from there
    du, dv, zs = integer_search(fh, M, gimg, int(round(x0)), int(round(y0)), cu, cv, radius)
    if zs <= -2.0:
        return (reason if has_init else NO_INITIAL), zncc, iters
    for a in range(12):
        p[a] = init[i, a] if has_init else 0.0
    p[0] = du
    p[6] = dv
    reason, zncc, it = icgn(gcoef, Wt, Ht, x0, y0, M, quad, fh, fxb, fyb, fnorm, Jsum, Jf, L, J,
                            p, max_iter, tol, tol)  # fmt: skip
    reason = _judge(reason, zncc, seed_zncc, p, i, x0, y0, M, quad, epi_on, epi_lines, epi_K,
                    epi_dist, epi_tol, tbad_on, tbad)  # fmt: skip
    return reason, zncc, iters + it


@nb.njit(cache=True, fastmath=FAST, nogil=True, parallel=True)
def correlate_rg(
    fimg, fgx, fgy, fcoef, gimg, gcoef, pts, init, pre_reason, nbr_start, nbr_idx, band_of,
    band_start, band_order, M, quad, max_iter, tol, warm_tol, zncc_min, seed_zncc, min_std,
    search_px, init_tol, init_search_px, max_attempts, epi_on, epi_lines, epi_K, epi_dist,
    epi_tol, tbad_on, tbad,
    out_p, out_zncc, out_reason, out_iter, out_from,
):  # fmt: skip
    """Reliability-guided correlation (the growth of OpenCorr and pyvale's RG engines).

    Points are cut into bands (fixed by the point count, not the thread count: the result
    does not depend on the threads).  In each band, in parallel, the pending point of best
    seed priority (``band_order``) is correlated on its own (`_seed`); from every seed the
    growth (`_grow`) visits the band in order of ZNCC, each point starting from its best
    converged neighbour's warp; when the growth stops, the next still-pending point seeds
    again.  Then one sequential growth from all converged points crosses the band edges.
    ``out_from``: the neighbour a point grew from, -1 for a seed (or a failure)."""
    Ht = gimg.shape[0]
    Wt = gimg.shape[1]
    n = pts.shape[0]
    side = 2 * M + 1
    npx = side * side
    state = np.zeros(n, np.uint8)
    attempts = np.zeros(n, np.int32)
    tried_own = np.zeros(n, np.bool_)
    for i in range(n):
        out_from[i] = -1
        out_iter[i] = 0
        out_zncc[i] = 0.0
        for a in range(12):
            out_p[i, a] = 0.0
        out_reason[i] = NO_INITIAL
        if pre_reason[i] != OK:
            out_reason[i] = pre_reason[i]
            state[i] = _FINAL
    n_band = band_start.shape[0] - 1
    for b in nb.prange(n_band):
        lo = band_start[b]
        hi = band_start[b + 1]
        fh = np.empty(npx)
        fxb = np.empty(npx)
        fyb = np.empty(npx)
        Jsum = np.empty(12)
        Jf = np.empty(12)
        H = np.empty((12, 12))
        L = np.zeros((12, 12))
        J = np.empty(12)
        p = np.zeros(12)
        q = np.zeros(12)
        heap_k = np.empty(hi - lo)
        heap_i = np.empty(hi - lo, np.int64)
        for kk in range(lo, hi):
            i = band_order[kk]
            if state[i] != _PENDING:
                continue
            ok, fnorm = prepare_reference(fimg, fgx, fgy, fcoef, pts[i, 0], pts[i, 1], M, quad,
                                          min_std, fh, fxb, fyb, Jsum, Jf, H, L, J)  # fmt: skip
            if not ok:
                state[i] = _FINAL
                out_reason[i] = LOW_TEXTURE
                continue
            attempts[i] += 1
            reason, zncc, iters = _seed(i, gimg, gcoef, Wt, Ht, pts, init, M, quad, max_iter,
                                        tol, seed_zncc, search_px, init_search_px, epi_on,
                                        epi_lines, epi_K, epi_dist, epi_tol, tbad_on, tbad, fh,
                                        fxb, fyb, fnorm, Jsum, Jf, L, J, p)  # fmt: skip
            _store(i, p, zncc, reason, iters, out_p, out_zncc, out_reason, out_iter)
            if reason != OK:
                continue
            state[i] = _DONE
            nh = _heap_push(heap_k, heap_i, 0, _key(zncc), i)
            _grow(b, heap_k, heap_i, nh, state, attempts, tried_own, band_of, nbr_start,
                  nbr_idx, fimg, fgx, fgy, fcoef, gcoef, Wt, Ht, pts, init, M, quad, max_iter,
                  tol, warm_tol, zncc_min, min_std, init_tol, max_attempts, epi_on, epi_lines,
                  epi_K, epi_dist, epi_tol, tbad_on, tbad, fh, fxb, fyb, Jsum, Jf, H, L, J, p,
                  q, out_p, out_zncc, out_reason, out_iter, out_from)  # fmt: skip
    if n_band > 1:
        # across the band edges: every converged point with a pending neighbour elsewhere
        fh = np.empty(npx)
        fxb = np.empty(npx)
        fyb = np.empty(npx)
        Jsum = np.empty(12)
        Jf = np.empty(12)
        H = np.empty((12, 12))
        L = np.zeros((12, 12))
        J = np.empty(12)
        p = np.zeros(12)
        q = np.zeros(12)
        heap_k = np.empty(n)
        heap_i = np.empty(n, np.int64)
        nh = 0
        for i in range(n):
            if state[i] != _DONE:
                continue
            for e in range(nbr_start[i], nbr_start[i + 1]):
                j = nbr_idx[e]
                if band_of[j] != band_of[i] and state[j] == _PENDING and attempts[j] < max_attempts:
                    nh = _heap_push(heap_k, heap_i, nh, _key(out_zncc[i]), i)
                    break
        _grow(-1, heap_k, heap_i, nh, state, attempts, tried_own, band_of, nbr_start, nbr_idx,
              fimg, fgx, fgy, fcoef, gcoef, Wt, Ht, pts, init, M, quad, max_iter, tol, warm_tol,
              zncc_min, min_std, init_tol, max_attempts, epi_on, epi_lines, epi_K, epi_dist,
              epi_tol, tbad_on, tbad, fh, fxb, fyb, Jsum, Jf, H, L, J, p, q, out_p, out_zncc,
              out_reason, out_iter, out_from)  # fmt: skip
