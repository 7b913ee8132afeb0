"""Reconstruction errors against the simulator's ground truth (metrics only: nothing here feeds
the pipeline)."""

from __future__ import annotations

import numpy as np

from peghole_cli.scene.workpiece import hole_positions, make_profile, top_mesh
from peghole_cli.vision import calibration as cal


def true_profile_polyline(config) -> np.ndarray:
    """(M, 2) (x, z) vertices of the rendered top surface's profile in the workpiece frame."""
    wcfg = config.scene.workpiece
    prof = make_profile(wcfg)
    verts, _, _ = top_mesh(prof, hole_positions(wcfg, prof), wcfg.width_m)
    return verts[: len(verts) // 2][:, [0, 2]]


def distance_to_profile(p_w: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance (+ above) of workpiece-frame points to the extruded profile polyline."""
    a, b = poly[:-1], poly[1:]
    q = p_w[:, [0, 2]]
    out = np.full(len(q), np.inf)
    sign = np.ones(len(q))
    for i in range(0, len(q), 20000):
        qq = q[i : i + 20000, None, :]
        ab = b - a
        t = np.clip(((qq - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
        foot = a + t[..., None] * ab
        d = np.linalg.norm(qq - foot, axis=-1)
        j = np.argmin(d, axis=1)
        out[i : i + 20000] = d[np.arange(len(j)), j]
        nrm = np.column_stack([-ab[j, 1], ab[j, 0]])
        sign[i : i + 20000] = np.sign(((qq[:, 0] - foot[np.arange(len(j)), j]) * nrm).sum(-1))
    return out * sign


def ground_truth_metrics(config, gt, views, clouds, xyz0) -> dict:
    """Distance of the reconstruction to the true top surface (metrics only): each view's cloud
    through its TRUE camera pose (flange pose x true mount), and the merged cloud through view
    0's true camera pose."""
    poly = true_profile_polyline(config)
    half_w = 0.5 * config.scene.workpiece.width_m
    T_w_b = cal.inv(gt.T_base_workpiece)

    def errors(p_cam, T_base_cam):
        p_w = cal.transform(T_w_b @ T_base_cam, p_cam)
        on = np.abs(p_w[:, 1]) <= half_w
        return distance_to_profile(p_w[on], poly)

    per_view = [errors(c.xyz[c.valid], v.T_base_flange @ gt.T_flange_camera)
                for c, v in zip(clouds, views, strict=False)]
    d = errors(xyz0, views[0].T_base_flange @ gt.T_flange_camera)
    ok = np.abs(d) < 2e-3  # beyond 2 mm it is a mismatch, counted apart
    return {
        "reconstruction_error_mm_rms": float(np.sqrt(np.mean(d[ok] ** 2)) * 1e3),
        "reconstruction_error_mm_mean": float(np.mean(d[ok]) * 1e3),
        "reconstruction_error_mm_p95": float(np.percentile(np.abs(d[ok]), 95) * 1e3),
        "reconstruction_outlier_fraction": float(1.0 - ok.mean()) if len(d) else 0.0,
        "reconstruction_error_mm_rms_per_view": [
            float(np.sqrt(np.mean(e[np.abs(e) < 2e-3] ** 2)) * 1e3) for e in per_view],
    }
