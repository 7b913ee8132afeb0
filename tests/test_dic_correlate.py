"""Subset DIC engine: accuracy against exact synthetic deformations, validity flags, errors."""

import numpy as np
import pytest

from peghole_cli.dic import Reason, correlate, grid_points
from tests import dic_synth as S

PTS = grid_points(S.SHAPE, step=10, subset=21, roi=(30, 30, 170, 170))


@pytest.mark.parametrize("shift", [0.0, 0.25, 0.5, 0.75, 1.0])
def test_subpixel_shift_sweep(shift):
    sx, sy = shift, 0.6 * shift
    ref, tgt = S.pair(lambda x, y: (x + sx, y + sy), seed=3)
    r = correlate(ref, tgt, PTS)
    assert r.valid.all()
    err = r.displacement - [sx, sy]
    assert np.all(np.abs(err.mean(0)) < 0.004)
    assert np.all(err.std(0) < 0.012)
    np.testing.assert_allclose(r.points, PTS + r.displacement)
    assert np.all(r.zncc > 0.99)


def test_affine_deformation_recovered():
    A = np.array([[0.02, -0.01], [0.015, -0.02]])
    c = np.array([100.0, 100.0])

    def fwd(x, y):
        dx, dy = x - c[0], y - c[1]
        return x + 1.3 + A[0, 0] * dx + A[0, 1] * dy, y - 0.7 + A[1, 0] * dx + A[1, 1] * dy

    ref, tgt = S.pair(fwd, seed=5)
    r = correlate(ref, tgt, PTS, shape="affine")
    assert r.valid.all()
    tx, ty = fwd(PTS[:, 0], PTS[:, 1])
    np.testing.assert_allclose(r.points, np.column_stack([tx, ty]), atol=0.02)
    # gradients (ux, uy, vx, vy)
    np.testing.assert_allclose(np.median(r.params[:, [1, 2, 4, 5]], 0), A.ravel(), atol=1e-3)


def test_quadratic_deformation_recovered_and_affine_is_biased():
    c = 100.0
    k = 8e-4  # u = k (x - c)^2, v = k/2 (y - c)^2: a bending-like field

    def fwd(x, y):
        return x + 0.4 + k * (x - c) ** 2, y + 0.2 + 0.5 * k * (y - c) ** 2

    ref, tgt = S.pair(fwd, seed=7)
    tx, ty = fwd(PTS[:, 0], PTS[:, 1])
    truth = np.column_stack([tx, ty])
    q = correlate(ref, tgt, PTS, shape="quadratic")
    a = correlate(ref, tgt, PTS, shape="affine")
    assert q.valid.all() and a.valid.all()
    err_q = q.points - truth
    err_a = a.points - truth
    # the quadratic shape function is unbiased ...
    assert np.all(np.abs(err_q.mean(0)) < 0.005)
    assert np.sqrt(np.mean(err_q**2)) < 0.015
    # ... the affine one is off by the mean of the quadratic term over the subset,
    # k <xi^2> with <xi^2> = M (M + 1) / 3 for M = 10
    assert err_a[:, 0].mean() == pytest.approx(k * 110 / 3, rel=0.25)
    assert err_a[:, 1].mean() == pytest.approx(0.5 * k * 110 / 3, rel=0.25)
    assert np.median(q.params[:, 3]) == pytest.approx(2 * k, rel=0.1)  # u_xx
    assert np.median(q.params[:, 11]) == pytest.approx(k, rel=0.1)  # v_yy


def test_engine_finds_integer_displacement_within_search_window():
    ref, tgt = S.pair(lambda x, y: (x + 7.3, y - 5.6), seed=9)
    pts = grid_points(S.SHAPE, step=10, subset=21, roi=(30, 30, 150, 170))
    r = correlate(ref, tgt, pts, search_px=10)
    assert r.valid.all()
    np.testing.assert_allclose(r.displacement, np.tile([7.3, -5.6], (len(pts), 1)), atol=0.02)


