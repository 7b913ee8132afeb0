"""Admittance filter at the peg tip (paper §III-D, eqs. (13)-(14)).

Pose vector ``x = [p; phi]`` of Σp in a constant task frame: p in the (estimated) hole frame
(so Table I's z, the stiff axis, is the hole axis), phi the XYZ Euler angles (roll, pitch, yaw
about fixed axes: ``R = Rz(phi3) Ry(phi2) Rx(phi1)``) of the peg orientation relative to its
orientation at the start of the insertion.  The desired orientation is constant (phi_d = 0), far
from the Euler singularity at pitch = ±90°.

Two details differ in notation from the paper, not in intent:
  - Eq. (13) with ``Delta x = x_d - x_r`` must yield to the wrench the peg EXERTS on the
    environment (Siciliano et al.'s convention); ``h_hat`` of eq. (12) is the wrench the
    environment exerts on the peg, so the filter's input is ``-T_A^T h_hat``: at rest
    ``x_r = x_d + K_p^-1 T_A^T h_hat``, the reference gives way to the contact.
  - With ``w = T(phi) dphi/dt`` and ``T_A = diag(I, T(phi))``, the analytic-space wrench is
    ``T_A^T h = [f; T^T mu]`` and the analytic Jacobian ``T_A^-1 J`` (eq. (14)-(15) print
    T_A^T = diag(I, T) and T_A J, the transposes/inverses of these; we implement the consistent
    pair).

The equations are `_kernels.admittance_step`, `analytic_wrench`, `euler_xyz` and
`euler_rate_matrix`; this module computes the filter's discretisation and wraps them for numpy.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import expm

from peghole_cli.control import _kernels as K
from peghole_cli.geometry import rpy_matrix


def euler_xyz(R: np.ndarray) -> np.ndarray:
    """phi = (roll, pitch, yaw) with ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return K.euler_xyz(np.ascontiguousarray(R, dtype=float))


def euler_xyz_matrix(phi: np.ndarray) -> np.ndarray:
    """R(phi) = Rz(yaw) Ry(pitch) Rx(roll): the inverse of `euler_xyz`."""
    return rpy_matrix(np.asarray(phi, dtype=float))


def euler_rate_matrix(phi: np.ndarray) -> np.ndarray:
    """T(phi) of eq. (14): ``w = T(phi) dphi/dt`` (w in the reference frame of the angles)."""
    return K.euler_rate_matrix(np.asarray(phi, dtype=float))


def analytic_wrench(h: np.ndarray, T_phi: np.ndarray) -> np.ndarray:
    """Eq. (14) applied to a wrench: ``T_A^T(phi) h = [f; T(phi)^T mu]``."""
    return K.analytic_wrench(np.asarray(h, dtype=float), np.ascontiguousarray(T_phi, dtype=float))


def zoh_coefficients(M_p: ArrayLike, D_p: ArrayLike, K_p: ArrayLike,
                     dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation of ``m a + d v + k x = u`` per axis: the rows
    ``a = [Phi_00, Phi_01, Gamma_0]`` and ``b = [Phi_10, Phi_11, Gamma_1]`` of
    ``expm([[0, 1, 0], [-k/m, -d/m, 1/m], [0, 0, 0]] dt)``, each (3, 6) (one column per axis),
    for `_kernels.admittance_step`."""
    m_, d_, k_ = (np.asarray(v, dtype=float) for v in (M_p, D_p, K_p))
    if np.any(m_ <= 0) or np.any(d_ < 0) or np.any(k_ < 0):
        raise ValueError("M_p must be positive, D_p and K_p non-negative")
    G = np.stack([expm(np.array([[0.0, 1.0, 0.0], [-k / m, -d / m, 1.0 / m], [0.0, 0.0, 0.0]])
                       * dt_s)[:2, :] for m, d, k in zip(m_, d_, k_, strict=True)])
    return np.ascontiguousarray(G[:, 0, :].T), np.ascontiguousarray(G[:, 1, :].T)


def admittance_response(u: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """``Dx`` (n, 6) of eq. (13) from rest, driven by the input sequence ``u`` (n, 6) (held over
    each period): `_kernels.admittance_step` run over a sequence."""
    dx, ddx = np.zeros(6), np.zeros(6)
    out = np.empty((len(u), 6))
    for i, ui in enumerate(np.asarray(u, dtype=float)):
        K.admittance_step(a, b, dx, ddx, ui)
        out[i] = dx
    return out
