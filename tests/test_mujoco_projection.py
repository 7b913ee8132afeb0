"""The rendered stereo pair agrees with the nominal camera model (full 1280 x 720 resolution)."""

from __future__ import annotations

import numpy as np
import pytest

import backends.mujoco  # noqa: F401  (MUJOCO_GL before mujoco is imported)
from peghole_cli.config import Config
from peghole_cli.control.ik import ik
from peghole_cli.control.model import PandaModel
from peghole_cli.scene.tool import nominal_T_flange_camera

pytest.importorskip("mujoco")


@pytest.fixture(scope="module")
def view():
    """Camera 300 mm above the workpiece, looking down; one stereo capture."""
    from backends.mujoco.backend import MujocoBackend

    cfg = Config()
    b = MujocoBackend(cfg)
    model = PandaModel.from_config(cfg)
    T_fc = nominal_T_flange_camera(cfg.camera)
    T_bw = b.ground_truth().T_base_workpiece
    T_bc = np.eye(4)
    T_bc[:3, :3] = T_bw[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    T_bc[:3, 3] = T_bw[:3, 3] + [0.0, 0.0, 0.07 + 0.30]
    res = ik(model, T_bc, cfg.robot.q_home_rad, T_fc)
    assert res.converged
    b._set_joint_positions(res.q)
    frame = b.camera.capture()
    yield b, model, T_fc, frame
    b.close()


def _disc_mean(img, uv, r_px):
    H, W = img.shape
    v, u = np.mgrid[0:H, 0:W]
    mask = (u - uv[0]) ** 2 + (v - uv[1]) ** 2 <= r_px**2
    return float(img[mask].mean())


def test_true_hole_centres_project_into_dark_holes(view):
    b, model, T_fc, frame = view
    cal = b.camera.device_calibration()
    T_base_left = model.fk(b.robot.read_once().q, T_fc)
    T_left_right = np.linalg.inv(cal.right_from_left.T)
    for img, T_base_cam, intr in ((frame.left, T_base_left, cal.left),
                                  (frame.right, T_base_left @ T_left_right, cal.right)):
        for hole in b.ground_truth().holes:
            p = np.linalg.inv(T_base_cam) @ hole.T_base_hole[:, 3]
            uv = (intr.K @ (p[:3] / p[2]))[:2]
            r_px = 0.5 * hole.diameter_m * intr.fx / p[2]
            assert 0 < uv[0] < intr.width and 0 < uv[1] < intr.height
            assert _disc_mean(img, uv, 0.6 * r_px) < 20.0  # hole: dark everywhere inside
            ring = (_disc_mean(img, uv, 2.5 * r_px) * 2.5**2
                    - _disc_mean(img, uv, 1.3 * r_px) * 1.3**2)
            assert ring / (2.5**2 - 1.3**2) > 60.0  # speckled sheet around it


def test_images_are_ir_like(view):
    *_, frame = view
    for img in (frame.left, frame.right):
        assert img.shape == (720, 1280) and img.dtype == np.uint8
        assert 0 < np.percentile(img, 1) and np.percentile(img, 99.9) < 255  # no clipping


def test_calibration_target_renders_with_detectable_exact_corners(view):
    """OpenCV finds every inner corner within a fraction of a pixel of its true projection."""
    import cv2

    b, model, T_fc, _ = view
    b.place_calibration_target(True)
    try:
        tg, T_bt = b.scene.target, b.ground_truth().T_base_target
        T_bc = np.eye(4)
        T_bc[:3, :3] = T_bt[:3, :3] @ np.diag([1.0, -1.0, -1.0])
        T_bc[:3, 3] = (T_bt @ np.r_[tg.centre_target_m, 1.0])[:3] + [0.0, 0.0, 0.30]
        res = ik(model, T_bc, b.config.robot.q_home_rad, T_fc)
        assert res.converged
        b._set_joint_positions(res.q)
        left = b.camera.capture().left
    finally:
        b.place_calibration_target(False)
    cfg = b.config.scene.target
    ok, corners = cv2.findChessboardCorners(left, (cfg.cols, cfg.rows))
    assert ok
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-4)
    found = cv2.cornerSubPix(left, corners, (5, 5), (-1, -1), crit).reshape(-1, 2)
    K = b.camera.device_calibration().left.K
    P = (np.linalg.inv(model.fk(res.q, T_fc)) @ T_bt
         @ np.c_[tg.corners_target_m, np.ones(len(found))].T)
    uv = (K @ (P[:3] / P[2]))[:2].T
    err = np.linalg.norm(found[:, None] - uv[None], axis=2).min(axis=1)
    assert err.max() < 0.3


def test_rendered_hole_is_centred_on_the_geometric_hole(monkeypatch):
    """Close-up (120 mm, face-on) of a hole painted on a blank sheet: the centroid of the dark
    disc projects the true hole centre to 0.01 mm (the texture's half-texel convention; it was
    0.03 mm off before)."""
    import peghole_cli.scene.workpiece as wp
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.scene.speckle import WHITE_GL

    monkeypatch.setattr(wp, "speckle_image", lambda w, h, *a, **k: np.full((h, w), WHITE_GL,
                                                                            np.uint8))
    cfg = Config()
    b = MujocoBackend(cfg)
    try:
        model = PandaModel.from_config(cfg)
        T_fc = nominal_T_flange_camera(cfg.camera)
        intr = b.camera.device_calibration().left
        for hole in b.ground_truth().holes[:2]:
            T_h = hole.T_base_hole
            T_bc = np.eye(4)
            T_bc[:3, :3] = T_h[:3, :3] @ np.diag([1.0, -1.0, -1.0])
            T_bc[:3, 3] = T_h[:3, 3] + 0.12 * T_h[:3, 2]
            res = ik(model, T_bc, cfg.robot.q_home_rad, T_fc)
            assert res.converged
            b._set_joint_positions(res.q)
            img = b.camera.capture().left.astype(float)
            T_base_cam = model.fk(b.robot.read_once().q, T_fc)
            p = np.linalg.inv(T_base_cam) @ T_h[:, 3]
            uv = (intr.K @ (p[:3] / p[2]))[:2]
            r_px = 0.5 * hole.diameter_m * intr.fx / p[2]
            v, u = np.mgrid[0:img.shape[0], 0:img.shape[1]]
            near = np.hypot(u - uv[0], v - uv[1]) < 1.2 * r_px
            lo = np.median(img[np.hypot(u - uv[0], v - uv[1]) < 0.5 * r_px])
            hi = np.median(img[near & (np.hypot(u - uv[0], v - uv[1]) > 1.1 * r_px)])
            w = np.clip((hi - img) / (hi - lo), 0.0, 1.0) * near  # coverage of the dark disc
            c = np.array([(w * u).sum(), (w * v).sum()]) / w.sum()
            err_mm = np.linalg.norm(c - uv) * p[2] / intr.fx * 1e3
            assert err_mm < 0.01, err_mm
    finally:
        b.close()
