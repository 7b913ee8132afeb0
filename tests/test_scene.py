"""The backend-neutral scene: workpiece geometry, speckle, target, placement, seeding."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from peghole_cli.config import Config, PegConfig, PlacementConfig, TargetConfig, WorkpieceConfig
from peghole_cli.scene.peg import peg_vertices_pegtip
from peghole_cli.scene.target import checker_texture, make_target, placed_T_base_target
from peghole_cli.scene.tool import nominal_T_flange_camera, nominal_T_flange_pegtip
from peghole_cli.scene.workpiece import N_RING, make_workpiece
from peghole_cli.scene.world import build_scene, sample_T_base_workpiece, speckle_radius_m


@pytest.fixture(scope="module")
def workpiece():
    return make_workpiece(WorkpieceConfig(), 0.94e-3, np.random.default_rng(0))


def _inside_any_box(p_w: np.ndarray, boxes) -> np.ndarray:
    """(N,) bool: whether each point of ``p_w`` (N, 3) lies strictly inside one of ``boxes``."""
    P = np.column_stack([p_w, np.ones(len(p_w))])
    inside = np.zeros(len(p_w), dtype=bool)
    for box in boxes:
        p = P @ np.linalg.inv(box.T_workpiece_box).T
        inside |= np.all(np.abs(p[:, :3]) < box.half_size_m - 1e-9, axis=1)
    return inside


def test_hole_frames_are_on_the_surface_with_normal_axes(workpiece):
    prof = workpiece.profile
    tilts = []
    for (s, _y), T in zip(workpiece.hole_s_y_m, workpiece.T_workpiece_hole):
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-12)
        np.testing.assert_allclose(T[[0, 2], 3], prof.point(s), atol=1e-12)
        # Normal: perpendicular to the profile tangent (finite difference).
        t = prof.point(s + 1e-6) - prof.point(s - 1e-6)
        assert abs(T[[0, 2], 2] @ t) < 1e-9
        tilts.append(np.degrees(np.arccos(T[2, 2])))
    assert len(set(np.round(tilts, 3))) >= 3  # flat, bent and tilted holes


def test_holes_are_free_and_the_rim_is_solid(workpiece):
    """No collision box reaches into the Ø12.4 hole; just outside it the sheet is solid."""
    R = workpiece.hole_radius_m
    t = workpiece.config.thickness_m
    ang = np.linspace(0, 2 * np.pi, 97)
    for T in workpiece.T_workpiece_hole:
        for depth in (0.2 * t, 0.8 * t):
            for r, solid in ((R - 1e-5, False), (R + 3e-4, True), (R + 4e-3, True)):
                pts = np.array([(T @ np.r_[r * np.cos(a), r * np.sin(a), -depth, 1.0])[:3]
                                for a in ang])
                hit = _inside_any_box(pts, workpiece.boxes)
                assert hit.all() if solid else not hit.any()


def test_ring_inner_faces_are_tangent_to_the_hole(workpiece):
    R = workpiece.hole_radius_m
    ring = workpiece.boxes[-(2 + N_RING):-2]  # the last hole's ring, before the two legs
    T_h = workpiece.T_workpiece_hole[-1]
    for box in ring:
        T = np.linalg.inv(T_h) @ box.T_workpiece_box
        radial = T[:3, 0]
        inner = T[:3, 3] - box.half_size_m[0] * radial
        assert inner @ radial == pytest.approx(R, abs=1e-12)


def test_speckle_coverage_and_dark_holes(workpiece):
    tex = workpiece.texture
    cfg = workpiece.config
    assert abs((tex < 128).mean() - cfg.speckle_coverage) < 0.06
    px_per_m = tex.shape[1] / workpiece.profile.total_m
    for s, y in workpiece.hole_s_y_m:
        col, row = int(s * px_per_m), int((y + cfg.width_m / 2) * px_per_m)
        assert tex[row - 20:row + 20, col - 20:col + 20].max() < 20


def test_painted_holes_sit_on_the_geometric_holes_in_texture_coordinates(workpiece):
    """The texture is sampled with u = 0 at the left edge of column 0 (OpenGL), so the centroid of
    a painted hole, at pixel coordinate c, is at u = (c + 0.5) / cols: it must be s / S."""
    tex = workpiece.texture.astype(float)
    rows, cols = tex.shape
    S, W = workpiece.profile.total_m, workpiece.config.width_m
    r_px = workpiece.hole_radius_m / S * cols
    for s, y in workpiece.hole_s_y_m:
        cu, cv = s / S * cols, (y + W / 2) / W * rows
        j0, i0 = int(cu - 1.3 * r_px), int(cv - 1.3 * r_px)
        roi = tex[i0:i0 + int(2.6 * r_px), j0:j0 + int(2.6 * r_px)]
        # Hole (8) vs paper (235) or speckle ink (25): below 16 is more than half hole.
        dark = (roi < 16.0) & (np.hypot(*np.mgrid[0:roi.shape[0], 0:roi.shape[1]][::-1]
                                        - np.array([cu - j0, cv - i0])[:, None, None]) < r_px + 2)
        ii, jj = np.nonzero(dark)
        u_px, v_px = jj.mean() + j0 + 0.5, ii.mean() + i0 + 0.5
        assert abs(u_px - cu) < 0.15 and abs(v_px - cv) < 0.15, (u_px - cu, v_px - cv)


def test_speckle_size_images_to_the_configured_pixels():
    cfg = Config()
    r_px = speckle_radius_m(cfg) * cfg.camera.fx_px / cfg.scan.stand_off_m
    assert r_px == pytest.approx(cfg.scene.workpiece.speckle_radius_px)
    assert 3.0 <= 2 * r_px <= 5.0


def test_same_seed_same_world_different_seed_different_world():
    a, b, c = (build_scene(Config.model_validate({"scene": {"seed": s}})) for s in (4, 4, 5))
    np.testing.assert_array_equal(a.workpiece.texture, b.workpiece.texture)
    np.testing.assert_array_equal(a.T_base_workpiece, b.T_base_workpiece)
    assert not np.array_equal(a.workpiece.texture, c.workpiece.texture)
    assert not np.array_equal(a.T_base_workpiece, c.T_base_workpiece)


@settings(max_examples=50, deadline=None)
@given(seed=st.integers(0, 2**31 - 1))
def test_placement_stays_within_the_uncertainty(seed):
    cfg = PlacementConfig()
    T = sample_T_base_workpiece(cfg, 0.0, np.random.default_rng(seed))
    d = T[:3, 3] - np.array(cfg.nominal_xyz_m)
    assert np.all(np.abs(d[:2]) <= cfg.uncertainty_xy_m) and d[2] == 0.0
    yaw = np.degrees(np.arctan2(T[1, 0], T[0, 0]))
    assert abs(yaw - cfg.nominal_yaw_deg) <= cfg.uncertainty_yaw_deg + 1e-9
    np.testing.assert_allclose(T[:3, 2], [0, 0, 1], atol=1e-12)


def test_checkerboard_has_exact_squares():
    cfg = TargetConfig()
    tex = checker_texture(cfg)
    k = tex.shape[1] // (cfg.cols + 3)
    assert tex.shape == ((cfg.rows + 3) * k, (cfg.cols + 3) * k)
    centres = tex[k + k // 2::k, k + k // 2::k][: cfg.rows + 1, : cfg.cols + 1]
    a, b = np.meshgrid(np.arange(cfg.cols + 1), np.arange(cfg.rows + 1))
    np.testing.assert_array_equal(centres < 128, (a + b) % 2 == 0)
    assert len(np.unique(tex)) == 2  # no blur: crisp edges


def test_target_corners_follow_opencv_layout():
    cfg = TargetConfig()
    tg = make_target(cfg)
    assert tg.corners_target_m.shape == (cfg.rows * cfg.cols, 3)
    np.testing.assert_allclose(tg.corners_target_m[1] - tg.corners_target_m[0],
                               [cfg.square_m, 0, 0])
    T = placed_T_base_target(tg)
    centre = T @ np.r_[tg.centre_target_m, 1.0]
    np.testing.assert_allclose(centre[:3], cfg.xyz_m, atol=1e-12)


def test_nominal_tool_frames():
    cfg = Config()
    T_fp = nominal_T_flange_pegtip(cfg.scene.peg)
    np.testing.assert_allclose(T_fp[:3, 2], [0, 0, 1])  # a_p along the flange z
    T_fc = nominal_T_flange_camera(cfg.camera)
    assert T_fc[:3, 2] @ T_fp[:3, 2] > 0.99  # the camera looks along the peg
    assert np.linalg.norm(T_fc[:2, 3]) > 0.04  # beside it


def test_peg_mesh_is_never_thinner_than_the_peg():
    peg = PegConfig()
    v = peg_vertices_pegtip(peg)
    r = np.linalg.norm(v[:, :2], axis=1)
    assert r.max() < 0.5 * peg.diameter_m * 1.002
    # inradius of the polygon = nominal radius
    z = v[:, 2]
    assert r[z < -peg.chamfer_m].min() * np.cos(np.pi / 64) == pytest.approx(0.5 * peg.diameter_m)
    assert z.max() == 0.0 and r[z == 0.0].max() < 0.5 * peg.diameter_m - 0.9 * peg.chamfer_m
