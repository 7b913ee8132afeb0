"""View merging: robust rigid fit, and a known camera motion recovered from rendered views."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from peghole_cli.camera import Camera
from peghole_cli.dic import merge_views, reconstruct_pair, rigid_fit, synth
from tests import dic_synth as S


@settings(max_examples=25, deadline=None)
@given(
    rotvec=st.tuples(*[st.floats(-0.5, 0.5)] * 3),
    t=st.tuples(*[st.floats(-0.1, 0.1)] * 3),
    seed=st.integers(0, 2**16),
)
def test_rigid_fit_recovers_transform_despite_outliers(rotvec, t, seed):
    rng = np.random.default_rng(seed)
    B = rng.uniform(-0.05, 0.05, (300, 3)) + [0, 0, 0.3]
    R = Rotation.from_rotvec(rotvec).as_matrix()
    A = B @ R.T + t + rng.normal(0, 5e-5, B.shape)
    A[:15] += rng.uniform(-0.01, 0.01, (15, 3))  # 5 % gross mismatches
    T = rigid_fit(A, B)
    np.testing.assert_allclose(T[:3, :3], R, atol=2e-3)
    np.testing.assert_allclose(T[:3, 3], t, atol=2e-4)


def test_rigid_fit_errors():
    with pytest.raises(ValueError, match="at least 3"):
        rigid_fit(np.zeros((2, 3)), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="equal"):
        rigid_fit(np.zeros((5, 3)), np.zeros((4, 3)))


def two_views():
    rig = S.small_rig()
    cyl = synth.Cylinder(np.array([0.0, 0, 0.15]), np.array([0, 1.0, 0]), 0.15,
                         np.array([0, 0, -1.0]), (0.1, 0.07))  # fmt: skip
    poses = []
    for ang in (-6.0, 4.0):
        T = np.eye(4)
        T[:3, :3] = S.rot_y(ang)
        T[:3, 3] = T[:3, :3] @ [0.0, 0.0, -0.3]
        poses.append(T)
    lefts, clouds = [], []
    for k, T in enumerate(poses):
        left, right, mask = S.render_stereo(cyl, rig, T, seed=10 + 2 * k)
        lefts.append(left)
        clouds.append(reconstruct_pair(left, right, rig, mask=mask))
    return rig, cyl, poses, lefts, clouds


@pytest.fixture(scope="module")
def views():
    return two_views()


def test_merge_recovers_known_camera_motion(views):
    rig, cyl, poses, lefts, clouds = views
    merged = merge_views(lefts, clouds)
    T_true = np.linalg.inv(poses[0]) @ poses[1]
    E = np.linalg.inv(T_true) @ merged.T_first_view[1]
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())) < 0.05
    assert np.linalg.norm(E[:3, 3]) < 0.3e-3
    assert merged.pairs[0].n_matches > 1000
    assert merged.error_mean_mm < 0.08
    # view 1's points land on the true surface in view 0's frame
    X0 = merged.clouds[1].xyz[merged.clouds[1].valid]
    Xw = X0 @ poses[0][:3, :3].T + poses[0][:3, 3]
    assert np.sqrt(np.mean(cyl.distance(Xw) ** 2)) < 0.15e-3


def test_merge_seeded_by_the_predicted_motion_skips_sift_and_matches_it(views, monkeypatch):
    """The robot's relative camera motion, off by 1 mm and 0.2° as a hand-eye calibration can
    be, predicts where view 0's points fall in view 1: the DIC then needs no SIFT, and the
    rigid fit of its matches -- not the prediction -- gives the transform."""
    from peghole_cli.dic import merge as M

    rig, cyl, poses, lefts, clouds = views
    sift = merge_views(lefts, clouds)
    T_true = np.linalg.inv(poses[0]) @ poses[1]
    err = np.eye(4)
    err[:3, :3] = Rotation.from_rotvec(np.radians([0.2, -0.1, 0.1])).as_matrix()
    err[:3, 3] = [1e-3, -0.5e-3, 0.5e-3]
    pred = M.predict_pixels(clouds[0], np.linalg.inv(T_true @ err), Camera(rig.left.K, np.zeros(5)))
    assert np.isnan(pred[~clouds[0].valid]).all()

    def no_sift(*_a, **_k):
        raise AssertionError("SIFT was run although a prediction was given")

    monkeypatch.setattr(M, "overlap_homography", no_sift)
    seeded = merge_views(lefts, clouds, predicted_uv=[pred])
    reg, ref = seeded.pairs[0], sift.pairs[0]
    assert reg.initial_guess == "prediction" and ref.initial_guess == "sift"
    E = np.linalg.inv(ref.T_a_b) @ reg.T_a_b
    assert np.degrees(np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec())) < 0.005
    assert np.linalg.norm(E[:3, 3]) < 0.02e-3
    E = np.linalg.inv(T_true) @ reg.T_a_b
    assert np.linalg.norm(E[:3, 3]) < 0.3e-3  # as accurate as SIFT's, not the 1 mm prediction
    assert reg.n_matches > 0.95 * ref.n_matches
    assert reg.n_tried <= ref.n_tried  # points predicted outside view 1 are not correlated
    assert reg.error_mean_mm < ref.error_mean_mm + 0.002
    with pytest.raises(ValueError, match="rows"):
        M.register_views(lefts[0], clouds[0], lefts[1], clouds[1], predicted_uv=pred[:10])
