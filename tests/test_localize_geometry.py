"""Hole localisation geometry: stereo matching, the perspective shift of a circle's image, the
local quadric surface and its ray intersection, clustering and the robust mean."""

import cv2
import numpy as np
import pytest

from peghole_cli.camera import Camera
from peghole_cli.dic import StereoRig, synth
from peghole_cli.dic.stereo import epipolar_distance_px, project
from peghole_cli.vision import localize as loc


def rig():
    return StereoRig.from_calibration(synth.d435_like_rig())


def test_epipolar_distance_is_zero_for_true_pairs_and_pixels_off_the_line():
    r = rig()
    X = np.array([[0.01, -0.02, 0.3], [-0.04, 0.03, 0.35]])
    uv_l, uv_r = project(X, r, "left"), project(X, r, "right")
    d = epipolar_distance_px(uv_l, uv_r + [[0.0, 0.0], [0.0, 1.5]], r)
    assert d[0] < 1e-6
    assert d[1] == pytest.approx(1.5, abs=1e-3)  # a horizontal baseline: rows are lines


def test_match_stereo_uses_the_surface_depth_to_reject_a_hole_on_the_same_row():
    r = rig()
    # two holes on one image row: each left centroid has both right ones on its epipolar line
    X = np.array([[-0.03, 0.0, 0.3], [0.03, 0.0, 0.3]])
    uv_l, uv_r = project(X, r, "left"), project(X, r, "right")[::-1]  # right in swapped order
    pairs = loc.match_stereo(uv_l, uv_r, r, max_epipolar_px=1.0, depth_range_m=(0.1, 2.0),
                             expected_depth_m=np.array([0.3, 0.3]), max_depth_error_m=0.01)
    assert pairs == [(0, 1), (1, 0)]
    # without the depth check the wrong, nearer pairing is as good on the epipolar line
    loose = loc.match_stereo(uv_l, uv_r, r, max_epipolar_px=1.0, depth_range_m=(0.1, 2.0))
    assert len(loose) == 2


