"""Stereo reconstruction: triangulation of known points, rendered plane and cylinder, PLY."""

import numpy as np
import pytest

from peghole_cli.dic import read_cloud_ply, reconstruct_pair, synth, triangulate, write_cloud_ply
from peghole_cli.dic.stereo import project
from tests import dic_synth as S


def test_triangulation_of_known_points():
    rig = synth.d435_like_rig()
    rng = np.random.default_rng(0)
    X = np.column_stack([rng.uniform(-0.1, 0.1, 200), rng.uniform(-0.05, 0.05, 200),
                         rng.uniform(0.2, 0.5, 200)])  # fmt: skip
    uv_l, uv_r = project(X, rig, "left"), project(X, rig, "right")
    np.testing.assert_allclose(triangulate(uv_l, uv_r, rig), X, atol=1e-9)
    # 0.1 px of disparity error at 0.3 m is Z^2 / (f B) * 0.1 = 0.28 mm of depth
    Xn = triangulate(uv_l, uv_r + [0.1, 0.0], rig)
    dz = Xn[:, 2] - X[:, 2]
    np.testing.assert_allclose(dz, X[:, 2] ** 2 / (640 * 0.05) * 0.1, rtol=0.02)
    assert np.isnan(triangulate([[np.nan, 1.0]], [[1.0, 1.0]], rig)).all()


@pytest.fixture(scope="module")
def plane_scene():
    rig = S.small_rig()
    R = S.rot_y(20)
    plane = synth.Plane(np.array([0.0, 0, 0.3]), R @ [0, 0, -1.0], R @ [1.0, 0, 0], (0.1, 0.07))
    left, right, mask = S.render_stereo(plane, rig, np.eye(4), seed=1)
    return rig, plane, left, right, mask


def test_plane_reconstruction(plane_scene):
    rig, plane, left, right, mask = plane_scene
    pc = reconstruct_pair(left, right, rig, mask=mask)
    assert pc.valid.sum() > 0.95 * (mask[10:-10, 10:-10].sum() / 25) * 0.8
    d = plane.distance(pc.xyz[pc.valid])
    assert np.sqrt(np.mean(d**2)) < 0.1e-3  # f = 400 px here: about 1.6x the D435 noise
    assert abs(d.mean()) < 0.02e-3
    # the grid index is consistent with the pixel positions
    np.testing.assert_array_equal(pc.uv_left[:, 0], pc.uv_left[0, 0] + 5 * pc.grid_ij[:, 1])


def test_cylinder_reconstruction_quadratic_beats_affine():
    rig = S.small_rig()
    cyl = synth.Cylinder(np.array([0.0, 0, 0.38]), np.array([0, 1.0, 0]), 0.08,
                         np.array([0, 0, -1.0]), (0.1, 0.07))  # fmt: skip
    left, right, mask = S.render_stereo(cyl, rig, np.eye(4), seed=3)
    q = reconstruct_pair(left, right, rig, mask=mask, shape="quadratic")
    a = reconstruct_pair(left, right, rig, mask=mask, shape="affine")
    dq = cyl.distance(q.xyz[q.valid])
    da = cyl.distance(a.xyz[a.valid])
    assert q.valid.sum() > 800
    assert np.sqrt(np.mean(dq**2)) < 0.1e-3
    assert abs(dq.mean()) < 0.03e-3
    # affine subsets sit inside the convex surface (towards the axis): a negative bias
    assert da.mean() < -0.05e-3


@pytest.mark.parametrize("binary", [True, False])
def test_cloud_ply_round_trip(plane_scene, tmp_path, binary):
    rig, _, left, right, mask = plane_scene
    pc = reconstruct_pair(left, right, rig, mask=mask, roi=(150, 100, 300, 250))
    path = write_cloud_ply(tmp_path / "cloud.ply", pc, binary=binary)
    back = read_cloud_ply(path)
    np.testing.assert_allclose(back.xyz, pc.xyz[pc.valid], rtol=1e-8)
    np.testing.assert_array_equal(back.grid_ij, pc.grid_ij[pc.valid])
    np.testing.assert_allclose(back.zncc, pc.zncc[pc.valid], rtol=1e-6)


def test_stereo_errors(plane_scene):
    rig, _, left, right, _ = plane_scene
    with pytest.raises(ValueError, match="differ in size"):
        reconstruct_pair(left, right[:, :-2], rig)
    with pytest.raises(ValueError, match="calibration"):
        reconstruct_pair(left[:-8], right[:-8], rig)
    with pytest.raises(ValueError, match="colour"):
        reconstruct_pair(np.dstack([left] * 3), right, rig)
    with pytest.raises(ValueError, match="no grid point"):
        reconstruct_pair(left, right, rig, roi=(0, 0, 3, 3))
    with pytest.raises(TypeError):
        reconstruct_pair(left, right, "not a calibration")
