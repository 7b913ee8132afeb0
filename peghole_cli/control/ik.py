"""Inverse kinematics by damped least squares on `PandaModel` (for viewpoints and set-up moves).

Not the paper's task-priority CLIK of eqs. (6)-(8) (that lives with the approach stage): a plain
position + orientation solver used to find joint configurations for scan and calibration views.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole_cli.control.model import PandaModel


@dataclass(frozen=True)
class IkResult:
    q: np.ndarray
    converged: bool
    position_error_m: float
    rotation_error_rad: float
    iterations: int


def pose_error(T_base_target: np.ndarray, T_base_frame: np.ndarray) -> np.ndarray:
    """6-vector [p_t - p; theta*axis of R_t R^T] in the base frame."""
    e_p = T_base_target[:3, 3] - T_base_frame[:3, 3]
    R_err = T_base_target[:3, :3] @ T_base_frame[:3, :3].T
    cos = np.clip((np.trace(R_err) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    w = np.array([R_err[2, 1] - R_err[1, 2], R_err[0, 2] - R_err[2, 0], R_err[1, 0] - R_err[0, 1]])
    if angle < 1e-9:
        e_r = 0.5 * w
    elif np.pi - angle < 1e-6:
        # Rotation by ~pi: axis from the symmetric part.
        A = (R_err + np.eye(3)) / 2.0
        axis = A[:, int(np.argmax(np.diag(A)))]
        e_r = angle * axis / np.linalg.norm(axis)
    else:
        e_r = angle * w / (2.0 * np.sin(angle))
    return np.concatenate([e_p, e_r])


def ik(model: PandaModel, T_base_target: np.ndarray, q0: np.ndarray,
       T_flange_frame: np.ndarray | None = None, *, tol_m: float = 1e-5, tol_rad: float = 1e-4,
       max_iterations: int = 300, damping: float = 1e-2, max_step_rad: float = 0.2,
       null_gain: float = 0.05, limit_margin_rad: float = 0.05) -> IkResult:
    """Joint positions putting a flange-attached frame at ``T_base_target``.

    Damped least squares ``dq = J^T (J J^T + lambda^2 I)^-1 e`` with a weak null-space pull back to
    ``q0`` (so the solution stays near the start configuration), clamped to the joint limits.
    """
    T_ff = np.eye(4) if T_flange_frame is None else np.asarray(T_flange_frame)
    q0 = np.asarray(q0, dtype=float)
    q = model.clamp_to_limits(q0.copy(), limit_margin_rad)
    e = pose_error(T_base_target, model.fk(q, T_ff))
    it = 0
    for it in range(1, max_iterations + 1):  # noqa: B007  (the count is reported)
        if np.linalg.norm(e[:3]) < tol_m and np.linalg.norm(e[3:]) < tol_rad:
            break
        J = model.jacobian(q, T_ff)
        JJt = J @ J.T + damping**2 * np.eye(6)
        J_pinv = J.T @ np.linalg.inv(JJt)
        # Exact projector for the null-space pull: the damped one would bias the solution.
        N = np.eye(7) - np.linalg.pinv(J, rcond=1e-4) @ J
        step = J_pinv @ e + null_gain * N @ (q0 - q)
        scale = max(1.0, np.abs(step).max() / max_step_rad)
        q = model.clamp_to_limits(q + step / scale, limit_margin_rad)
        e = pose_error(T_base_target, model.fk(q, T_ff))
    ok = bool(np.linalg.norm(e[:3]) < tol_m and np.linalg.norm(e[3:]) < tol_rad)
    return IkResult(q, ok, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:])), it)
