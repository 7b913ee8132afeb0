"""The controller's pinocchio model flattened into arrays, with its per-period terms compiled.

Every millisecond the controllers need, at the measured (q, dq): the pose and geometric Jacobian
of the peg-tip frame, and (insertion) M(q), g(q) and ``C(q, dq)^T dq`` for the momentum observer.
Through pinocchio's Python bindings that is four to six calls a period, each 5-15 us when the CPU
caches are cold (the simulator's step runs between periods), which is what kept the controller's
99th percentile above its 100 us budget.  The Panda is a serial chain of seven revolute joints with
the hand, fingers and peg lumped into the last link, so the same quantities are a few hundred
flops of straight-line code: `SerialChain` reads the chain out of the pinocchio model (the model
stays the single source: URDF + Gaz parameters, see `model`), and `chain_terms` evaluates it in
one compiled call that the controllers' own kernels inline.  `tests/test_control_chain.py` checks
every output against pinocchio to ~1e-12.

Conventions (all vectors in the base frame): joint i turns about the unit axis z_i through the
point p_i; the spatial velocity of body k is ``V_k = sum_{j<=k} S_j dq_j`` with the motion
vector ``S_j = [z_j; p_j x z_j]`` (angular; linear velocity of the body point at the base origin).

- Jacobian of a point x of the last body: column i = ``[z_i x (x - p_i); z_i]`` (pinocchio's
  LOCAL_WORLD_ALIGNED at x).
- Mass matrix (composite rigid bodies): ``M_ij = S_i . (I^c_j S_j)`` for i <= j, I^c_j the
  spatial inertia of the bodies j..n.
- Gravity: ``g_i = dU/dq_i = -z_i . ((sum_{k>=i} m_k (c_k - p_i)) x a_g)``.
- ``C^T dq``: with ``dM/dt = C + C^T``, ``C^T dq = dM/dt dq - C dq = dT/dq`` (T the kinetic
  energy; unique, whatever factorization of the Coriolis terms).  Turning joint i rotates the
  bodies i..n about S_i, which gives ``dT/dq_i = (V_{i-1} x S_i) . H_i`` with ``H_i =
  sum_{k>=i} I_k V_k`` their momentum and x the motion cross product: O(n), no C matrix at all.
"""

from __future__ import annotations

from dataclasses import dataclass

import numba as nb
import numpy as np
import pinocchio as pin

jit = nb.njit(cache=True, nogil=True)
jit_inline = nb.njit(cache=True, nogil=True, inline="always")

_AXES = {"JointModelRX": 0, "JointModelRY": 1, "JointModelRZ": 2}


