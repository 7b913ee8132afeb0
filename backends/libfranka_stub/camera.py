"""The D435's IR pair through librealsense (pyrealsense2): a camera, a recording, or the emulator.

One driver, `RealsenseStereo`, for three sources of librealsense frames:
- `DeviceSource`: a D435 (infrared 1 = left imager, the master; 2 = right; Y8; emitter off);
- `FileSource`: a RealSense recording (``.bag`` or librealsense 2.59's ``.db3``) played back with
  ``config.enable_device_from_file``, not in real time, so every frame is seen;
- `SoftwareSource`: a librealsense ``software_device`` with the two infrared streams (intrinsics,
  extrinsics registered between them), fed with the frames the FCI emulator renders.

Intrinsics and extrinsics always come from librealsense's stream profiles (``get_intrinsics``,
``get_extrinsics_to``); a frame's time stamp is the frame's own (``get_timestamp``, ms), not a
counter of ours.  An optional recorder (``record_to``) writes what a software device serves to a
``.db3`` file that `FileSource` plays back.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np

from peghole_cli.errors import BackendUnavailable
from peghole_cli.interfaces import (
    CameraException,
    CameraIntrinsics,
    Extrinsics,
    StereoCalibration,
    StereoFrame,
)

WAIT_MS = 5000


def import_rs():
    try:
        import pyrealsense2 as rs
    except ImportError:
        raise BackendUnavailable("the RealSense camera needs pyrealsense2: "
                                 "pip install 'peghole[panda]'") from None
    return rs


def _to_rs_intrinsics(rs, c: CameraIntrinsics):
    i = rs.intrinsics()
    i.width, i.height, i.fx, i.fy, i.ppx, i.ppy = c.width, c.height, c.fx, c.fy, c.ppx, c.ppy
    i.model = rs.distortion.brown_conrady
    i.coeffs = [float(v) for v in c.coeffs]
    return i


class DeviceSource:
    def __init__(self, rs, width: int, height: int, fps: int, serial: str | None):
        self.rs = rs
        if len(rs.context().query_devices()) == 0:
            raise BackendUnavailable("no RealSense camera is connected")
        self.pipeline = rs.pipeline()
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        cfg.enable_stream(rs.stream.infrared, 1, width, height, rs.format.y8, fps)
        cfg.enable_stream(rs.stream.infrared, 2, width, height, rs.format.y8, fps)
        try:
            self.profile = self.pipeline.start(cfg)
        except RuntimeError as exc:
            raise BackendUnavailable(f"the RealSense camera cannot stream IR {width}x{height}"
                                     f"@{fps}: {exc}") from None
        depth = self.profile.get_device().first_depth_sensor()
        if depth.supports(rs.option.emitter_enabled):
            depth.set_option(rs.option.emitter_enabled, 0)  # no dot pattern on the speckles
        self.profiles = [self.profile.get_stream(rs.stream.infrared, i).as_video_stream_profile()
                         for i in (1, 2)]
        self.serial = self.profile.get_device().get_info(rs.camera_info.serial_number)

    def frames(self):
        try:
            fs = self.pipeline.wait_for_frames(WAIT_MS)
        except RuntimeError as exc:
            raise CameraException(f"the RealSense camera delivered no frames: {exc}") from None
        return fs.get_infrared_frame(1), fs.get_infrared_frame(2)

    def close(self) -> None:
        self.pipeline.stop()


class FileSource(DeviceSource):
    def __init__(self, rs, path: str):
        from pathlib import Path

        if not Path(path).is_file():
            raise BackendUnavailable(f"RealSense recording {path} does not exist")
        self.rs = rs
        self.pipeline = rs.pipeline()
        cfg = rs.config()
        cfg.enable_device_from_file(str(path), repeat_playback=False)
        try:
            self.profile = self.pipeline.start(cfg)
        except RuntimeError as exc:
            raise BackendUnavailable(f"cannot play back {path}: {exc}") from None
        self.profile.get_device().as_playback().set_real_time(False)
        try:
            self.profiles = [
                self.profile.get_stream(rs.stream.infrared, i).as_video_stream_profile()
                for i in (1, 2)]
        except RuntimeError:
            raise BackendUnavailable(f"{path} has no infrared 1 and 2 streams") from None
        self.serial = self.profile.get_device().get_info(rs.camera_info.serial_number)

    def frames(self):
        # playback delivers what was recorded; skip a set whose pair is incomplete or mismatched
        for _ in range(8):
            try:
                fs = self.pipeline.wait_for_frames(WAIT_MS)
            except RuntimeError:
                raise CameraException("the RealSense recording has no more IR pairs") from None
            left, right = fs.get_infrared_frame(1), fs.get_infrared_frame(2)
            if left and right and left.get_timestamp() == right.get_timestamp():
                return left, right
        raise CameraException("the RealSense recording has no matched IR pair")


class SoftwareSource:
    """A librealsense software_device serving frames that ``fetch() -> (left, right, time_ms)``
    returns (the emulator's renders)."""

    def __init__(self, rs, calibration: StereoCalibration, fetch, fps: int = 30,
                 serial: str = "FCI-EMULATOR", record_to: str | None = None):
        self.rs, self.fetch = rs, fetch
        self.dev = rs.software_device()
        self.dev.register_info(rs.camera_info.name, "Intel RealSense D435 (peghole FCI emulator)")
        self.dev.register_info(rs.camera_info.serial_number, serial)
        self.sensor = self.dev.add_sensor("Stereo Module")
        self.profiles = []
        for idx, intr in ((1, calibration.left), (2, calibration.right)):
            vs = rs.video_stream()
            vs.type, vs.index, vs.uid = rs.stream.infrared, idx, idx
            vs.width, vs.height, vs.fps = intr.width, intr.height, fps
            vs.bpp, vs.fmt = 1, rs.format.y8
            vs.intrinsics = _to_rs_intrinsics(rs, intr)
            self.profiles.append(self.sensor.add_video_stream(vs).as_video_stream_profile())
        ext = rs.extrinsics()
        ext.rotation = calibration.right_from_left.R_to_from.T.ravel().tolist()  # column-major
        ext.translation = calibration.right_from_left.t_to_from_m.tolist()
        self.profiles[0].register_extrinsics_to(self.profiles[1], ext)
        self.recorder = rs.recorder(record_to, self.dev) if record_to else None
        self.serial = serial
        self._cv = threading.Condition()
        self._got: dict[int, tuple[int, Any]] = {}  # stream index -> (frame number, frame)
        self._n = 0
        self._keep: list = []
        self.sensor.open(self.profiles)
        self.sensor.start(self._on_frame)

    def _on_frame(self, frame) -> None:
        with self._cv:
            vf = frame.as_video_frame()
            self._got[vf.get_profile().stream_index()] = (vf.get_frame_number(), frame)
            self._cv.notify_all()

    def frames(self):
        left, right, time_ms = self.fetch()
        self._n += 1
        n = self._n
        self._keep = [left, right]  # librealsense reads the pixels after on_video_frame returns
        with self._cv:
            self._got.clear()
        for profile, img in zip(self.profiles, self._keep):
            f = self.rs.software_video_frame()
            f.pixels, f.stride, f.bpp = img, img.shape[1], 1
            f.timestamp, f.frame_number = float(time_ms), n
            f.domain = self.rs.timestamp_domain.hardware_clock
            f.profile = profile
            self.sensor.on_video_frame(f)
        with self._cv:
            ok = self._cv.wait_for(lambda: all(self._got.get(i, (0,))[0] == n for i in (1, 2)),
                                   timeout=WAIT_MS / 1000)
            if not ok:
                raise CameraException("the software device delivered an incomplete IR pair")
            return self._got[1][1], self._got[2][1]

    def close(self) -> None:
        try:
            self.sensor.stop()
            self.sensor.close()
        except RuntimeError:
            pass
        self.recorder = None


class RealsenseStereo:
    """`interfaces.StereoCamera` over one of the sources above."""

    def __init__(self, source):
        self.source = source

    @staticmethod
    def _intrinsics(p) -> CameraIntrinsics:
        i = p.get_intrinsics()
        c = [float(v) for v in i.coeffs[:5]]
        return CameraIntrinsics(i.width, i.height, i.fx, i.fy, i.ppx, i.ppy,
                                (c[0], c[1], c[2], c[3], c[4]))

    def device_calibration(self) -> StereoCalibration:
        left, right = self.source.profiles
        ext = left.get_extrinsics_to(right)
        R = np.array(ext.rotation, dtype=float).reshape(3, 3).T  # librealsense: column-major
        return StereoCalibration(self._intrinsics(left), self._intrinsics(right),
                                 Extrinsics(R, np.array(ext.translation, dtype=float)))

    def capture(self) -> StereoFrame:
        left, right = self.source.frames()
        if not left or not right:
            raise CameraException("the camera delivered an incomplete IR pair")
        L = np.asanyarray(left.get_data()).copy()
        R = np.asanyarray(right.get_data()).copy()
        return StereoFrame(L, R, int(round(left.get_timestamp() * 1e6)))

    def close(self) -> None:
        self.source.close()
