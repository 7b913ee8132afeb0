"""Small linear-algebra kernels of the controllers: skew matrix, damped pseudo-inverses."""

from __future__ import annotations

import numpy as np


def skew(v: np.ndarray) -> np.ndarray:
    """S(v): ``S(v) w = v x w`` (Siciliano et al., pp. 106-107)."""
    return np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])


def damped_pinv(A: np.ndarray, damping: float = 1e-3, threshold: float | None = None) -> np.ndarray:
    """Right pseudo-inverse ``A^T (A A^T + lambda^2 I)^-1`` of a wide matrix, damped near singularity.

    With ``threshold`` (on the smallest singular value), the damping fades in only below it
    (Nakamura's variable damping: ``lambda^2 = (1 - (s_min/threshold)^2) damping^2``), so that the
    inverse is exact away from singularities; without it the damping is always ``damping``.
    """
    m = A.shape[0]
    AAt = A @ A.T
    lam2 = damping * damping
    if threshold is not None:
        s_min = float(np.sqrt(max(np.linalg.eigvalsh(AAt)[0], 0.0))) if m > 1 else float(np.sqrt(AAt[0, 0]))
        lam2 = 0.0 if s_min >= threshold else (1.0 - (s_min / threshold) ** 2) * lam2
    if m == 1:
        return A.T / (AAt[0, 0] + lam2)
    return A.T @ np.linalg.solve(AAt + lam2 * np.eye(m), np.eye(m))


def damped_pinv_transpose(A: np.ndarray, damping: float = 1e-3) -> np.ndarray:
    """``(A^+)^T = (A A^T + lambda^2 I)^-1 A`` for a wide matrix (maps joint torques to a wrench)."""
    m = A.shape[0]
    return np.linalg.solve(A @ A.T + damping * damping * np.eye(m), A)
