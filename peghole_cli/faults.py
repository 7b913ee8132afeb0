"""The fault layer: what a real cell does wrong, injected at the backend boundary (``faults:``).

`FaultyBackend` implements the `Backend`, `Robot` and `StereoCamera` contracts around a real
backend and sits BELOW the recorder (backend -> faults -> RecordingBackend -> pipeline), so a
recording of a faulty run holds what the pipeline saw and replays like any other.  Every draw
comes from one generator seeded by ``(scene.seed, FAULT_STREAM, faults.seed)``: the same config
and the same sequence of calls give the same faults.

What each fault emulates (`peghole_cli.config.FaultsConfig`):

- camera, per capture: a dropped frame is a `CameraTimeout` (librealsense's "Frame didn't arrive
  within 5000"); a stale frame is the previous `StereoFrame` again, its old time stamp; an
  occluded view is a band of one image at one grey level; hidden holes are the image regions of
  chosen true holes filled with the speckle texture beside them, in every view (simulated
  backends: it needs the ground truth); a disconnected camera raises `CameraDisconnected` on
  every capture after the N-th.
- robot, per state: ``tau_J`` plus a constant bias and white noise (what the momentum observer
  and any force check see).  Per control period: a late callback (the controller is not called;
  the robot repeats its last command, as the Panda does, and the next callback gets the summed
  period) and a lost packet (the controller ran; the robot never got its command and repeats
  the last one); ``max_missed_in_row`` periods in a row without a fresh command abort the motion
  with ``communication_constraints_violation``.  A reflex aborts a chosen motion at a chosen
  time with a `ControlException`: the inner robot is stopped (it brakes and enters reflex mode,
  so `automatic_error_recovery` is needed, as on the Panda) and the abort carries the reason.

A backend whose own config has the FCI emulator's fault fields (``emulator_reflex``,
``emulator_loss``: the libfranka cell through the FCI emulator) gets the reflex and the lost
packets there instead, on the wire: `backend_config` writes them into its section before the
backend is made.  The replay backend is never wrapped: it serves what the faulty run recorded.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np

from peghole_cli.camera import Camera
from peghole_cli.config import CameraFaults, Config, RobotFaults
from peghole_cli.errors import ConfigError
from peghole_cli.interfaces import (
    Backend,
    BackendBase,
    CameraDisconnected,
    CameraTimeout,
    ControlCallback,
    ControlException,
    GroundTruth,
    JointVelocities,
    Robot,
    RobotState,
    SimulatorTruth,
    StereoCalibration,
    StereoCamera,
    StereoFrame,
)

FAULT_STREAM = 20  # mixed into the seed: the fault draws never repeat the scene's own streams
_EMULATOR_FIELDS = ("emulator_reflex", "emulator_reflex_motion", "emulator_reflex_at_s",
                    "emulator_loss")


def _emulates_faults(config: Config) -> bool:
    """Whether the backend's own section has the FCI emulator's fault switches, and uses them."""
    bc = config.backend
    fields = type(bc).model_fields
    return (all(f in fields for f in _EMULATOR_FIELDS)
            and getattr(bc, "driver", "fci_emulator") == "fci_emulator")


def backend_config(config: Config) -> Config:
    """The config the backend is made from: on the FCI-emulated cell, the reflex and the lost
    packets go into the emulator's own switches (the fault happens on the wire)."""
    rf = config.faults.robot
    if not _emulates_faults(config) or (not rf.reflex_motion and not rf.lost_probability):
        return config
    update: dict = {}
    if rf.lost_probability:
        update["emulator_loss"] = rf.lost_probability
    if rf.reflex_motion:
        update |= {"emulator_reflex": rf.reflex_reason, "emulator_reflex_motion": rf.reflex_motion,
                   "emulator_reflex_at_s": rf.reflex_at_s}
    return config.model_copy(update={"backend": config.backend.model_copy(update=update)})


