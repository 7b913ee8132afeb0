"""View merging: robust rigid fit, and a known camera motion recovered from rendered views."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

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


def test_merge_recovers_known_camera_motion():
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
