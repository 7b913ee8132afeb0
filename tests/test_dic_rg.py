"""Reliability-guided propagation of `correlate`: bad guesses never hide a good neighbour,
seeds must be strict, the result does not depend on the threads, and bad pixels have their
own reason."""

import numpy as np
import pytest

from peghole_cli.dic import Reason, correlate, grid_points
from tests import dic_synth as S

SHIFT = (7.3, -5.6)


@pytest.fixture(scope="module")
def shifted():
    ref, tgt = S.pair(lambda x, y: (x + SHIFT[0], y + SHIFT[1]), seed=9)
    pts = grid_points(S.SHAPE, step=5, subset=21, roi=(20, 30, 170, 170))
    return ref, tgt, pts


def test_bad_guesses_are_overruled_by_converged_neighbours(shifted):
    """A third of the points get a guess 12 px off: the older engine searched only +-3 px
    around such a guess and failed them; the growth starts them from a neighbour's warp."""
    ref, tgt, pts = shifted
    rng = np.random.default_rng(0)
    init = np.tile(SHIFT, (len(pts), 1)) + rng.normal(0, 0.3, (len(pts), 2))
    bad = rng.random(len(pts)) < 0.33
    init[bad] += [12.0, -9.0]
    r = correlate(ref, tgt, pts, initial=init)
    assert r.valid.all()
    np.testing.assert_allclose(r.displacement, np.tile(SHIFT, (len(pts), 1)), atol=0.02)
    assert np.all(r.grown_from[bad] >= 0)
    old = correlate(ref, tgt, pts, initial=init, propagation="chains")
    assert old.valid[bad].mean() < r.valid[bad].mean()


def test_few_seeds_the_rest_grown(shifted):
    ref, tgt, pts = shifted
    r = correlate(ref, tgt, pts, search_px=10)
    assert r.valid.all()
    seeds = np.flatnonzero(r.grown_from < 0)
    assert 1 <= len(seeds) <= 3
    # every grown point converged from an 8-neighbour
    g = r.grown_from[r.grown_from >= 0]
    d = np.abs(pts[r.grown_from >= 0] - pts[g]).max(axis=1)
    assert np.all(d <= 10) and np.mean(d == 5) > 0.9  # the edges' nearest are two steps off
    assert r.iterations[r.grown_from >= 0].mean() < 3.5


def test_result_does_not_depend_on_threads(shifted):
    ref, tgt, pts = shifted
    pts2 = grid_points(S.SHAPE, step=2, subset=21, roi=(10, 20, 185, 189))  # > 1 band
    assert len(pts2) > 2 * 3000
    a = correlate(ref, tgt, pts2, num_threads=1, search_px=10)
    b = correlate(ref, tgt, pts2, num_threads=2, search_px=10)
    np.testing.assert_array_equal(a.reason, b.reason)
    np.testing.assert_array_equal(a.params, b.params)
    np.testing.assert_array_equal(a.grown_from, b.grown_from)
    assert a.valid.mean() > 0.95
    # the invalid points are those shifted off the image (or nearly)
    tx, ty = pts2[~a.valid, 0] + SHIFT[0], pts2[~a.valid, 1] + SHIFT[1]
    assert np.all((tx > 199 - 14) | (ty < 14))


def test_a_lone_match_needs_the_seed_zncc(shifted):
    """Unrelated images: every point stands alone and none passes the seed's ZNCC."""
    ref, _, pts = shifted
    other, _ = S.pair(seed=18)
    r = correlate(ref, other, pts, zncc_min=0.5)
    assert not r.valid.any()
    assert set(np.unique(r.reason)) <= {Reason.LOW_ZNCC, Reason.NOT_CONVERGED, Reason.OUTSIDE}


def test_nan_pixels_are_bad_pixels_not_outside(shifted):
    ref, tgt, pts = shifted
    ref = ref.astype(np.float32)
    tgt = tgt.astype(np.float32)
    ref[100, 60] = np.nan
    tgt[60 + int(SHIFT[1]), 140 + int(SHIFT[0])] = np.inf
    r = correlate(ref, tgt, pts, search_px=10)
    near_ref = np.max(np.abs(pts - [60, 100]), axis=1) <= 11
    assert np.all(r.reason[near_ref] == Reason.BAD_PIXELS)
    near_tgt = np.max(np.abs(pts - [140, 60]), axis=1) <= 8
    assert np.all(r.reason[near_tgt] == Reason.BAD_PIXELS)
    far = (~(np.max(np.abs(pts - [60, 100]), axis=1) <= 13)
           & ~(np.max(np.abs(pts - [140, 60]), axis=1) <= 15))
    assert r.valid[far].all()
    assert "OUTSIDE" not in r.reason_counts()


def test_min_std_is_relative_to_the_image_range(shifted):
    """min_std = 3 grey levels of the common scale: a [0, 1] float image keeps its texture."""
    ref, tgt, pts = shifted
    a = correlate(ref, tgt, pts, search_px=10)
    b = correlate(ref / 255.0, tgt / 255.0, pts, search_px=10)
    assert b.valid.all()
    np.testing.assert_allclose(a.points, b.points, atol=1e-4)


def test_bad_inputs(shifted):
    ref, tgt, pts = shifted
    with pytest.raises(ValueError, match="constant"):
        correlate(np.zeros_like(ref), tgt, pts)
    with pytest.raises(ValueError, match="no finite"):
        correlate(np.full(ref.shape, np.nan), tgt, pts)
    with pytest.raises(ValueError, match="propagation"):
        correlate(ref, tgt, pts, propagation="random")
    with pytest.raises(ValueError, match="seed_priority"):
        correlate(ref, tgt, pts, seed_priority=np.zeros(3))