def wrap(backend: Backend, config: Config) -> Backend:
    """``backend`` behind the faults of ``config.faults`` (itself when none is configured, and
    for a replay, which serves the faults its recording holds)."""
    if not config.faults.active or backend.name == "replay":
        return backend
    return FaultyBackend(backend, config)


# --------------------------------------------------------------------------- robot


class FaultyRobot:
    """A `Robot` whose states carry torque-sensor error and whose control periods can be missed,
    lost or aborted by a reflex."""

    def __init__(self, inner: Robot, cfg: RobotFaults, rng: np.random.Generator, *,
                 emulated: bool):
        self._inner = inner
        self._cfg = cfg
        self._rng = rng
        self._bias = np.asarray(cfg.tau_bias_Nm, dtype=float)
        self._emulated = emulated  # reflex and lost packets happen in the FCI emulator
        self.motions = 0
        self.missed = 0  # periods without a fresh command, over the session (a metric for tests)

    def _sensed(self, s: RobotState) -> RobotState:
        if not self._bias.any() and self._cfg.tau_noise_Nm == 0.0:
            return s
        tau = s.tau_J + self._bias
        if self._cfg.tau_noise_Nm > 0.0:
            tau = tau + self._rng.normal(0.0, self._cfg.tau_noise_Nm, tau.shape)
        return replace(s, tau_J=tau)

    def read_once(self) -> RobotState:
        return self._sensed(self._inner.read_once())

    def control_joint_velocities(self, callback: ControlCallback) -> RobotState:
        cfg = self._cfg
        self.motions += 1
        reflex_here = cfg.reflex_motion == self.motions and not self._emulated
        p_late = cfg.late_probability
        p_lost = 0.0 if self._emulated else cfg.lost_probability
        t = {"s": 0.0, "owed_s": 0.0, "in_row": 0}
        last: list[JointVelocities] = []
        abort: list[tuple[str, str]] = []

        def periodic(state: RobotState, period_s: float) -> JointVelocities:
            t["s"] += period_s
            sensed = self._sensed(state)
            if abort:  # stop() was asked: the inner loop aborts after this period
                return last[-1] if last else JointVelocities(np.zeros_like(state.dq))
            if reflex_here and t["s"] >= cfg.reflex_at_s - 1e-12:
                abort.append((cfg.reflex_reason,
                              f"injected fault: reflex {t['s']:.3f} s into motion {self.motions}"))
                self._inner.stop()
                return last[-1] if last else JointVelocities(np.zeros_like(state.dq))
            if last and (p_late or p_lost):
                u_late, u_lost = self._rng.random(2)
            else:
                u_late = u_lost = 1.0
            if last and u_late < p_late:
                t["owed_s"] += period_s
                return self._missed(last[-1], t, abort, "late control callbacks")
            cmd = callback(sensed, t["owed_s"] + period_s)
            t["owed_s"] = 0.0
            if last and u_lost < p_lost and not cmd.motion_finished:
                return self._missed(last[-1], t, abort, "lost command packets")
            t["in_row"] = 0
            last[:] = [cmd]
            return cmd

        try:
            final = self._inner.control_joint_velocities(periodic)
        except ControlException as exc:
            if not abort:
                raise
            reason, message = abort[0]
            raise ControlException(reason, message, exc.log) from None
        return self._sensed(final)

    def _missed(self, repeated: JointVelocities, t: dict, abort: list, why: str
                ) -> JointVelocities:
        """A period without a fresh command: the robot repeats ``repeated``; the N-th in a row
        aborts the motion, as the Panda does."""
        t["in_row"] += 1
        self.missed += 1
        if t["in_row"] >= self._cfg.max_missed_in_row and not abort:
            abort.append(("communication_constraints_violation",
                          f"injected fault: {t['in_row']} periods in a row without a fresh "
                          f"command ({why}), {t['s']:.3f} s into motion {self.motions}"))
            self._inner.stop()
        return repeated

    def stop(self) -> None:
        self._inner.stop()

    def automatic_error_recovery(self) -> None:
        self._inner.automatic_error_recovery()


