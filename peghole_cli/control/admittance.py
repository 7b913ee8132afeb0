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
"""

from __future__ import annotations

import numpy as np
from scipy.linalg import expm

from peghole_cli.control import _kernels as K


def euler_xyz(R: np.ndarray) -> np.ndarray:
    """phi = (roll, pitch, yaw) with ``R = Rz(yaw) Ry(pitch) Rx(roll)``."""
    return K.euler_xyz(np.ascontiguousarray(R, dtype=float))


def euler_xyz_matrix(phi: np.ndarray) -> np.ndarray:
    """R(phi) = Rz(yaw) Ry(pitch) Rx(roll)."""
    cr, sr = np.cos(phi[0]), np.sin(phi[0])
    cp, sp = np.cos(phi[1]), np.sin(phi[1])
    cy, sy = np.cos(phi[2]), np.sin(phi[2])
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def euler_rate_matrix(phi: np.ndarray) -> np.ndarray:
    """T(phi) of eq. (14): ``w = T(phi) dphi/dt`` (w in the reference frame of the angles)."""
    return K.euler_rate_matrix(np.asarray(phi, dtype=float))


def analytic_wrench(h: np.ndarray, T_phi: np.ndarray) -> np.ndarray:
    """Eq. (14) applied to a wrench: ``T_A^T(phi) h = [f; T(phi)^T mu]``."""
    out = np.empty(6)
    out[:3] = h[:3]
    out[3:] = T_phi.T @ h[3:]
    return out


def _zoh(m: float, d: float, k: float, dt_s: float) -> np.ndarray:
    """Exact zero-order-hold discretisation of ``m a + d v + k x = u``: 2x3 [Phi | Gamma]."""
    A = np.array([[0.0, 1.0, 0.0], [-k / m, -d / m, 1.0 / m], [0.0, 0.0, 0.0]])
    return expm(A * dt_s)[:2, :]


class AdmittanceFilter:
    """Eq. (13) ``M_p dd(Dx) + D_p d(Dx) + K_p Dx = -T_A^T h_hat`` with ``Dx = x_d - x_r``.

    Integrated exactly per axis (zero-order hold on the wrench over each period), so it is stable
    and accurate for any period.  ``step(h_A)`` takes the analytic wrench ON the peg,
    ``T_A^T h_hat`` (6,), and returns ``(Dx, dDx)``.
    """

    def __init__(self, M_p: np.ndarray, D_p: np.ndarray, K_p: np.ndarray, dt_s: float = 1e-3):
        M_p, D_p, K_p = (np.asarray(v, dtype=float) for v in (M_p, D_p, K_p))
        if np.any(M_p <= 0) or np.any(D_p < 0) or np.any(K_p < 0):
            raise ValueError("M_p must be positive, D_p and K_p non-negative")
        self.M_p, self.D_p, self.K_p, self.dt_s = M_p, D_p, K_p, dt_s
        G = np.stack([_zoh(m, d, k, dt_s) for m, d, k in zip(M_p, D_p, K_p)])  # (6, 2, 3)
        self._a = G[:, 0, 0].copy(), G[:, 0, 1].copy(), G[:, 0, 2].copy()
        self._b = G[:, 1, 0].copy(), G[:, 1, 1].copy(), G[:, 1, 2].copy()
        self.dx = np.zeros(6)
        self.ddx = np.zeros(6)

    def reset(self) -> None:
        self.dx[:] = 0.0
        self.ddx[:] = 0.0

    def step(self, h_A: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        u = -h_A
        a0, a1, a2 = self._a
        b0, b1, b2 = self._b
        dx = a0 * self.dx + a1 * self.ddx + a2 * u
        self.ddx = b0 * self.dx + b1 * self.ddx + b2 * u
        self.dx = dx
        return self.dx, self.ddx


def reference_pose(x_d: np.ndarray, dx_d: np.ndarray, delta_x: np.ndarray,
                   delta_dx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """x_r = x_d - Dx and its rate (the definition below eq. (13))."""
    return x_d - delta_x, dx_d - delta_dx