def test_large_displacement_needs_initial_guess():
    ref, tgt = S.pair(lambda x, y: (x + 40.2, y + 3.1), seed=11)
    pts = grid_points(S.SHAPE, step=10, subset=21, roi=(20, 20, 130, 170))
    blind = correlate(ref, tgt, pts, search_px=8)
    assert not blind.valid.any()  # flagged, not silently wrong
    guided = correlate(ref, tgt, pts, initial=np.tile([40.0, 3.0], (len(pts), 1)))
    assert guided.valid.all()
    np.testing.assert_allclose(guided.displacement, [[40.2, 3.1]] * len(pts), atol=0.02)


def test_invalid_at_borders():
    ref, tgt = S.pair(lambda x, y: (x - 3.0, y), seed=13)
    pts = np.array([[10.0, 100.0], [11.0, 100.0], [5.0, 100.0], [100.0, 195.0], [100.0, 100.0]])
    r = correlate(ref, tgt, pts)
    # (10, 100), (11, 100): the reference subset fits but shifted 3 px left it leaves the image
    assert list(r.reason) == [Reason.OUTSIDE] * 4 + [Reason.OK]
    assert np.isnan(r.points[:4]).all()
    assert r.displacement[4] == pytest.approx([-3.0, 0.0], abs=0.02)


def test_hole_is_flagged_with_mask_and_by_texture():
    ref, tgt = S.pair(lambda x, y: (x + 0.3, y + 0.2), seed=15, noise=0.0)
    yy, xx = np.mgrid[0:200, 0:200]
    hole = (xx - 100.0) ** 2 + (yy - 100.0) ** 2 < 30.0**2
    rng = np.random.default_rng(0)
    ref = np.where(hole, 5.0, ref) + rng.normal(0, 1.0, ref.shape)
    tgt = np.where(np.roll(hole, 0, 1), 5.0, tgt) + rng.normal(0, 1.0, ref.shape)
    pts = grid_points(S.SHAPE, step=5, subset=21)
    r = correlate(ref, tgt, pts, mask=~hole)
    d_centre = np.hypot(pts[:, 0] - 100, pts[:, 1] - 100)
    covers = d_centre < 30 + 10 * np.sqrt(2)
    assert np.all(r.reason[covers & (d_centre < 30 + 10)] == Reason.MASKED)
    far = d_centre > 30 + 16
    assert r.valid[far].mean() > 0.99
    # without the mask, subsets inside the hole are rejected for their lack of texture
    r2 = correlate(ref, tgt, pts)
    inside = d_centre < 30 - 15
    assert np.all(r2.reason[inside] == Reason.LOW_TEXTURE)


def test_unrelated_images_are_never_valid():
    ref, _ = S.pair(seed=17)
    other, _ = S.pair(seed=18)
    r = correlate(ref, other, PTS)
    assert not r.valid.any()
    assert set(np.unique(r.reason)) <= {Reason.LOW_ZNCC, Reason.NOT_CONVERGED, Reason.OUTSIDE}


def test_clear_errors():
    ref, tgt = S.pair(seed=19)
    with pytest.raises(ValueError, match="differ in size"):
        correlate(ref, tgt[:-1], PTS)
    with pytest.raises(ValueError, match="colour"):
        correlate(np.dstack([ref] * 3), tgt, PTS)
    with pytest.raises(ValueError, match="empty"):
        correlate(ref, tgt, np.zeros((0, 2)))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        correlate(ref, tgt, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="unknown shape"):
        correlate(ref, tgt, PTS, shape="cubic")
    with pytest.raises(ValueError, match="odd"):
        correlate(ref, tgt, PTS, subset=20)
    with pytest.raises(ValueError, match="initial"):
        correlate(ref, tgt, PTS, initial=np.zeros((3, 2)))


def test_uint8_and_float_inputs_agree():
    ref, tgt = S.pair(lambda x, y: (x + 0.4, y), seed=21)
    a = correlate(ref, tgt, PTS)
    b = correlate(ref.astype(np.float64), tgt.astype(np.float32), PTS)
    np.testing.assert_allclose(a.points, b.points, atol=1e-6)
