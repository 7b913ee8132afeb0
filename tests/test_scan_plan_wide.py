"""The scan planner under a wide placement uncertainty (issue #20, item 2): ±80 mm / ±30° gets a
plan that covers it and that the arm reaches; where nothing reachable covers it, one line says
why and the CLI exits 2; the default config keeps its configured ring.

Coverage is checked here independently of the planner's own swept-set test: random placements
and the box's corners, the true hole centres and a fine CAD surface projected through the
planned cameras (`vision.viewpoints.visibility`), and the planned joint positions run through
forward kinematics."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from peghole_cli.config import Config
from peghole_cli.control.model import PandaModel
from peghole_cli.errors import UserError
from peghole_cli.planning.views import (
    Reacher,
    ScanPlanError,
    nominal_surface_workpiece,
    plan_scan,
)
from peghole_cli.scene.tool import T_left_right, nominal_T_flange_camera
from peghole_cli.scene.workpiece import hole_positions, make_profile
from peghole_cli.scene.world import nominal_T_base_workpiece, sample_T_base_workpiece
from peghole_cli.vision import calibration as cal
from peghole_cli.vision.viewpoints import (
    PinholeView,
    displaced,
    footprint_overlap,
    visibility,
)


def _view(cfg: Config) -> PinholeView:
    c = cfg.camera
    K = np.array([[c.fx_px, 0.0, (c.width_px - 1) / 2], [0.0, c.fy_px, (c.height_px - 1) / 2],
                  [0.0, 0.0, 1.0]])
    return PinholeView(K, c.width_px, c.height_px, T_left_right(c))


def _wide(**scan) -> Config:
    cfg = Config()
    cfg.scene.placement.uncertainty_xy_m = 0.08
    cfg.scene.placement.uncertainty_yaw_deg = 30.0
    for k, v in scan.items():
        setattr(cfg.scan, k, v)
    return cfg


def _plan(cfg: Config):
    model = PandaModel.from_config(cfg)
    return plan_scan(cfg, model, _view(cfg), nominal_T_flange_camera(cfg.camera),
                     np.array(cfg.robot.q_home_rad))


@pytest.fixture(scope="module")
def wide():
    cfg = _wide()
    return cfg, _plan(cfg)


def _placements(cfg: Config, n_random: int, seed: int) -> list[np.ndarray]:
    """Random placements inside the uncertainty and every corner of its box."""
    pl = cfg.scene.placement
    rng = np.random.default_rng(seed)
    out = [sample_T_base_workpiece(pl, cfg.scene.table_height_m, rng) for _ in range(n_random)]
    T_nom = nominal_T_base_workpiece(pl, cfg.scene.table_height_m)
    u, a = pl.uncertainty_xy_m, np.deg2rad(pl.uncertainty_yaw_deg)
    for dx in (-u, u):
        for dy in (-u, u):
            for da in (-a, a):
                out.append(displaced(T_nom, dx, dy, da))
    return out


def _hole_centres(cfg: Config, T_base_workpiece: np.ndarray) -> np.ndarray:
    prof = make_profile(cfg.scene.workpiece)
    T_w_h = [prof.T_workpiece_surface(s, y) for s, y in hole_positions(cfg.scene.workpiece, prof)]
    return np.array([(T_base_workpiece @ T)[:3, 3] for T in T_w_h])


def test_the_default_plan_is_the_configured_ring():
    cfg = Config()
    plan = _plan(cfg)
    assert not plan.adapted
    assert len(plan.rings) == 1 and plan.rings[0].n == cfg.scan.n_views
    assert plan.rings[0].stand_off_m == cfg.scan.stand_off_m
    assert plan.rings[0].aim_radius_m == 0.0


def test_the_configured_ring_does_not_cover_the_wide_uncertainty():
    """What issue #20 met: without the search the planner refuses, naming the field of view."""
    with pytest.raises(ScanPlanError, match=r"no plan of scan.n_views 4 .*field of view"):
        _plan(_wide(adapt=False))


def test_the_wide_uncertainty_gets_a_covering_plan(wide):
    cfg, plan = wide
    assert plan.adapted
    view = _view(cfg)
    margin = cfg.scan.image_margin_px
    p_w = nominal_surface_workpiece(cfg, n_s=41, n_y=17)  # finer than the planner's 10 mm
    for T_bw in _placements(cfg, 40, seed=20):
        holes = visibility(view, plan.T_base_cams, _hole_centres(cfg, T_bw), margin)
        assert holes.sum(axis=0).min() >= cfg.scan.min_hole_views
        surface = visibility(view, plan.T_base_cams, cal.transform(T_bw, p_w), margin)
        assert surface.sum(axis=0).min() >= 1


