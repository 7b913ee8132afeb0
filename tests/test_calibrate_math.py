"""Calibration math on synthetic data: known cameras, known mount, projected corners + noise."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from peghole_cli.camera import brown_conrady
from peghole_cli.config import Config
from peghole_cli.planning.views import board_outline
from peghole_cli.scene.target import make_target, placed_T_base_target
from peghole_cli.scene.tool import T_left_right, nominal_T_flange_camera
from peghole_cli.vision import calibration as cal
from peghole_cli.vision.viewpoints import PinholeView, calibration_viewpoints, van_der_corput

W, H = 1280, 720
K_TRUE = np.array([[641.3, 0.0, 637.2], [0.0, 640.6, 361.9], [0.0, 0.0, 1.0]])
DIST_TRUE = np.array([0.02, -0.01, 0.0005, -0.0003, 0.0])


def synthetic_views(n=30, noise_px=0.02, seed=0):
    """Flange poses and noisy corner pixels of both imagers for the default scene geometry."""
    cfg = Config()
    target = make_target(cfg.scene.target)
    T_base_board = placed_T_base_target(target)
    T_lr = T_left_right(cfg.camera) @ cal.pose(Rotation.from_euler("xyz", [0.2, -0.1, 0.3],
                                                                     degrees=True).as_matrix(),
                                               [0.0003, -0.0002, 0.0001])
    X = nominal_T_flange_camera(cfg.camera) @ cal.pose(
        Rotation.from_euler("xyz", [1.0, -0.5, 2.0], degrees=True).as_matrix(),
        [0.002, -0.001, 0.003])
    view = PinholeView(K_TRUE, W, H, T_lr)
    T_cams = calibration_viewpoints(T_base_board, board_outline(target), view, n, 0.3, 30.0,
                                    np.array([0.0, -1.0, 0.0]))
    rng = np.random.default_rng(seed)
    obj = target.corners_target_m
    flanges, pl, pr = [], [], []
    for T in T_cams:
        p_cam = cal.transform(cal.inv(T) @ T_base_board, obj)
        pl.append(brown_conrady(p_cam, K_TRUE, DIST_TRUE)
                  + noise_px * rng.standard_normal((len(obj), 2)))
        p_r = cal.transform(cal.inv(T_lr), p_cam)
        pr.append(brown_conrady(p_r, K_TRUE, DIST_TRUE)
                  + noise_px * rng.standard_normal((len(obj), 2)))
        flanges.append(T @ cal.inv(X))
    return obj, flanges, pl, pr, X, T_lr, T_base_board


def test_stereo_and_hand_eye_recover_the_truth():
    obj, flanges, pl, pr, X, T_lr, T_board = synthetic_views()
    fit = cal.calibrate_stereo(obj, pl, pr, (W, H))
    for cam in (fit.left, fit.right):
        assert np.abs(cam.K - K_TRUE).max() < 0.3
        assert np.abs(cam.dist[:4] - DIST_TRUE[:4]).max() < 2e-3
        assert cam.rms_px < 0.03  # noise is 0.02 px per axis: 0.028 px RMS Euclidean
    dT = cal.inv(T_lr) @ cal.inv(fit.T_right_left)  # T_left_right estimate vs truth
    assert np.linalg.norm(dT[:3, 3]) < 2e-4
    he = cal.calibrate_hand_eye(flanges, fit, obj, pl, pr)
    dX = cal.inv(X) @ he.T_flange_cam
    assert np.linalg.norm(dX[:3, 3]) < 1e-4
    assert cal.rotation_angle_rad(dX[:3, :3]) < np.deg2rad(0.01)
    assert set(he.per_method_mm) == set(cal.HAND_EYE_METHODS)
    assert he.consistency_mm < 0.05
    assert np.linalg.norm(he.T_base_board[:3, 3] - T_board[:3, 3]) < 2e-4


def test_refinement_beats_the_closed_form_methods():
    obj, flanges, pl, pr, X, *_ = synthetic_views(noise_px=0.1, seed=3)
    fit = cal.calibrate_stereo(obj, pl, pr, (W, H))
    raw = cal.calibrate_hand_eye(flanges, fit, obj, pl, pr, refine=False)
    ref = cal.calibrate_hand_eye(flanges, fit, obj, pl, pr, refine=True)
    assert ref.reprojection_px <= raw.reprojection_px + 1e-9
    assert ref.method.endswith("+NLLS")


def test_triangulated_board_has_the_board_shape():
    obj, flanges, pl, pr, *_ = synthetic_views(noise_px=0.0)
    fit = cal.calibrate_stereo(obj, pl, pr, (W, H))
    p = cal.triangulate(fit, pl[0], pr[0])
    T = cal.rigid_fit(obj, p)
    assert np.abs(cal.transform(T, obj) - p).max() < 1e-5


@settings(max_examples=30, deadline=None)
@given(st.lists(st.floats(-3.0, 3.0), min_size=3, max_size=3),
       st.lists(st.floats(-1.0, 1.0), min_size=3, max_size=3))
def test_rigid_fit_recovers_any_rigid_transform(rotvec, t):
    rng = np.random.default_rng(1)
    p = rng.normal(size=(20, 3))
    T = cal.pose(Rotation.from_rotvec(rotvec).as_matrix(), t)
    assert np.allclose(cal.rigid_fit(p, cal.transform(T, p)), T, atol=1e-9)


def test_project_matches_opencv():
    rng = np.random.default_rng(2)
    p = rng.uniform([-0.2, -0.1, 0.2], [0.2, 0.1, 0.5], size=(50, 3))
    ours = brown_conrady(p, K_TRUE, DIST_TRUE)
    cv, _ = cv2.projectPoints(p, np.zeros(3), np.zeros(3), K_TRUE, DIST_TRUE)
    assert np.allclose(ours, cv.reshape(-1, 2), atol=1e-9)


def test_van_der_corput_fills_the_unit_interval_evenly():
    v = np.array([van_der_corput(k, 2) for k in range(1, 64)])
    assert np.allclose(np.sort(v), np.arange(1, 64) / 64)


# ------------------------------------------------------------------ corners on rendered boards


def render_board(T_cam_board: np.ndarray, K: np.ndarray, ss: int = 4, noise_gl: float = 2.0,
                 seed: int = 0) -> np.ndarray:
    """Analytic, antialiased image of the default target (supersampled homography warp)."""
    from peghole_cli.scene.target import PX_PER_SQUARE

    tg = make_target(Config().scene.target)
    sq = tg.config.square_m
    # Texture pixel (c, r) <-> board point (x0 + c * sq / PX, y0 + r * sq / PX).
    x0, y0 = tg.x_range_m[0], tg.y_range_m[0]
    A = np.array([[sq / PX_PER_SQUARE, 0.0, x0], [0.0, sq / PX_PER_SQUARE, y0], [0.0, 0.0, 1.0]])
    H_board = K @ np.column_stack([T_cam_board[:3, 0], T_cam_board[:3, 1], T_cam_board[:3, 3]])
    S = np.diag([ss, ss, 1.0]) @ np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])
    Hm = np.array([[1.0, 0, -0.5], [0, 1.0, -0.5], [0, 0, 1.0]]) @ S @ H_board @ A
    Hm = Hm @ np.array([[1.0, 0, 0.5], [0, 1.0, 0.5], [0, 0, 1.0]])
    big = cv2.warpPerspective(tg.texture.astype(np.float32), Hm, (W * ss, H * ss),
                              flags=cv2.INTER_LINEAR, borderValue=60.0)
    img = np.asarray(cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA), np.float32)
    noise = np.asarray(np.random.default_rng(seed).standard_normal(img.shape), np.float32)
    img += noise_gl * noise
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)


@pytest.mark.parametrize("roll_deg", [0.0, 90.0, 180.0, -120.0])
def test_corners_come_out_in_board_order_at_any_roll(roll_deg):
    cfg = Config().scene.target
    R = Rotation.from_euler("xyz", [180.0 + 12.0, -8.0, roll_deg], degrees=True).as_matrix()
    T_cam_board = cal.pose(R, [-0.054, 0.036, 0.30])
    T_cam_board[:3, 3] -= R @ np.array([0.054, 0.036, 0.0])
    img = render_board(T_cam_board, K_TRUE)
    c = cal.detect_corners(img, cfg.cols, cfg.rows)
    assert c is not None
    truth = brown_conrady(cal.transform(T_cam_board, make_target(cfg).corners_target_m), K_TRUE,
                        np.zeros(5))
    err = np.linalg.norm(c - truth, axis=1)
    assert err.max() < 0.15, err.max()


def test_canonical_order_undoes_any_flip():
    cfg = Config().scene.target
    R = Rotation.from_euler("xyz", [185.0, 5.0, 30.0], degrees=True).as_matrix()
    T_cam_board = cal.pose(R, [0.0, 0.0, 0.3]) @ cal.pose(np.eye(3), [-0.054, -0.036, 0.0])
    img = render_board(T_cam_board, K_TRUE, noise_gl=0.0)
    truth = brown_conrady(cal.transform(T_cam_board, make_target(cfg).corners_target_m), K_TRUE,
                        np.zeros(5)).reshape(cfg.rows, cfg.cols, 2)
    for g in (truth, truth[::-1], truth[:, ::-1], truth[::-1, ::-1]):
        out = cal.canonical_order(g.copy(), img)
        assert out is not None and np.allclose(out, truth.reshape(-1, 2))


def test_no_board_no_corners():
    assert cal.detect_corners(np.full((H, W), 120, np.uint8), 10, 7) is None
