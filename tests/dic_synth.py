"""Small synthetic DIC scenes shared by the tests/test_dic_*.py modules."""

from __future__ import annotations

import numpy as np

from peghole_cli.dic import synth

SHAPE = (200, 200)


def pattern(seed: int = 1, extent=(-50, -50, 250, 250)):
    return synth.make_pattern(extent, radius=2.5, edge_sigma=0.7, black=15, white=240, seed=seed)


def pair(forward=None, *, noise=2.0, seed=1, shape=SHAPE, pat=None):
    """(reference, target) with the target the reference deformed by ``forward`` (a map of
    reference coordinates to target coordinates, inverted numerically)."""
    pat = pattern(seed) if pat is None else pat
    ref = synth.render_2d(pat, shape, noise_sigma=noise, seed=seed)
    inv = None
    if forward is not None:

        def inv(x, y):
            return synth.invert_map(forward, x, y)

    tgt = synth.render_2d(pat, shape, inv, noise_sigma=noise, seed=seed + 100)
    return ref, tgt


def small_rig(width=480, height=360, f_px=400.0):
    return synth.d435_like_rig(width, height, f_px, 0.05)


def rot_y(deg):
    a = np.radians(deg)
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def render_stereo(surface, rig, T_world_left, *, seed=0, pat=None):
    """(left, right, left_mask) of ``surface`` seen by the rig with its left camera at
    ``T_world_left``."""
    pat = (
        synth.make_pattern((-200, -200, 200, 200), radius=1.1, edge_sigma=0.3, black=15,
                           white=240, seed=3)
        if pat is None else pat
    )  # fmt: skip
    T_left_right = np.linalg.inv(rig.right_from_left.T)
    T_world_right = T_world_left @ T_left_right
    left, mask = synth.render_view(surface, pat, rig.left, T_world_left, seed=seed,
                                   return_mask=True)  # fmt: skip
    right = synth.render_view(surface, pat, rig.right, T_world_right, seed=seed + 1)
    return left, right, mask


def true_right(surface, rig, T_world_left, uv_left):
    """Exact right-image pixels of left pixels ``uv_left`` on ``surface`` (NaN: no hit)."""
    uv = np.asarray(uv_left, float).reshape(-1, 2)
    K = rig.left
    d_cam = np.column_stack([(uv[:, 0] - K.ppx) / K.fx, (uv[:, 1] - K.ppy) / K.fy,
                             np.ones(len(uv))])  # fmt: skip
    R, o = T_world_left[:3, :3], T_world_left[:3, 3]
    t, _, _ = surface.intersect(o, d_cam @ R.T)
    hit = np.isfinite(t) & (t > 0)
    p_left = d_cam * np.where(hit, t, np.nan)[:, None]  # ray directions have unit z in the cam
    p_right = p_left @ rig.right_from_left.R_to_from.T + rig.right_from_left.t_to_from_m
    Kr = rig.right
    return np.column_stack([Kr.fx * p_right[:, 0] / p_right[:, 2] + Kr.ppx,
                            Kr.fy * p_right[:, 1] / p_right[:, 2] + Kr.ppy])  # fmt: skip