def test_the_wide_plan_is_reachable_clear_and_overlapping(wide):
    cfg, plan = wide
    model = PandaModel.from_config(cfg)
    X = nominal_T_flange_camera(cfg.camera)
    reacher = Reacher(cfg, model, X)
    for T, q in zip(plan.T_base_cams, plan.q, strict=True):
        assert np.allclose(model.fk(q, X), T, atol=1e-4)
        assert np.all(q > model.q_min_rad + 0.09) and np.all(q < model.q_max_rad - 0.09)
        assert reacher.clearance_problem(q) == ""
    for qa, qb in zip(plan.q, plan.q[1:], strict=False):
        assert reacher.path_problem(qa, qb) == ""
    view = _view(cfg)
    for a, b in zip(plan.T_base_cams, plan.T_base_cams[1:], strict=False):
        assert footprint_overlap(view, a, b, float(plan.aim_base_m[2])) >= cfg.scan.min_overlap
    assert len(plan.q) >= cfg.scan.n_views


def test_the_wide_plan_is_deterministic(wide):
    cfg, plan = wide
    again = _plan(cfg)
    assert again.rings == plan.rings
    assert all(np.array_equal(a, b) for a, b in zip(plan.q, again.q, strict=True))


def test_nothing_reachable_covers_a_part_at_the_edge_of_the_workspace():
    cfg = _wide(max_views=8)
    cfg.scene.placement.nominal_xyz_m = (0.85, 0.0, 0.0)
    with pytest.raises(ScanPlanError) as err:
        _plan(cfg)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith("scan: no reachable plan covers the placement uncertainty (±80 mm, ±30°")
    assert "limited by reach" in msg and "the Panda reaches 0.855 m" in msg
    assert "scene.placement.nominal_xyz_m" in msg
    assert isinstance(err.value, UserError) and err.value.exit_code == 2


def test_a_field_of_view_too_small_for_the_uncertainty_says_so():
    cfg = _wide(max_views=4, max_stand_off_m=0.30)
    cfg.scene.placement.uncertainty_xy_m = 0.15
    cfg.scene.placement.uncertainty_yaw_deg = 45.0
    with pytest.raises(ScanPlanError) as err:
        _plan(cfg)
    msg = str(err.value)
    assert "\n" not in msg
    assert msg.startswith("scan: no plan of up to scan.max_views 4 views at stand-offs up to "
                          "scan.max_stand_off_m 0.3 m covers the placement uncertainty (±150 mm")
    assert "field of view is the limit" in msg and "Raise scan.max_views" in msg
    assert "of the swept surface unseen" in msg


SMALL_CELL = ("camera.width_px=640", "camera.height_px=360", "camera.fx_px=320",
              "camera.fy_px=320", "calibrate.n_views=12", "calibrate.stand_off_m=0.22",
              "scan.image_margin_px=15", "scene.placement.uncertainty_xy_m=0.08",
              "scene.placement.uncertainty_yaw_deg=30")


def _peghole_scan(run_dir: Path, *sets: str) -> subprocess.CompletedProcess:
    pytest.importorskip("backends.mujoco.backend")
    args = [sys.executable, "-m", "peghole_cli.cli", "scan", "--run-dir", str(run_dir)]
    for s in (*SMALL_CELL, *sets):
        args += ["--set", s]
    return subprocess.run(args, cwd=Path(__file__).resolve().parents[1], capture_output=True,
                          text=True, timeout=600)


def test_the_cli_refuses_in_one_line_with_exit_2(tmp_path):
    """`peghole scan` (a small calibration first): the refusal is the error line, no traceback."""
    r = _peghole_scan(tmp_path, "scene.placement.nominal_xyz_m=[0.85,0,0]")
    assert r.returncode == 2, r.stderr[-2000:]
    assert "Traceback" not in r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert len(errors) == 1
    assert errors[0].startswith("error: scan: no reachable plan covers the placement uncertainty")
    assert (tmp_path / "calibrate" / "manifest.json").exists()
    assert not (tmp_path / "scan" / "manifest.json").exists()


def test_the_cli_scans_a_wide_placement_with_every_hole_in_two_views(tmp_path):
    """The simulated part is placed (scene.seed 105) 22 mm, 79 mm and 24° off nominal, outside
    the default ±40 mm / ±15°; the searched plan's captured views see every true hole twice."""
    r = _peghole_scan(tmp_path, "scene.seed=105")
    assert r.returncode == 0, r.stderr[-2000:]
    plan = json.loads((tmp_path / "scan" / "plan.json").read_text())
    assert plan["planner"]["adapted"] is True
    assert len(plan["views"]) == plan["planner"]["n_views"] >= 4
    m = json.loads((tmp_path / "scan" / "manifest.json").read_text())["metrics"]
    assert m["plan_adapted"] is True
    assert m["hole_views_min"] >= 2  # ground truth: true hole centres in the captured views
