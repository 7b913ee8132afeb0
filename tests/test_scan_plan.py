"""The scan plan against the truth: every hole seen by both imagers of >= 2 views for random
placements inside the uncertainty (true hole centres projected through the planned cameras)."""

from __future__ import annotations

import numpy as np
import pytest

from peghole_cli.config import Config
from peghole_cli.control.model import PandaModel
from peghole_cli.planning.views import ScanPlanError, plan_scan
from peghole_cli.scene.tool import T_left_right, nominal_T_flange_camera
from peghole_cli.scene.workpiece import hole_positions, make_profile
from peghole_cli.scene.world import sample_T_base_workpiece
from peghole_cli.vision.viewpoints import PinholeView, footprint_overlap, visibility


def _view(cfg: Config) -> PinholeView:
    c = cfg.camera
    K = np.array([[c.fx_px, 0.0, (c.width_px - 1) / 2], [0.0, c.fy_px, (c.height_px - 1) / 2],
                  [0.0, 0.0, 1.0]])
    return PinholeView(K, c.width_px, c.height_px, T_left_right(c))


@pytest.fixture(scope="module")
def planned():
    cfg = Config()
    model = PandaModel.from_config(cfg)
    X = nominal_T_flange_camera(cfg.camera)
    plan = plan_scan(cfg, model, _view(cfg), X, np.array(cfg.robot.q_home_rad))
    return cfg, model, X, plan


def true_hole_centres(cfg: Config, T_base_workpiece: np.ndarray) -> np.ndarray:
    prof = make_profile(cfg.scene.workpiece)
    T_w_h = [prof.T_workpiece_surface(s, y) for s, y in hole_positions(cfg.scene.workpiece, prof)]
    return np.array([(T_base_workpiece @ T)[:3, 3] for T in T_w_h])


def test_every_hole_is_seen_in_two_views_for_20_random_placements(planned):
    cfg, _, _, plan = planned
    rng = np.random.default_rng(2020)
    view = _view(cfg)
    for _ in range(20):
        T_bw = sample_T_base_workpiece(cfg.scene.placement, cfg.scene.table_height_m, rng)
        seen = visibility(view, plan.T_base_cams, true_hole_centres(cfg, T_bw),
                          cfg.scan.image_margin_px)
        assert seen.sum(axis=0).min() >= 2, (T_bw, seen)


def test_the_placement_extremes_too(planned):
    cfg, _, _, plan = planned
    pl = cfg.scene.placement
    view = _view(cfg)
    u, a = pl.uncertainty_xy_m, pl.uncertainty_yaw_deg
    for dx in (-u, u):
        for dy in (-u, u):
            for dyaw in (-a, a):
                p = cfg.model_copy(deep=True)
                p.scene.placement.nominal_xyz_m = (pl.nominal_xyz_m[0] + dx,
                                                   pl.nominal_xyz_m[1] + dy, 0.0)
                p.scene.placement.nominal_yaw_deg = pl.nominal_yaw_deg + dyaw
                p.scene.placement.uncertainty_xy_m = 0.0
                p.scene.placement.uncertainty_yaw_deg = 0.0
                T_bw = sample_T_base_workpiece(p.scene.placement, 0.0, np.random.default_rng(0))
                seen = visibility(view, plan.T_base_cams, true_hole_centres(cfg, T_bw),
                                  cfg.scan.image_margin_px)
                assert seen.sum(axis=0).min() >= 2


def test_plan_is_reachable_contiguous_and_overlapping(planned):
    cfg, model, X, plan = planned
    assert len(plan.q) == cfg.scan.n_views == 4
    for T, q in zip(plan.T_base_cams, plan.q, strict=False):
        assert np.allclose(model.fk(q, X), T, atol=1e-4)
        assert np.all(q > model.q_min_rad) and np.all(q < model.q_max_rad)
        d = np.linalg.norm(T[:3, 3] - plan.aim_base_m)
        assert d == pytest.approx(cfg.scan.stand_off_m, abs=1e-6)
    view = _view(cfg)
    for a, b in zip(plan.T_base_cams, plan.T_base_cams[1:], strict=False):
        assert footprint_overlap(view, a, b, float(plan.aim_base_m[2])) >= cfg.scan.min_overlap
    assert plan.worst_case_min_views >= 1


def test_plan_is_deterministic(planned):
    cfg, model, X, plan = planned
    again = plan_scan(cfg, model, _view(cfg), X, np.array(cfg.robot.q_home_rad))
    assert all(np.array_equal(a, b) for a, b in zip(plan.q, again.q, strict=False))


def test_a_plan_that_cannot_cover_the_part_is_an_error():
    cfg = Config()
    cfg.scan.stand_off_m = 0.12
    cfg.scan.adapt = False  # with the search on, a larger stand-off would be planned
    model = PandaModel.from_config(cfg)
    with pytest.raises(ScanPlanError, match="field of view is the limit|reachable"):
        plan_scan(cfg, model, _view(cfg), nominal_T_flange_camera(cfg.camera),
                  np.array(cfg.robot.q_home_rad))


def test_an_unreachable_workpiece_is_an_error():
    cfg = Config()
    cfg.scene.placement.nominal_xyz_m = (1.6, 0.0, 0.0)
    model = PandaModel.from_config(cfg)
    with pytest.raises(ScanPlanError, match="reachable"):
        plan_scan(cfg, model, _view(cfg), nominal_T_flange_camera(cfg.camera),
                  np.array(cfg.robot.q_home_rad))
