"""Drivers for the real devices: libfranka's Python bindings and pyrealsense2.

NOT VERIFIED ON HARDWARE.  Written against the documented APIs; the Panda needs libfranka 0.9.2
(its last release for the Panda) and bindings built against it.  Each import error names what to
install.
"""

from __future__ import annotations

import numpy as np

from peghole_cli.errors import BackendUnavailable
from peghole_cli.interfaces import (
    CameraException,
    CameraIntrinsics,
    Extrinsics,
    StereoCalibration,
    StereoFrame,
)


def _require(module: str, hint: str):
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise BackendUnavailable(f"backend libfranka_stub needs {module} ({hint})") from None


class PylibfrankaDriver:
    """libfranka's Robot: joint-velocity control with the internal joint impedance controller."""

    def __init__(self, robot_ip: str):
        self.fr = _require("pylibfranka", "libfranka's Python bindings, built for libfranka 0.9.2 on a Panda")
        self.robot = self.fr.Robot(robot_ip)

    def read_once(self):
        return self.robot.read_once()

    def start_joint_velocity_control(self):
        active = self.robot.start_joint_velocity_control(self.fr.ControllerMode.JointImpedance)
        return _PylibfrankaActive(self.fr, active)

    def stop(self) -> None:
        self.robot.stop()

    def automatic_error_recovery(self) -> None:
        self.robot.automatic_error_recovery()

    def prompt_operator(self, message: str) -> None:
        input(f"{message}, then press Enter ")


class _PylibfrankaActive:
    def __init__(self, fr, active):
        self.fr, self.active = fr, active

    def read_once(self):
        state, duration = self.active.readOnce()
        period = duration.to_sec() if hasattr(duration, "to_sec") else float(duration)
        return state, period

    def write_once(self, dq: np.ndarray, motion_finished: bool) -> None:
        cmd = self.fr.JointVelocities(np.asarray(dq, dtype=float).tolist())
        cmd.motion_finished = bool(motion_finished)
        self.active.writeOnce(cmd)


class RealsenseStereo:
    """The D435's IR pair at full resolution, Y8, emitter off; left imager (index 1) is master."""

    def __init__(self, camera_cfg, serial: str | None, clock):
        rs = _require("pyrealsense2", "pip install pyrealsense2")
        self.clock = clock  # frames are stamped with robot time, as every backend's
        self.rs = rs
        self.pipeline = rs.pipeline()
        cfg = rs.config()
        if serial:
            cfg.enable_device(serial)
        w, h = camera_cfg.width_px, camera_cfg.height_px
        cfg.enable_stream(rs.stream.infrared, 1, w, h, rs.format.y8, 30)
        cfg.enable_stream(rs.stream.infrared, 2, w, h, rs.format.y8, 30)
        profile = self.pipeline.start(cfg)
        depth = profile.get_device().first_depth_sensor()
        if depth.supports(rs.option.emitter_enabled):
            depth.set_option(rs.option.emitter_enabled, 0)
        self.left_profile = profile.get_stream(rs.stream.infrared, 1).as_video_stream_profile()
        self.right_profile = profile.get_stream(rs.stream.infrared, 2).as_video_stream_profile()

    @staticmethod
    def _intrinsics(p) -> CameraIntrinsics:
        i = p.get_intrinsics()
        return CameraIntrinsics(i.width, i.height, i.fx, i.fy, i.ppx, i.ppy, tuple(i.coeffs[:5]))

    def device_calibration(self) -> StereoCalibration:
        ext = self.left_profile.get_extrinsics_to(self.right_profile)
        R = np.array(ext.rotation, dtype=float).reshape(3, 3).T  # librealsense: column-major
        return StereoCalibration(self._intrinsics(self.left_profile),
                                 self._intrinsics(self.right_profile),
                                 Extrinsics(R, np.array(ext.translation, dtype=float)))

    def capture(self) -> StereoFrame:
        frames = self.pipeline.wait_for_frames()
        left, right = frames.get_infrared_frame(1), frames.get_infrared_frame(2)
        if not left or not right:
            raise CameraException("the D435 delivered an incomplete IR pair")
        return StereoFrame(np.asanyarray(left.get_data()).copy(),
                           np.asanyarray(right.get_data()).copy(), int(self.clock()))

    def close(self) -> None:
        self.pipeline.stop()
