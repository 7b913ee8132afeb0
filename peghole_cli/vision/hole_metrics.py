"""Localisation errors against the simulator's ground truth (metrics only: nothing here feeds
the pipeline)."""

from __future__ import annotations

import numpy as np

from peghole_cli.vision import calibration as cal
from peghole_cli.vision.localize import angle_deg

MATCH_RADIUS_M = 0.01
"""An estimated hole within this of a true one is that hole."""


def match_true(p_est: np.ndarray, p_true: np.ndarray, radius: float) -> list[int | None]:
    """Greedy one-to-one nearest matching; ``None`` for an estimate with no true hole near."""
    pairs = sorted((float(np.linalg.norm(p - q)), i, j) for i, p in enumerate(p_est)
                   for j, q in enumerate(p_true))
    out: list[int | None] = [None] * len(p_est)
    used = set()
    for d, i, j in pairs:
        if d <= radius and out[i] is None and j not in used:
            out[i] = j
            used.add(j)
    return out


def _errors_mm(p, p_true, a_true) -> tuple[float, float]:
    """(3-D error, error across the true axis) [mm]; NaN where the estimate is missing."""
    e = np.asarray(p, float) - p_true
    return float(np.linalg.norm(e) * 1e3), float(np.linalg.norm(e - a_true * (e @ a_true)) * 1e3)


def ground_truth_metrics(gt, records: list[dict], T_base_flange0: np.ndarray) -> dict:
    """Per estimated hole: 3-D, lateral (across the true axis) and axis errors against the
    nearest true hole (metrics only).  ``*_cam0`` errors use view 0's TRUE camera pose, so they
    leave out the hand-eye calibration; ``*_triangulation`` are of the triangulated centres."""
    T_true = np.array([h.T_base_hole for h in gt.holes])
    p_true, a_true = T_true[:, :3, 3], T_true[:, :3, 2]
    p_est = np.array([r["p_base_m"] for r in records]).reshape(-1, 3)
    match = match_true(p_est, p_true, MATCH_RADIUS_M)
    T_b0_true = T_base_flange0 @ gt.T_flange_camera
    lists: list[list[float | None]] = [[] for _ in range(9)]
    pos, lat, ax, pos_tri, lat_tri, pos_c0, lat_c0, pos_ray, pos_rim = lists
    for r, j in zip(records, match, strict=False):
        if j is None:
            for lst in (pos, lat, ax, pos_tri, lat_tri, pos_c0, lat_c0, pos_ray, pos_rim):
                lst.append(None)
            continue
        e3, el = _errors_mm(r["p_base_m"], p_true[j], a_true[j])
        pos.append(e3)
        lat.append(el)
        ax.append(angle_deg(r["a_base"], a_true[j]))
        e3, el = _errors_mm(r["p_base_m_triangulated"], p_true[j], a_true[j])
        pos_tri.append(e3)
        lat_tri.append(el)
        e3, el = _errors_mm(cal.transform(T_b0_true, np.asarray(r["p_cam0_m"])[None])[0],
                            p_true[j], a_true[j])
        pos_c0.append(e3)
        lat_c0.append(el)
        pos_ray.append(_errors_mm(r["p_base_m_rays"], p_true[j], a_true[j])[0]
                       if "p_base_m_rays" in r else None)
        pos_rim.append(_errors_mm(r["p_base_m_rim"], p_true[j], a_true[j])[0]
                       if r.get("p_base_m_rim") is not None else None)
    found = {j for j in match if j is not None}
    return {
        "hole_position_error_mm": pos, "hole_lateral_error_mm": lat, "hole_axis_error_deg": ax,
        "hole_position_error_mm_triangulation": pos_tri,
        "hole_lateral_error_mm_triangulation": lat_tri,
        "hole_position_error_mm_centroid_rays": pos_ray,
        "hole_position_error_mm_rim_fit": pos_rim,
        "hole_position_error_mm_true_camera": pos_c0,
        "hole_lateral_error_mm_true_camera": lat_c0,
        "hole_true_index": match,
        "hole_id_is_true_index": [r.get("id") == j for r, j in zip(records, match, strict=True)
                                  if j is not None],
        "n_holes_true": len(p_true),
        "unmatched_true_holes": [j for j in range(len(p_true)) if j not in found],
        "unmatched_estimated_holes": [r["index"] for r, j in zip(records, match, strict=False)
                                      if j is None],
    }