def test_circle_centre_shift_matches_the_fitted_ellipse_of_a_projected_circle():
    K = np.array([[640.0, 0, 639.5], [0, 640.0, 359.5], [0, 0, 1]])
    c = np.array([0.05, -0.03, 0.30])
    n = cv2.Rodrigues(np.array([0.5, 0.2, 0.0]))[0] @ [0.0, 0.0, -1.0]  # tilted ~31°
    shift = loc.circle_centre_shift_px(c, n, 0.0062, Camera(K, np.zeros(5)))
    u = np.cross(n, [1.0, 0, 0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    th = np.linspace(0, 2 * np.pi, 2000, endpoint=False)
    P = c + 0.0062 * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v)
    uv = P[:, :2] / P[:, 2:3] * 640.0 + K[:2, 2]
    (ex, ey), _, _ = cv2.fitEllipse(uv.astype(np.float32))
    c_img = c[:2] / c[2] * 640.0 + K[:2, 2]
    np.testing.assert_allclose(shift, c_img - [ex, ey], atol=2e-3)
    assert 0.05 < np.linalg.norm(shift) < 0.5  # the effect is real at this size and tilt
    # facing the camera squarely on the optical axis there is no shift
    s0 = loc.circle_centre_shift_px(np.array([0.0, 0.0, 0.3]), np.array([0, 0, -1.0]), 0.0062,
                                    Camera(K, np.zeros(5)))
    assert np.linalg.norm(s0) < 1e-9


def cylinder_ring(R_m=0.12, r_in=0.009, r_out=0.018, noise=2e-5, seed=0):
    """Points of a cylinder (axis y, top at z = 0 under the origin) in an annulus about it."""
    rng = np.random.default_rng(seed)
    x, y = rng.uniform(-r_out, r_out, (2, 4000))
    rho = np.hypot(x, y)
    x, y = x[(rho >= r_in) & (rho <= r_out)], y[(rho >= r_in) & (rho <= r_out)]
    z = np.sqrt(R_m**2 - x**2) - R_m + rng.normal(0, noise, len(x))
    return np.column_stack([x, y, z])


def test_quadric_ring_fit_is_unbiased_on_a_bend_where_a_plane_is_not():
    P = cylinder_ring()
    c = np.array([0.0004, -0.0003, 0.0015])  # a centre estimate a little off the surface
    q = loc.fit_local_surface(P, c, 0.009, 0.018, normal_hint=np.array([0, 0, 1.0]))
    p = loc.fit_local_surface(P, c, 0.009, 0.018, normal_hint=np.array([0, 0, 1.0]),
                              quadratic=False)
    top = q.project(c)
    assert abs(np.hypot(top[0], top[2] + 0.12) - 0.12) < 3e-6  # on the cylinder
    assert np.linalg.norm(top[:2] - c[:2]) < 1e-5
    assert loc.angle_deg(q.normal_at(top), [top[0], 0, top[2] + 0.12]) < 0.02
    assert q.rms_m < 3e-5
    # the plane through the ring sits ~<rho^2>/(4 R) = 0.4 mm below the top
    assert p.project(c)[2] < -0.3e-3
    # a ray down onto the quadric lands on the cylinder
    hit = q.intersect(np.array([0.002, 0.001, 0.3]), np.array([0.0, 0.0, -1.0]))
    assert hit[2] == pytest.approx(np.sqrt(0.12**2 - 0.002**2) - 0.12, abs=5e-6)


def test_ring_fit_rejects_the_points_of_the_hole_wall():
    P = cylinder_ring(R_m=1e6)  # flat
    rng = np.random.default_rng(1)
    wall = np.column_stack([0.0095 * np.cos(t := rng.uniform(0, 6.3, 60)), 0.0095 * np.sin(t),
                            rng.uniform(-2e-3, 0, 60)])
    s = loc.fit_local_surface(np.vstack([P, wall]), np.zeros(3), 0.009, 0.018,
                              normal_hint=np.array([0, 0, 1.0]))
    assert loc.angle_deg(s.normal_at(np.zeros(3)), [0, 0, 1.0]) < 0.02
    assert abs(s.project(np.zeros(3))[2]) < 5e-6
    with pytest.raises(ValueError, match="annulus|points"):
        loc.fit_local_surface(P, np.array([1.0, 0, 0]), 0.009, 0.018)


def test_clusters_and_robust_mean():
    rng = np.random.default_rng(2)
    a = np.array([0.1, 0.0, 0.3]) + rng.normal(0, 1e-4, (6, 3))
    b = np.array([0.14, 0.0, 0.3]) + rng.normal(0, 1e-4, (5, 3))
    pts = np.vstack([a[:3], b[:2], a[3:], b[2:]])
    lab = loc.cluster_points(pts, 0.005)
    assert list(lab) == [0, 0, 0, 1, 1, 0, 0, 0, 1, 1, 1]
    outlier = np.vstack([a, [[0.1, 0.0, 0.303]]])
    m, w = loc.robust_mean(outlier)
    assert np.linalg.norm(m - a.mean(0)) < 1e-5
    assert w[-1] == 0.0


def test_hole_frame_and_eq4():
    a = np.array([0.0, 0.3, 1.0]) / np.linalg.norm([0.0, 0.3, 1.0])
    T = loc.hole_frame(np.array([0.5, 0.1, 0.05]), a)
    np.testing.assert_allclose(T[:3, 2], a)
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-12)
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
    F = np.eye(4)
    F[:3, 3] = [0.4, 0, 0.5]
    X = np.eye(4)
    X[:3, 3] = [0, 0, 0.1]
    np.testing.assert_allclose(loc.T_base_camera0(F, X)[:3, 3], [0.4, 0, 0.6])