# --------------------------------------------------------------------------- camera


class HoleHider:
    """Fills the image regions of chosen true holes with the speckle texture beside them."""

    def __init__(self, gt: GroundTruth, calibration: StereoCalibration, holes: tuple[int, ...],
                 diameter_m: float, thickness_m: float):
        self._holes = [gt.holes[i] for i in holes]
        self._T_flange_left = gt.T_flange_camera
        self._T_right_left = calibration.right_from_left.T
        self._cams = (Camera.from_intrinsics(calibration.left),
                      Camera.from_intrinsics(calibration.right))
        self._p_workpiece = gt.T_base_workpiece[:3, 3]
        self._r_m = 0.5 * diameter_m
        self._thickness_m = thickness_m

    def _outline(self, T_base_hole: np.ndarray) -> np.ndarray:
        """(N, 3) base-frame points of the rim and of the wall through the sheet."""
        a = np.linspace(0.0, 2.0 * np.pi, 24, endpoint=False)
        ring = self._r_m * (np.outer(np.cos(a), T_base_hole[:3, 0])
                            + np.outer(np.sin(a), T_base_hole[:3, 1]))
        down = -self._thickness_m * T_base_hole[:3, 2]
        c = T_base_hole[:3, 3]
        return np.vstack([c + ring, c + down + ring])

    def hide(self, frame: StereoFrame, O_T_EE: np.ndarray) -> StereoFrame:
        T_base_left = O_T_EE @ self._T_flange_left
        T_left_base = np.linalg.inv(T_base_left)
        T_cams_base = (T_left_base, self._T_right_left @ T_left_base)
        images = [frame.left.copy(), frame.right.copy()]
        for img, cam, T_cam_base in zip(images, self._cams, T_cams_base, strict=True):
            p_wp = T_cam_base[:3, :3] @ self._p_workpiece + T_cam_base[:3, 3]
            for hole in self._holes:
                pts = self._outline(hole.T_base_hole) @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
                if (pts[:, 2] <= 0.01).any() or p_wp[2] <= 0.01:
                    continue
                _fill_from_beside(img, cam.project(pts), cam.project(p_wp[None])[0])
        return StereoFrame(images[0], images[1], frame.time_ns)


def _fill_from_beside(img: np.ndarray, uv: np.ndarray, uv_towards: np.ndarray) -> None:
    """Copy a disc of texture over the disc around ``uv``: from beside it, on the side of
    ``uv_towards`` (the workpiece's centre, so the copied texture is the sheet's)."""
    h, w = img.shape
    c = uv.mean(axis=0)
    r = float(np.linalg.norm(uv - c, axis=1).max()) * 1.3 + 4.0
    if not (-r < c[0] < w + r and -r < c[1] < h + r):
        return
    d = uv_towards - c
    n = float(np.linalg.norm(d))
    d = d / n if n > 1e-6 else np.array([1.0, 0.0])
    shift = np.rint(d * 2.5 * r).astype(int)
    x0, y0 = max(0, int(c[0] - r)), max(0, int(c[1] - r))
    y, x = np.mgrid[y0:min(h, int(c[1] + r) + 2), x0:min(w, int(c[0] + r) + 2)]
    inside = (x - c[0]) ** 2 + (y - c[1]) ** 2 <= r * r
    ys, xs = y[inside], x[inside]
    src_y = np.clip(ys + shift[1], 0, h - 1)
    src_x = np.clip(xs + shift[0], 0, w - 1)
    img[ys, xs] = img[src_y, src_x]


