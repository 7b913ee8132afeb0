"""Stereo DIC on rigs DIC users have: a converging pair (25 degrees between the optical axes,
disparities over hundreds of pixels) and a parallel one, judged point by point against the
exact matches of the renders; any image depth gives the 8-bit result."""

import cv2
import numpy as np
import pytest

from peghole_cli.dic import Reason, reconstruct_pair, synth
from peghole_cli.dic.stereo import coarse_disparity_guess, epipolar_distance_px
from tests import dic_synth as S

M = 10  # 21 px subsets


def _pattern():
    # 1 mm speckles: 2.7 px at 300 mm with f = 800 px
    return synth.make_pattern((-150, -150, 150, 150), radius=0.5, edge_sigma=0.15, black=15,
                              white=240, seed=3)  # fmt: skip


@pytest.fixture(scope="module")
def converging():
    rig, T_wl = synth.converging_rig(25.0, 0.3, width=560, height=420, f_px=800.0)
    R = S.rot_y(5)  # the specimen faces neither camera
    plane = synth.Plane(np.array([0.0, 0, 0.3]), R @ [0, 0, -1.0], R @ [1.0, 0, 0], (0.2, 0.2))
    left, right, mask = S.render_stereo(plane, rig, T_wl, seed=1, pat=_pattern())
    return rig, T_wl, plane, left, right, mask


@pytest.fixture(scope="module")
def parallel():
    rig = S.small_rig()
    R = S.rot_y(15)
    plane = synth.Plane(np.array([0.0, 0, 0.3]), R @ [0, 0, -1.0], R @ [1.0, 0, 0], (0.3, 0.3))
    T = np.eye(4)
    left, right, mask = S.render_stereo(plane, rig, T, seed=5)
    return rig, T, plane, left, right, mask


def _rectified_disparity(calib, uv_l, uv_r):
    from peghole_cli.dic.stereo import as_rig

    rig = as_rig(calib)
    R1, R2, P1, P2, *_ = cv2.stereoRectify(rig.K_left, rig.dist_left, rig.K_right,
                                           rig.dist_right, rig.size, rig.R,
                                           rig.t.reshape(3, 1))  # fmt: skip
    a = cv2.undistortPoints(uv_l.reshape(-1, 1, 2), rig.K_left, rig.dist_left, R=R1, P=P1)
    b = cv2.undistortPoints(uv_r.reshape(-1, 1, 2), rig.K_right, rig.dist_right, R=R2, P=P2)
    return np.abs(a[:, 0, 0] - b[:, 0, 0])


def _judge(scene, pc):
    """(eligible, false) masks: eligible = the subset is on the speckle in the left image and
    its exact match lies wholly inside the right one; false = valid but > 1 px from the truth."""
    rig, T, plane, left, right, mask = scene
    truth = S.true_right(plane, rig, T, pc.uv_left)
    h, w = right.shape
    m = 1.3 * M + 2
    inside = ((truth[:, 0] > m) & (truth[:, 0] < w - 1 - m) & (truth[:, 1] > m)
              & (truth[:, 1] < h - 1 - m))  # fmt: skip
    eligible = inside & (pc.reason != Reason.MASKED)
    err = np.linalg.norm(pc.uv_right - truth, axis=1)
    false = pc.valid & ~(err <= 1.0)
    return eligible, false, err


def test_converging_rig_valid_true_and_accurate(converging):
    rig, T, plane, left, right, mask = converging
    pc = reconstruct_pair(left, right, rig, mask=mask)
    eligible, false, err = _judge(converging, pc)
    # rectified, the disparities are hundreds of pixels (what SGBM would have had to search)
    assert _rectified_disparity(rig, pc.uv_left[pc.valid], pc.uv_right[pc.valid]).min() > 250
    assert eligible.sum() > 5000
    assert pc.valid[eligible].mean() >= 0.95
    assert false.sum() <= 0.0005 * pc.valid.sum()
    assert np.median(err[pc.valid]) < 0.02
    d = plane.distance(pc.xyz[pc.valid] @ T[:3, :3].T + T[:3, 3])
    assert np.sqrt(np.mean(d**2)) < 0.03e-3
    assert pc.stats["guess"] == "features"
    assert 1 <= pc.stats["seeds"] < 0.01 * pc.valid.sum()  # few seeds, the rest grown
    assert epipolar_distance_px(pc.uv_left[pc.valid], pc.uv_right[pc.valid], rig).max() <= 1.0


