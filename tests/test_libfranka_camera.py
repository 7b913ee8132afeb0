"""The D435 driver on real librealsense: a software_device with infrared streams 1 and 2, its
recording to .db3 (librealsense 2.59's format) and that recording's playback -- all through the
same `RealsenseStereo` a D435 uses.  No emulator needed: the frames are made here."""

from __future__ import annotations

import numpy as np
import pytest

rs = pytest.importorskip("pyrealsense2", reason="pip install 'peghole[panda]'")

from backends.libfranka_stub.camera import FileSource, RealsenseStereo, SoftwareSource  # noqa: E402
from peghole_cli.interfaces import CameraIntrinsics, Extrinsics, StereoCalibration  # noqa: E402

W, H = 96, 64


def calibration() -> StereoCalibration:
    left = CameraIntrinsics(W, H, 80.0, 81.0, 47.5, 31.5, (0.01, -0.02, 0.0, 0.0, 0.0))
    right = CameraIntrinsics(W, H, 80.5, 81.5, 48.0, 31.0, (0.0, 0.0, 0.0, 0.0, 0.0))
    c, s = np.cos(0.01), np.sin(0.01)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])
    return StereoCalibration(left, right, Extrinsics(R, np.array([-0.05, 0.001, 0.0])))


class Frames:
    """Seeded stereo pairs with their robot time [ms], as the emulator's cell port serves them."""

    def __init__(self):
        self.rng = np.random.default_rng(3)
        self.served = []

    def __call__(self):
        left = self.rng.integers(0, 256, (H, W), dtype=np.uint8)
        right = np.roll(left, -5, axis=1)
        t_ms = 1000.0 + 7 * len(self.served)
        self.served.append((left, right, t_ms))
        return left.copy(), right.copy(), t_ms


def test_software_device_serves_the_pair_with_its_calibration_and_time_stamps():
    frames = Frames()
    cam = RealsenseStereo(SoftwareSource(rs, calibration(), frames))
    try:
        cal = cam.device_calibration()
        ref = calibration()
        assert (cal.left.fx, cal.left.ppy, cal.right.fy) == (ref.left.fx, ref.left.ppy,
                                                             ref.right.fy)
        np.testing.assert_allclose(cal.left.coeffs, ref.left.coeffs, atol=1e-7)
        np.testing.assert_allclose(cal.right_from_left.R_to_from, ref.right_from_left.R_to_from,
                                   atol=1e-7)
        np.testing.assert_allclose(cal.right_from_left.t_to_from_m, ref.right_from_left.t_to_from_m,
                                   atol=1e-7)
        for k in range(4):
            f = cam.capture()
            left, right, t_ms = frames.served[k]
            np.testing.assert_array_equal(f.left, left)
            np.testing.assert_array_equal(f.right, right)
            assert f.time_ns == int(t_ms * 1e6)  # the frame's own stamp
    finally:
        cam.close()


def test_a_db3_recording_plays_back_bit_equal_through_the_same_driver(tmp_path):
    path = str(tmp_path / "cell.db3")
    frames = Frames()
    cam = RealsenseStereo(SoftwareSource(rs, calibration(), frames, record_to=path))
    for _ in range(5):
        cam.capture()
    cam.close()
    del cam  # the recorder writes the file when librealsense releases the device
    import gc

    gc.collect()
    play = RealsenseStereo(FileSource(rs, path))
    try:
        cal = play.device_calibration()
        np.testing.assert_allclose(cal.right_from_left.t_to_from_m,
                                   calibration().right_from_left.t_to_from_m, atol=1e-7)
        assert cal.left.width == W and cal.left.fx == pytest.approx(80.0)
        got = [play.capture() for _ in range(3)]
    finally:
        play.close()
    served = {int(t * 1e6): (left, right) for left, right, t in frames.served}
    for f in got:
        left, right = served[f.time_ns]
        np.testing.assert_array_equal(f.left, left)
        np.testing.assert_array_equal(f.right, right)


def test_a_missing_recording_is_one_clear_error(tmp_path):
    from peghole_cli.errors import BackendUnavailable

    with pytest.raises(BackendUnavailable, match="does not exist"):
        FileSource(rs, str(tmp_path / "none.db3"))