class FaultyCamera:
    """A `StereoCamera` whose captures time out, repeat, are partly covered, hide holes or stop
    for good."""

    def __init__(self, inner: StereoCamera, cfg: CameraFaults, rng: np.random.Generator,
                 hider: HoleHider | None, pose: Callable[[], np.ndarray]):
        self._inner = inner
        self._cfg = cfg
        self._rng = rng
        self._hider = hider
        self._pose = pose
        self._last: StereoFrame | None = None
        self.captures = 0

    def device_calibration(self) -> StereoCalibration:
        return self._inner.device_calibration()

    def capture(self) -> StereoFrame:
        cfg = self._cfg
        self.captures += 1
        if cfg.disconnect_after_captures and self.captures > cfg.disconnect_after_captures:
            raise CameraDisconnected(f"no device (injected fault after "
                                     f"{cfg.disconnect_after_captures} captures)")
        u_drop, u_stale, u_occlude, u_view, u_edge = self._rng.random(5)
        if u_drop < cfg.drop_probability:
            raise CameraTimeout("Frame didn't arrive within 5000 (injected fault)")
        if self._last is not None and u_stale < cfg.stale_probability:
            return self._last
        frame = self._inner.capture()
        if self._hider is not None:
            frame = self._hider.hide(frame, self._pose())
        if u_occlude < cfg.occlude_probability:
            frame = _occlude(frame, right=u_view >= 0.5, edge=int(u_edge * 4) % 4,
                             fraction=cfg.occlude_fraction, grey=cfg.occlude_grey_level)
        self._last = frame
        return frame


def _occlude(frame: StereoFrame, *, right: bool, edge: int, fraction: float, grey: int
             ) -> StereoFrame:
    """A band of ``fraction`` of the image from one edge (0 left, 1 right, 2 top, 3 bottom) of
    one view, at ``grey``: something in front of one lens."""
    img = (frame.right if right else frame.left).copy()
    h, w = img.shape
    nx, ny = max(1, round(fraction * w)), max(1, round(fraction * h))
    band = {0: np.s_[:, :nx], 1: np.s_[:, w - nx:], 2: np.s_[:ny, :], 3: np.s_[h - ny:, :]}[edge]
    img[band] = grey
    if right:
        return StereoFrame(frame.left, img, frame.time_ns)
    return StereoFrame(img, frame.right, frame.time_ns)


# --------------------------------------------------------------------------- backend


class FaultyBackend(BackendBase):
    """``inner`` behind the faults of ``config.faults``; ground truth and simulator truth pass
    through unchanged (they are what really happened)."""

    def __init__(self, inner: Backend, config: Config):
        self._inner = inner
        self.name = inner.name
        fc = config.faults
        seq = np.random.SeedSequence([config.scene.seed, FAULT_STREAM, fc.seed])
        robot_seq, camera_seq = seq.spawn(2)
        self._robot = FaultyRobot(inner.robot, fc.robot, np.random.default_rng(robot_seq),
                                  emulated=_emulates_faults(config))
        hider = None
        if fc.camera.hidden_holes:
            gt = inner.ground_truth()
            if gt is None:
                raise ConfigError("faults.camera.hidden_holes needs a simulated backend (it "
                                  "finds the holes in the images from the ground truth)")
            bad = [i for i in fc.camera.hidden_holes if i >= len(gt.holes)]
            if bad:
                raise ConfigError(f"faults.camera.hidden_holes {bad}: the workpiece has "
                                  f"{len(gt.holes)} holes")
            wp = config.scene.workpiece
            hider = HoleHider(gt, inner.camera.device_calibration(), fc.camera.hidden_holes,
                              wp.hole_diameter_m, wp.thickness_m)
        self._camera = FaultyCamera(inner.camera, fc.camera, np.random.default_rng(camera_seq),
                                    hider, lambda: inner.robot.read_once().O_T_EE)

    @property
    def robot(self) -> FaultyRobot:
        return self._robot

    @property
    def camera(self) -> FaultyCamera:
        return self._camera

    def ground_truth(self) -> GroundTruth | None:
        return self._inner.ground_truth()

    def sim_truth(self) -> SimulatorTruth | None:
        return self._inner.sim_truth()

    def place_calibration_target(self, present: bool) -> None:
        self._inner.place_calibration_target(present)

    def close(self) -> None:
        self._inner.close()