@dataclass(frozen=True)
class SerialChain:
    """A serial chain of revolute joints about their local x, y or z axis (for `chain_terms`).

    Attributes:
      R_pl (n,3,3), p_pl (n,3): placement of each joint in its parent joint's frame.
      axis (n,) int: 0/1/2 for a joint about its local x/y/z axis.
      mass (n,), com (n,3), I_com (n,3,3): each body's inertia, in its joint frame, about its
        centre of mass (fixed-joint children such as the hand and the peg merged in by pinocchio).
      T_last_flange (4,4): the flange frame in the last joint's frame.
      gravity (3,): the gravity acceleration in the base frame.
    """

    R_pl: np.ndarray
    p_pl: np.ndarray
    axis: np.ndarray
    mass: np.ndarray
    com: np.ndarray
    I_com: np.ndarray
    T_last_flange: np.ndarray
    gravity: np.ndarray

    @classmethod
    def from_pinocchio(cls, model: pin.Model, frame_id: int) -> SerialChain:
        n = model.njoints - 1
        if model.nq != n or model.nv != n:
            raise ValueError("SerialChain: every joint must be a 1-dof revolute joint")
        for i in range(1, n + 1):
            if model.parents[i] != i - 1:
                raise ValueError(f"SerialChain: joint {model.names[i]} is not in a serial chain")
            if model.joints[i].shortname() not in _AXES:
                raise ValueError(f"SerialChain: joint {model.names[i]} is a "
                                 f"{model.joints[i].shortname()}, not a revolute x/y/z joint")
        f = model.frames[frame_id]
        if f.parentJoint != n:
            raise ValueError("SerialChain: the flange frame must be attached to the last joint")
        pl = [model.jointPlacements[i] for i in range(1, n + 1)]
        ins = [model.inertias[i] for i in range(1, n + 1)]
        return cls(
            R_pl=np.ascontiguousarray([p.rotation for p in pl], dtype=float),
            p_pl=np.ascontiguousarray([p.translation for p in pl], dtype=float),
            axis=np.array([_AXES[model.joints[i].shortname()] for i in range(1, n + 1)],
                          dtype=np.int64),
            mass=np.array([float(b.mass) for b in ins]),
            com=np.ascontiguousarray([b.lever for b in ins], dtype=float),
            I_com=np.ascontiguousarray([b.inertia for b in ins], dtype=float),
            T_last_flange=np.ascontiguousarray(f.placement.homogeneous, dtype=float),
            gravity=np.asarray(model.gravity.linear, dtype=float).copy(),
        )

    def arrays(self) -> tuple:
        """The arguments of `chain_terms` after (q, dq), in order."""
        return (self.R_pl, self.p_pl, self.axis, self.mass, self.com, self.I_com,
                self.T_last_flange, self.gravity)


@jit_inline
def _cross(a0, a1, a2, b0, b1, b2):
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@jit_inline
def _mul3(A, B, out, transpose_b=False):
    """``out = A B`` (or ``A B^T``) for 3x3 blocks (views of larger arrays allowed)."""
    for r in range(3):
        for k in range(3):
            acc = 0.0
            for m in range(3):
                acc += A[r, m] * (B[k, m] if transpose_b else B[m, k])
            out[r, k] = acc


@jit
def chain_kinematics(q, R_pl, p_pl, axis, T_last_flange, T_ff, out_R, out_p, out_T_flange,
                     out_T_frame, out_J):
    """Joint frames (out_R (n,3,3), out_p (n,3)), the flange pose, the pose of the frame T_ff
    attached to the flange and its 6xn Jacobian [linear; angular] at its origin."""
    n = q.shape[0]
    Rp = np.eye(3)
    pp = np.zeros(3)
    for i in range(n):
        c, s = np.cos(q[i]), np.sin(q[i])
        Rq = np.eye(3)
        a = axis[i]
        u, v = (a + 1) % 3, (a + 2) % 3  # rotation in the (u, v) plane about axis a
        Rq[u, u], Rq[u, v], Rq[v, u], Rq[v, v] = c, -s, s, c
        for r in range(3):
            acc = pp[r]
            for k in range(3):
                acc += Rp[r, k] * p_pl[i, k]
            out_p[i, r] = acc
        Rj = np.empty((3, 3))
        _mul3(Rp, R_pl[i], Rj)
        _mul3(Rj, Rq, out_R[i])
        Rp = out_R[i]
        pp = out_p[i]
    # flange = last joint frame * T_last_flange; frame = flange * T_ff
    _mul3(Rp, T_last_flange[:3, :3], out_T_flange[:3, :3])
    for r in range(3):
        acc = pp[r]
        for m in range(3):
            acc += Rp[r, m] * T_last_flange[m, 3]
        out_T_flange[r, 3] = acc
    for k in range(3):
        out_T_flange[3, k] = 0.0
    out_T_flange[3, 3] = 1.0
    for r in range(4):
        for k in range(4):
            acc = 0.0
            for m in range(4):
                acc += out_T_flange[r, m] * T_ff[m, k]
            out_T_frame[r, k] = acc
    x0, x1, x2 = out_T_frame[0, 3], out_T_frame[1, 3], out_T_frame[2, 3]
    for i in range(n):
        a = axis[i]
        z0, z1, z2 = out_R[i, 0, a], out_R[i, 1, a], out_R[i, 2, a]
        l0, l1, l2 = _cross(z0, z1, z2, x0 - out_p[i, 0], x1 - out_p[i, 1], x2 - out_p[i, 2])
        out_J[0, i], out_J[1, i], out_J[2, i] = l0, l1, l2
        out_J[3, i], out_J[4, i], out_J[5, i] = z0, z1, z2


