"""Hole identity (vision.hole_ids): localized holes numbered by the workpiece model, whatever the
placement, the order they were found in, a missing hole or a false one; the numbers in the
localize overlays; the target chosen by number."""

from __future__ import annotations

import numpy as np
import pytest

from peghole_cli.config import Config
from peghole_cli.errors import UserError
from peghole_cli.geometry import pose, rpy_matrix
from peghole_cli.vision import holes as H
from peghole_cli.vision.hole_ids import HoleModel, register
from peghole_cli.viz.plots_vision import numbered_overlay


def placed(model: HoleModel, dx: float, dy: float, dyaw_deg: float, noise_m: float = 2e-4,
           seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """The model's holes under a placement offset from the nominal one, with centre noise."""
    T = model.T_base_W_nominal @ pose(rpy_matrix((0.0, 0.0, np.deg2rad(dyaw_deg))),
                                      np.array([dx, dy, 0.0]))
    rng = np.random.default_rng(seed)
    p = model.p_W @ T[:3, :3].T + T[:3, 3] + rng.normal(0.0, noise_m, model.p_W.shape)
    return p, model.a_W @ T[:3, :3].T


@pytest.fixture(scope="module")
def model() -> HoleModel:
    return HoleModel.from_scene(Config().scene)


def test_model_holes_are_the_workpiece_spots(model):
    assert model.p_W.shape == (4, 3)
    tilts = np.degrees(np.arccos(model.a_W[:, 2]))
    np.testing.assert_allclose(tilts, [0.0, 0.0, 15.0, 30.0], atol=1e-9)  # flat, flat, bend, tilt


@pytest.mark.parametrize("dx,dy,dyaw", [(0, 0, 0), (0.04, -0.04, 15), (-0.04, 0.04, -15),
                                        (0.04, 0.04, -15), (-0.03, -0.01, 9)])
def test_ids_follow_the_model_under_any_placement_and_order(model, dx, dy, dyaw):
    p, a = placed(model, dx, dy, dyaw)
    for perm in ([0, 1, 2, 3], [3, 1, 0, 2], [2, 3, 1, 0]):
        assert register(model, p[perm], a[perm]).ids == perm


@pytest.mark.parametrize("missing", [0, 1, 2, 3])
def test_a_missing_hole_leaves_the_others_numbers(model, missing):
    p, a = placed(model, 0.035, -0.02, -12.0, seed=missing)
    keep = [m for m in (3, 0, 2, 1) if m != missing]
    reg = register(model, p[keep], a[keep])
    assert reg.ids == keep and reg.n_matched == 3
    assert reg.rms_m < 1e-3


def test_a_false_hole_gets_no_number(model):
    p, a = placed(model, -0.02, 0.03, 7.0)
    p = np.vstack([p, p[0] + [0.03, 0.02, 0.0]])
    a = np.vstack([a, [0.0, 0.0, 1.0]])
    assert register(model, p, a).ids == [0, 1, 2, 3, None]


def test_more_holes_on_the_model(model):
    six = HoleModel.from_scene(Config(scene={"workpiece": {"n_holes": 6}}).scene)
    p, a = placed(six, 0.04, 0.01, 14.0)
    perm = [5, 2, 4, 0, 1]  # hole 3 not found
    assert register(six, p[perm], a[perm]).ids == perm


def records(ids: list[int | None]) -> list[dict]:
    return [{"id": i, "index": k, "n_views": 4, "uncertainty_mm": 0.02, "tilt_deg": 0.0}
            for k, i in enumerate(ids)]


def test_the_target_is_named_by_its_number_not_its_index():
    recs = records([0, 2, 3, None])
    assert H.select_target(recs, 3) == 2
    assert H.select_target(recs, 0) == 0
    assert H.select_target(recs, "all") == H.select_target(recs, "best") == 0
    with pytest.raises(UserError, match="hole 1 was not localized"):
        H.select_target(recs, 1)


def test_overlay_shows_each_holes_number():
    gray = np.full((120, 200), 128, np.uint8)
    a = numbered_overlay(gray, [(2, (40.0, 60.0))])
    b = numbered_overlay(gray, [(3, (40.0, 60.0))])
    label = (slice(20, 50), slice(55, 100))  # right of and above the centroid
    assert (a[label] != 128).any()  # a label is drawn there ...
    assert (a[label] != b[label]).any()  # ... and it is the number
    assert (a[:, 120:] == 128).all()  # nothing elsewhere
    c = numbered_overlay(gray, [(None, (40.0, 60.0))])
    assert (c[label] != a[label]).any()  # no number: drawn differently


def test_lateral_sigma_grows_with_the_disagreement_across_the_axis_only():
    axis = np.array([0.0, 0.0, 1.0])
    p = np.array([0.5, 0.0, 0.05])
    unc = 20e-6
    assert H.sigma_lateral(unc, axis, p, None) == unc  # no rim fit: the model alone
    assert H.sigma_lateral(unc, axis, p, p) == pytest.approx(unc)
    along = H.sigma_lateral(unc, axis, p, p + [0.0, 0.0, 3e-4])
    assert along == pytest.approx(unc)  # a gap along the axis is no lateral error
    across = H.sigma_lateral(unc, axis, p, p + [3e-4, 0.0, 0.0])
    assert across == pytest.approx(np.hypot(unc, H.SIGMA_GAP_FACTOR * 3e-4))
    assert across > H.sigma_lateral(unc, axis, p, p + [1e-4, 0.0, 0.0]) > unc


def test_lateral_sigma_grows_as_the_rim_fit_loses_its_clean_edges():
    axis = np.array([0.0, 0.0, 1.0])
    p = np.array([0.5, 0.0, 0.05])
    unc = 20e-6
    full = H.sigma_lateral(unc, axis, p, p, H.RIM_COVERAGE_CLEAN)
    assert full == pytest.approx(unc)  # a rim with little ink: no extra term
    assert H.sigma_lateral(unc, axis, p, p, 0.9) == pytest.approx(unc)
    thin = H.sigma_lateral(unc, axis, p, p, 0.15)
    assert thin == pytest.approx(np.hypot(unc, H.SIGMA_COVERAGE_M * (H.RIM_COVERAGE_CLEAN / 0.15
                                                                      - 1)))
    assert thin > H.sigma_lateral(unc, axis, p, p, 0.3) > unc
    assert H.sigma_lateral(unc, axis, p, None, 0.15) == unc  # no rim fit, no rim term


def test_far_weight_trusts_the_estimate_that_looks_less_disturbed():
    """Beyond the gate: rays scattered by 0.2 mm over the views leave the rim fit nearly alone;
    rays that agree to 0.025 mm against a rim fit with 0.17 of its edges share about evenly."""
    unc = 18e-6
    assert H.far_weight(0.2e-3, unc, 0.15) > 0.9
    assert 0.3 < H.far_weight(0.025e-3, unc, 0.17) < 0.6
    assert H.far_weight(0.025e-3, unc, 0.45) > H.far_weight(0.025e-3, unc, 0.2)  # cleaner rim
    assert H.far_weight(0.0, 0.0, 0.45) == 1.0  # nothing to weigh by: the rim fit
    c, gap = H.fuse_centres(np.array([1e-4, 0.0, 0.0]), np.zeros(3), FlatSurface(), 0.5, 5e-5, 0.8)
    assert gap == pytest.approx(1e-4) and c == pytest.approx([0.8e-4, 0.0, 0.0])


class FlatSurface:
    """z = 0: `fuse_centres` projects onto it."""

    def project(self, p):
        return np.array([p[0], p[1], 0.0])
