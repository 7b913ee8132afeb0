"""The backend contract suite on pybullet (DIRECT mode, TinyRenderer images)."""

from __future__ import annotations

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