@jit
def chain_dynamics(q, dq, R, p, axis, mass, com, I_com, gravity, out_M, out_Ctdq, out_g):
    """M(q), ``C(q, dq)^T dq`` and g(q) from the joint frames of `chain_kinematics` (module doc)."""
    n = q.shape[0]
    # per body, base frame: axis z, centre of mass c, rotational inertia about c (Ic)
    z = np.empty((n, 3))
    c = np.empty((n, 3))
    Ic = np.empty((n, 3, 3))
    for i in range(n):
        a = axis[i]
        for r in range(3):
            z[i, r] = R[i, r, a]
            acc = p[i, r]
            for k in range(3):
                acc += R[i, r, k] * com[i, k]
            c[i, r] = acc
        tmp = np.empty((3, 3))
        _mul3(R[i], I_com[i], tmp)
        _mul3(tmp, R[i], Ic[i], True)  # R I R^T
    # motion subspaces S_i = [z_i; p_i x z_i]
    S = np.empty((n, 6))
    for i in range(n):
        S[i, 0], S[i, 1], S[i, 2] = z[i, 0], z[i, 1], z[i, 2]
        S[i, 3], S[i, 4], S[i, 5] = _cross(p[i, 0], p[i, 1], p[i, 2], z[i, 0], z[i, 1], z[i, 2])
    # composite inertias of bodies i..n about the base origin: mass, first moment, I_O
    cm = np.zeros(n + 1)
    cmc = np.zeros((n + 1, 3))
    cIO = np.zeros((n + 1, 3, 3))
    for i in range(n - 1, -1, -1):
        m = mass[i]
        cm[i] = cm[i + 1] + m
        cc = c[i, 0] * c[i, 0] + c[i, 1] * c[i, 1] + c[i, 2] * c[i, 2]
        for r in range(3):
            cmc[i, r] = cmc[i + 1, r] + m * c[i, r]
            for k in range(3):
                shift = m * ((cc if r == k else 0.0) - c[i, r] * c[i, k])
                cIO[i, r, k] = cIO[i + 1, r, k] + Ic[i, r, k] + shift
    # M_ij = S_i . (I^c_j S_j), i <= j; I S = [I_O w + mc x v; m v + w x mc] for S = [w; v]
    for j in range(n):
        w0, w1, w2, v0, v1, v2 = S[j, 0], S[j, 1], S[j, 2], S[j, 3], S[j, 4], S[j, 5]
        h0, h1, h2 = _cross(cmc[j, 0], cmc[j, 1], cmc[j, 2], v0, v1, v2)
        n0 = cIO[j, 0, 0] * w0 + cIO[j, 0, 1] * w1 + cIO[j, 0, 2] * w2 + h0
        n1 = cIO[j, 1, 0] * w0 + cIO[j, 1, 1] * w1 + cIO[j, 1, 2] * w2 + h1
        n2 = cIO[j, 2, 0] * w0 + cIO[j, 2, 1] * w1 + cIO[j, 2, 2] * w2 + h2
        k0, k1, k2 = _cross(w0, w1, w2, cmc[j, 0], cmc[j, 1], cmc[j, 2])
        L0, L1, L2 = cm[j] * v0 + k0, cm[j] * v1 + k1, cm[j] * v2 + k2
        for i in range(j + 1):
            Mij = (S[i, 0] * n0 + S[i, 1] * n1 + S[i, 2] * n2
                   + S[i, 3] * L0 + S[i, 4] * L1 + S[i, 5] * L2)
            out_M[i, j] = Mij
            out_M[j, i] = Mij
    # gravity: g_i = -z_i . ((mc_i - m_i p_i) x a_g) over the bodies i..n
    for i in range(n):
        d0 = cmc[i, 0] - cm[i] * p[i, 0]
        d1 = cmc[i, 1] - cm[i] * p[i, 1]
        d2 = cmc[i, 2] - cm[i] * p[i, 2]
        t0, t1, t2 = _cross(d0, d1, d2, gravity[0], gravity[1], gravity[2])
        out_g[i] = -(z[i, 0] * t0 + z[i, 1] * t1 + z[i, 2] * t2)
    # body velocities V_k (cumulative), momenta I_k V_k, then subtree sums H_i
    V = np.zeros((n + 1, 6))  # V[k + 1] = velocity of body k; V[0] = base (0)
    for k in range(n):
        for r in range(6):
            V[k + 1, r] = V[k, r] + S[k, r] * dq[k]
    H = np.zeros((n + 1, 6))
    for k in range(n - 1, -1, -1):
        w0, w1, w2 = V[k + 1, 0], V[k + 1, 1], V[k + 1, 2]
        v0, v1, v2 = V[k + 1, 3], V[k + 1, 4], V[k + 1, 5]
        m = mass[k]
        # linear momentum L = m (v + w x c); angular about O: Ic w + c x L
        e0, e1, e2 = _cross(w0, w1, w2, c[k, 0], c[k, 1], c[k, 2])
        L0, L1, L2 = m * (v0 + e0), m * (v1 + e1), m * (v2 + e2)
        f0, f1, f2 = _cross(c[k, 0], c[k, 1], c[k, 2], L0, L1, L2)
        n0 = Ic[k, 0, 0] * w0 + Ic[k, 0, 1] * w1 + Ic[k, 0, 2] * w2 + f0
        n1 = Ic[k, 1, 0] * w0 + Ic[k, 1, 1] * w1 + Ic[k, 1, 2] * w2 + f1
        n2 = Ic[k, 2, 0] * w0 + Ic[k, 2, 1] * w1 + Ic[k, 2, 2] * w2 + f2
        H[k, 0], H[k, 1], H[k, 2] = H[k + 1, 0] + n0, H[k + 1, 1] + n1, H[k + 1, 2] + n2
        H[k, 3], H[k, 4], H[k, 5] = H[k + 1, 3] + L0, H[k + 1, 4] + L1, H[k + 1, 5] + L2
    # C^T dq_i = (V_{i-1} x S_i) . H_i, motion cross product [w1 x w2; w1 x v2 + v1 x w2]
    for i in range(n):
        w0, w1, w2, v0, v1, v2 = V[i, 0], V[i, 1], V[i, 2], V[i, 3], V[i, 4], V[i, 5]
        a0, a1, a2 = _cross(w0, w1, w2, S[i, 0], S[i, 1], S[i, 2])
        b0, b1, b2 = _cross(w0, w1, w2, S[i, 3], S[i, 4], S[i, 5])
        e0, e1, e2 = _cross(v0, v1, v2, S[i, 0], S[i, 1], S[i, 2])
        out_Ctdq[i] = (a0 * H[i, 0] + a1 * H[i, 1] + a2 * H[i, 2]
                       + (b0 + e0) * H[i, 3] + (b1 + e1) * H[i, 4] + (b2 + e2) * H[i, 5])


@jit
def chain_terms(q, dq, R_pl, p_pl, axis, mass, com, I_com, T_last_flange, gravity, T_ff,
                out_T_flange, out_T_frame, out_J, out_M, out_Ctdq, out_g, dynamics):
    """`chain_kinematics`, then (``dynamics``) `chain_dynamics`, in one call."""
    n = q.shape[0]
    R = np.empty((n, 3, 3))
    p = np.empty((n, 3))
    chain_kinematics(q, R_pl, p_pl, axis, T_last_flange, T_ff, R, p, out_T_flange, out_T_frame,
                     out_J)
    if dynamics:
        chain_dynamics(q, dq, R, p, axis, mass, com, I_com, gravity, out_M, out_Ctdq, out_g)
