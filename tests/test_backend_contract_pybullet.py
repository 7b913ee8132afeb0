"""The backend contract suite on pybullet (DIRECT mode, TinyRenderer images)."""

from __future__ import annotations

from typing import Literal

import pytest

pytest.importorskip("pybullet")

from tests.backend_contract import SimulatedBackendContract, contract_config  # noqa: E402


class TestPybulletBackend(SimulatedBackendContract):
    @pytest.fixture(scope="class")
    @classmethod
    def make_backend(cls):
        from backends.pybullet.backend import PybulletBackend

        made = []

        def make(seed: int = 0):
            made.append(PybulletBackend(contract_config(seed, kind="pybullet")))
            return made[-1]

        yield make
        for b in made:
            b.close()


def test_holes_image_where_the_ground_truth_projects():
    """Camera mount, projection (incl. TinyRenderer's pixel convention) and texture orientation:
    the true hole centres, projected with the nominal K, fall on the dark hole discs."""
    import numpy as np

    from backends.pybullet.backend import PybulletBackend

    camera = {"width_px": 320, "height_px": 180, "fx_px": 160.0, "fy_px": 160.0,
              "noise_sigma_gl": 0.0}
    with PybulletBackend(contract_config(0, kind="pybullet", camera=camera)) as b:
        b._set_joint_positions(np.array([0.0, 0.2, 0.0, -1.9, 0.0, 2.1, 0.785398]))
        left = b.camera.capture().left
        K = b.camera.device_calibration().left.K
        gt = b.ground_truth()
        T_cam_base = np.linalg.inv(b.robot.read_once().O_T_EE @ gt.T_flange_camera)
        seen = 0
        for hole in gt.holes:
            p_cam = (T_cam_base @ hole.T_base_hole[:, 3])[:3]
            u, v = np.rint((K @ p_cam / p_cam[2])[:2]).astype(int)
            if 2 <= u < 318 and 2 <= v < 178:
                seen += 1
                assert left[v - 1:v + 2, u - 1:u + 2].max() < 40, (u, v)
        assert seen >= 3
        assert np.median(left) > 40  # the speckle around the holes is not all dark


def _view_pair(renderer: Literal["auto", "egl", "tiny"], **camera):
    """A noise-free left image of the same view, rendered by ``renderer``."""
    import numpy as np

    from backends.pybullet.backend import PybulletBackend
    from backends.pybullet.config import PybulletBackendConfig

    cam = {**{"width_px": 320, "height_px": 180, "fx_px": 160.0, "fy_px": 160.0,
              "noise_sigma_gl": 0.0}, **camera}
    cfg = contract_config(0, kind="pybullet", camera=cam)
    PybulletBackendConfig.of(cfg).renderer = renderer
    with PybulletBackend(cfg) as b:
        b._set_joint_positions(np.array([0.0, 0.2, 0.0, -1.9, 0.0, 2.1, 0.785398]))
        return b, b.camera.capture().left.astype(np.float64)


def test_egl_and_tiny_renderer_images_agree():
    """The two renderers' pixel conventions: the same view lands on the same pixels (global
    shift well under a pixel; the images differ in filtering, not in geometry)."""
    import cv2

    from backends.pybullet.camera import p

    b, egl = _view_pair("auto")
    if b.camera.renderer != p.ER_BULLET_HARDWARE_OPENGL:
        pytest.skip("the EGL renderer plugin does not load here")
    _, tiny = _view_pair("tiny")
    (dx, dy), response = cv2.phaseCorrelate(tiny, egl)
    assert response > 0.3
    assert abs(dx) < 0.1 and abs(dy) < 0.1, (dx, dy)


def test_egl_tiles_stitch_into_the_untiled_image(monkeypatch):
    """Tiles (the plugin's window is 1024 x 768) are windows of one pinhole: a 320 x 180 image
    rendered in 2 x 2 tiles equals the one rendered whole."""
    import numpy as np

    from backends.pybullet import camera

    b, whole = _view_pair("auto")
    if b.camera.renderer != camera.p.ER_BULLET_HARDWARE_OPENGL:
        pytest.skip("the EGL renderer plugin does not load here")
    monkeypatch.setattr(camera, "EGL_MAX_TILE_PX", (200, 100))
    b, tiled = _view_pair("auto")
    assert len(b.camera._tiles) == 4
    diff = np.abs(tiled - whole)
    assert diff.mean() < 0.5 and np.percentile(diff, 99) <= 8, (diff.mean(), diff.max())


def test_every_workpiece_box_collides():
    """pybullet keeps 16 children per compound: all the scene's boxes are in the world."""
    import pybullet as p

    from backends.pybullet.backend import PybulletBackend

    with PybulletBackend(contract_config(0, kind="pybullet")) as b:
        n = sum(len(p.getCollisionShapeData(w, -1, physicsClientId=b.client))
                for w in b.world.workpiece)
        assert n == len(b.scene.workpiece.boxes) > 16
