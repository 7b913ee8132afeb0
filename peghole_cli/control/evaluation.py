"""Metrics of the approach and the insertion (from the controllers' logs; in simulation against
ground truth).  Nothing here is read by a controller."""

from __future__ import annotations

import numpy as np

from peghole_cli.control import _kernels as K
from peghole_cli.control.admittance import euler_xyz_matrix
from peghole_cli.control.chain import SerialChain, chain_terms
from peghole_cli.control.clik import alignment_error
from peghole_cli.control.model import PandaModel
from peghole_cli.control.observer import WRENCH_DAMPING
from peghole_cli.interfaces import GroundTruth


def matching_true_hole(gt: GroundTruth, T_base_hole_est: np.ndarray) -> np.ndarray:
    """The true hole frame nearest the estimated one.  Not ``gt.holes[target]``: the estimated
    holes are numbered in their own sorted order, which a spurious or a missed hole shifts against
    the true one."""
    d = [np.linalg.norm(h.T_base_hole[:3, 3] - T_base_hole_est[:3, 3]) for h in gt.holes]
    return gt.holes[int(np.argmin(d))].T_base_hole


def approach_true_errors(gt: GroundTruth, T_base_hole_est: np.ndarray, O_T_EE: np.ndarray,
                         delta1_m: float) -> dict[str, float]:
    """True tip vs the true P1, true a_p vs the true -a_h (of the true hole nearest the target)."""
    T_h = matching_true_hole(gt, T_base_hole_est)
    T_tip = O_T_EE @ gt.T_flange_pegtip
    P1 = T_h[:3, 3] + delta1_m * T_h[:3, 2]
    return {"alignment_error_sq_true": alignment_error(-T_h[:3, 2], T_tip[:3, 2]),
            "position_error_mm_true": float(np.linalg.norm(T_tip[:3, 3] - P1) * 1e3)}


def insertion_sigma1(phi_log: np.ndarray, R0: np.ndarray, a_insert: np.ndarray) -> np.ndarray:
    """sigma1 (eq. 6) during the insertion from the logged Euler angles (a_p = R0 R(phi) e_z)."""
    out = np.empty(len(phi_log))
    for i, phi in enumerate(phi_log):
        out[i] = alignment_error(a_insert, R0 @ euler_xyz_matrix(phi)[:, 2])
    return out


def eq11_reference(model: PandaModel, T_fp: np.ndarray, q_log: np.ndarray, h_true: np.ndarray,
                   K_o: np.ndarray, dt_s: float = 1e-3) -> np.ndarray:
    """What an ideal observer would estimate: tau_e = J^T h_true through eq. (11)'s first-order
    lag (exact per sample), mapped back by eq. (12).  Separates the observer's designed lag from
    its errors."""
    chain = SerialChain.from_pinocchio(model.model, model.flange_id)
    T_ff = np.ascontiguousarray(T_fp, dtype=float)
    T_fl, T_tip, J = np.eye(4), np.eye(4), np.zeros((6, 7))
    M, Ctdq, g, z = np.zeros((7, 7)), np.zeros(7), np.zeros(7), np.zeros(7)
    decay = np.exp(-np.asarray(K_o, dtype=float) * dt_s)
    r = np.zeros(7)
    out = np.zeros_like(h_true)
    for i, (q, h) in enumerate(zip(q_log, h_true, strict=True)):
        chain_terms(np.asarray(q, dtype=float), z, chain.R_pl, chain.p_pl, chain.axis,
                    chain.mass, chain.com, chain.I_com, chain.T_last_flange, chain.gravity, T_ff,
                    T_fl, T_tip, J, M, Ctdq, g, False)
        tau_e = J.T @ h
        out[i] = K.wrench_estimate(J, r, WRENCH_DAMPING**2)
        r = tau_e + (r - tau_e) * decay
    return out


def rms(e: np.ndarray) -> float:
    """Root mean square of the norms of the rows of ``e``."""
    return float(np.sqrt(np.mean(np.sum(e * e, axis=1)))) if len(e) else 0.0