def test_parallel_rig_valid_true_and_accurate(parallel):
    rig, T, plane, left, right, mask = parallel
    pc = reconstruct_pair(left, right, rig, mask=mask, guess="features")
    eligible, false, err = _judge(parallel, pc)
    assert eligible.sum() > 3000
    assert pc.valid[eligible].mean() >= 0.95
    assert false.sum() <= 0.0005 * pc.valid.sum()
    d = plane.distance(pc.xyz[pc.valid])
    assert np.sqrt(np.mean(d**2)) < 0.1e-3  # f = 400 px: the existing plane test's bound
    # "auto" takes the cheaper SGBM guess where its range covers the rig: same matches
    sg = reconstruct_pair(left, right, rig, mask=mask)
    assert sg.stats["guess"] == "sgbm"
    both = sg.valid & pc.valid
    assert both.sum() >= 0.99 * pc.valid.sum()
    assert np.abs(sg.uv_right[both] - pc.uv_right[both]).max() < 0.01


def test_sgbm_guess_on_a_converging_rig_does_not_crash(converging):
    """The rectified disparity range of a converging rig exceeds the image: cv2 used to fail to
    allocate 2^64 - n bytes.  Now the range is clipped to the image (NaN where it cannot
    reach) and 'auto' relies on the features."""
    rig, T, plane, left, right, mask = converging
    pts = np.array([[280.0, 210.0], [100.0, 100.0]])
    g = coarse_disparity_guess(left, right, pts, rig, depth_range_m=(0.05, 5.0))
    assert g.shape == (2, 2)


@pytest.mark.parametrize("kind", ["uint16", "uint12", "float01", "float_offset"])
def test_any_depth_gives_the_8bit_result(converging, kind):
    rig, T, plane, left, right, mask = converging
    conv = {
        "uint16": lambda a: a.astype(np.uint16) * 257,
        "uint12": lambda a: a.astype(np.uint16) * 16,
        "float01": lambda a: a.astype(np.float32) / 255.0,
        "float_offset": lambda a: a.astype(np.float64) * 3.7 - 1000.0,
    }[kind]
    roi = (150, 120, 400, 300)
    ref = reconstruct_pair(left, right, rig, mask=mask, roi=roi)
    other = reconstruct_pair(conv(left), conv(right), rig, mask=mask, roi=roi)
    np.testing.assert_array_equal(other.valid, ref.valid)
    assert ref.valid.mean() > 0.9
    np.testing.assert_allclose(other.uv_right[ref.valid], ref.uv_right[ref.valid], atol=2e-4)


def test_nan_and_saturated_pixels_get_their_own_reason(converging):
    rig, T, plane, left, right, mask = converging
    roi = (150, 120, 400, 300)
    L = left.astype(np.float32)
    L[200, 250] = np.nan
    pc = reconstruct_pair(L, right, rig, mask=mask, roi=roi)
    near = np.max(np.abs(pc.uv_left - [250, 200]), axis=1) <= M + 1
    assert np.all(pc.reason[near] == Reason.BAD_PIXELS)
    assert pc.valid[~near].mean() > 0.9  # one NaN no longer spoils the whole image
    L16 = left.astype(np.uint16) * 257
    L16[150:160, 300:310] = 65535
    pc = reconstruct_pair(L16, right.astype(np.uint16) * 257, rig, mask=mask, roi=roi)
    hit = np.all((pc.uv_left >= [300 - M - 1, 150 - M - 1])
                 & (pc.uv_left <= [309 + M + 1, 159 + M + 1]), axis=1)
    assert hit.any() and np.all(pc.reason[hit] == Reason.SATURATED)


def test_unusable_images_fail_with_one_clear_error(converging):
    rig, T, plane, left, right, mask = converging
    with pytest.raises(ValueError, match="constant"):
        reconstruct_pair(np.full_like(left, 7), right, rig)
    with pytest.raises(ValueError, match="no finite pixel"):
        reconstruct_pair(np.full(left.shape, np.nan), right, rig)
    with pytest.raises(ValueError, match="guess must be"):
        reconstruct_pair(left, right, rig, guess="magic")
