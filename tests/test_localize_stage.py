"""Stage localize on the synthetic scan of tests/reconstruct_synth.py: two holes in a plane tilted
by 12°, seen by two views; centres, axes, frames and the choice of the target against the truth."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from peghole_cli.config import Config
from peghole_cli.errors import UserError
from peghole_cli.vision import hole_metrics
from peghole_cli.vision import holes as H
from peghole_cli.vision.localize import angle_deg
from tests import reconstruct_synth as RS


@pytest.fixture(scope="module")
def located(tmp_path_factory):
    run = RS.reconstructed(tmp_path_factory)
    metrics = RS.run_stage("localize", run.root)
    holes = json.loads((run.root / "localize" / "holes.json").read_text())
    return run, metrics, holes


def errors(run, hole, key="p_base_m"):
    true = run.hole_centres_base()
    p = np.asarray(hole[key])
    j = int(np.argmin(np.linalg.norm(true - p, axis=1)))
    e = p - true[j]
    n = run.surface.plane.normal
    return j, np.linalg.norm(e), np.linalg.norm(e - n * (e @ n))


def test_centres_and_axes_against_the_truth(located):
    run, m, holes = located
    assert m["n_holes"] == 2 and m["n_stereo_pairs"] == 4
    found = set()
    for h in holes["holes"]:
        j, e3, e_lat = errors(run, h)
        found.add(j)
        assert e3 < 0.1e-3 and e_lat < 0.1e-3
        assert angle_deg(h["a_base"], run.surface.plane.normal) < 0.1  # outward: up
        T = np.asarray(h["T_base_hole"])
        np.testing.assert_allclose(T[:3, 2], h["a_base"], atol=1e-12)
        np.testing.assert_allclose(T[:3, 3], h["p_base_m"], atol=1e-12)
        assert h["n_views"] == 2 and len(h["observations"]) == 4
        assert 0 < h["uncertainty_mm"] < 0.1
        # the lateral 1-sigma: at least the model's, and the error is within 3 of it here
        assert h["uncertainty_mm"] <= h["sigma_lateral_mm"] < 0.1
        assert e_lat * 1e3 < 3 * h["sigma_lateral_mm"]
        assert h["tilt_deg"] == pytest.approx(12.0, abs=0.1)
    assert found == {0, 1}


def test_rays_on_the_surface_beat_triangulation(located):
    """1 px of disparity is 2.8 mm of depth at 300 mm: the triangulated centres are off the
    surface by a tenth of a millimetre, the ray/surface ones are on it."""
    run, _, holes = located
    for h in holes["holes"]:
        off_ray = abs(run.surface.plane.distance(np.asarray(h["p_base_m"])))
        off_tri = abs(run.surface.plane.distance(np.asarray(h["p_base_m_triangulated"])))
        assert off_ray < 0.02e-3  # the quadric's own error at the centre (no surface inside)
        assert off_tri > 3 * off_ray
    e_ray = [errors(run, h)[1] for h in holes["holes"]]
    e_tri = [errors(run, h, "p_base_m_triangulated")[1] for h in holes["holes"]]
    assert np.mean(e_ray) < np.mean(e_tri)


def test_target_selection(located):
    run, m, holes = located
    best = min(holes["holes"], key=lambda h: h["uncertainty_mm"] + 0.01 * h["tilt_deg"])
    assert holes["target"] == holes["target_hole"] == best["index"] == m["target_hole"]
    # The synthetic plane is not the workpiece model: its holes take whatever number the model
    # registration gives them (or none); a hole is named by that number, not by its index.
    named = [h for h in holes["holes"] if h["id"] is not None]
    assert named
    want = named[-1]
    cfg = Config(localize={"target_hole": want["id"]})
    RS.run_stage("localize", run.root, cfg)
    again = json.loads((run.root / "localize" / "holes.json").read_text())
    assert again["target"] == want["index"] and again["target_id"] == want["id"]
    RS.run_stage("localize", run.root, Config(localize={"target_hole": "all"}))
    again = json.loads((run.root / "localize" / "holes.json").read_text())
    assert again["target"] == best["index"]
    # A hole the workpiece does not have is refused with the config, before any stage runs; one
    # it has but the scan did not find, by the stage.
    with pytest.raises(ValueError, match="does not exist"):
        Config(localize={"target_hole": 5})
    wider = Config(scene={"workpiece": {"n_holes": 6}}, localize={"target_hole": 5})
    with pytest.raises(UserError, match="hole 5 was not localized"):
        RS.run_stage("localize", run.root, wider)
    with pytest.raises(UserError, match="no hole"):
        H.select_target([], "best")


def test_ground_truth_metrics_match_estimates_to_the_nearest_true_hole():
    class Hole:
        def __init__(self, p, a):
            self.T_base_hole = np.eye(4)
            self.T_base_hole[:3, 3] = p
            self.T_base_hole[:3, 2] = a

    class GT:
        holes = [Hole([0.5, 0.0, 0.05], [0, 0, 1.0]), Hole([0.6, 0.0, 0.05], [0, 0, 1.0]),
                 Hole([0.7, 0.0, 0.05], [0, 0, 1.0])]
        T_flange_camera = np.eye(4)

    a = np.array([np.sin(np.radians(0.5)), 0, np.cos(np.radians(0.5))])
    recs = [{"index": 0, "p_base_m": [0.6001, 0.0, 0.0502], "a_base": a,
             "p_base_m_triangulated": [0.6, 0.0, 0.05], "p_cam0_m": [0.6001, 0.0, 0.0502]},
            {"index": 1, "p_base_m": [0.9, 0.0, 0.05], "a_base": [0, 0, 1.0],
             "p_base_m_triangulated": [0.9, 0, 0.05], "p_cam0_m": [0.9, 0, 0.05]}]
    m = hole_metrics.ground_truth_metrics(GT(), recs, np.eye(4))
    assert m["hole_true_index"] == [1, None]
    assert m["hole_position_error_mm"][0] == pytest.approx(np.hypot(0.1, 0.2))
    assert m["hole_lateral_error_mm"][0] == pytest.approx(0.1)
    assert m["hole_axis_error_deg"][0] == pytest.approx(0.5)
    assert m["hole_position_error_mm"][1] is None
    assert m["unmatched_true_holes"] == [0, 2] and m["unmatched_estimated_holes"] == [1]


def test_outputs_are_bit_identical_across_runs(located):
    run, _, _ = located
    RS.run_stage("localize", run.root)
    a = hashlib.sha256((run.root / "localize" / "holes.json").read_bytes()).hexdigest()
    RS.run_stage("localize", run.root)
    assert hashlib.sha256((run.root / "localize" / "holes.json").read_bytes()).hexdigest() == a


def test_a_hole_split_in_two_clusters_is_localized_again_as_one():
    """Step 1b: estimates closer than a hole diameter are one hole, re-localized from the union
    of their views; distinct holes are left alone."""
    from types import SimpleNamespace as NS

    from peghole_cli.vision.holes import merge_duplicates

    def hole(p, views):
        return NS(p0=np.array(p, float), groups=[NS(view=v) for v in views])

    calls = []

    def locate(groups):
        calls.append(sorted(g.view for g in groups))
        return hole([0.0, 0.0, 0.3], [g.view for g in groups])

    holes = [hole([0.0003, 0.0, 0.3], [2]), hole([0.0, 0.0, 0.3], [0, 1, 3]),
             hole([0.04, 0.0, 0.3], [0, 1, 2, 3])]
    out, n = merge_duplicates(holes, 0.0124, locate, log=lambda *_: None)
    assert n == 1 and calls == [[0, 1, 2, 3]]
    assert len(out) == 2
    assert sorted(len(h.groups) for h in out) == [4, 4]
    out, n = merge_duplicates(out, 0.0124, locate, log=lambda *_: None)
    assert n == 0 and len(out) == 2


def test_fused_centre_is_the_midpoint_unless_the_rays_are_off():
    from types import SimpleNamespace as NS

    from peghole_cli.vision.holes import fuse_centres

    flat = NS(project=lambda p: np.array([p[0], p[1], 0.0]))  # the surface z = 0
    rim, rays = np.array([0.0, 0.0, 0.0]), np.array([1e-4, 0.0, 2e-5])
    c, gap = fuse_centres(rim, rays, flat, 0.5, 3e-4)
    np.testing.assert_allclose(c, [5e-5, 0.0, 0.0], atol=1e-15)
    assert gap == pytest.approx(np.hypot(1e-4, 2e-5))
    far = np.array([1.2e-3, 0.0, 0.0])  # a speckle-biased centroid, ~1 px at 300 mm
    c, gap = fuse_centres(rim, far, flat, 0.5, 3e-4)
    np.testing.assert_array_equal(c, rim)
    assert gap > 3e-4
