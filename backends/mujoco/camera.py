"""The simulated D435 IR pair: two MuJoCo cameras on the flange, rendered offscreen.

Images are 8-bit grey (Y8) like the IR imagers with the emitter off: the rendered radiance
(luminance of the RGB render), shaded and blurred by the optics when ``scene.appearance`` asks
for it, times the exposure, plus seeded Gaussian sensor noise.  The device
reports the NOMINAL calibration (the factory one); the true mount may differ (Perturbation).
"""

from __future__ import annotations

import mujoco
import numpy as np

from peghole_cli.config import CameraConfig
from peghole_cli.interfaces import StereoCalibration, StereoFrame
from peghole_cli.scene.appearance import ImageEffects
from peghole_cli.scene.sensor import LUMA, to_y8
from peghole_cli.scene.tool import nominal_calibration

from .world import HIDDEN_GROUP, LEFT_CAM, RIGHT_CAM, image_effects


class MujocoStereoCamera:
    """`peghole_cli.interfaces.StereoCamera` rendering the backend's MjData."""

    def __init__(self, model: mujoco.MjModel, data: mujoco.MjData, cam: CameraConfig,
                 rng: np.random.Generator, clock, effects: ImageEffects | None = None):
        self.m, self.d, self.cfg = model, data, cam
        self.rng = rng
        # The optics' effects (scene.appearance): given, else those the model was built with.
        self.effects = effects if effects is not None else image_effects(model)
        self.clock = clock
        self._renderer: mujoco.Renderer | None = None
        self.option = mujoco.MjvOption()
        self.option.geomgroup[HIDDEN_GROUP] = 0
        self.ids = (model.cam(LEFT_CAM).id, model.cam(RIGHT_CAM).id)

    @property
    def renderer(self) -> mujoco.Renderer:
        if self._renderer is None:
            self._renderer = mujoco.Renderer(self.m, self.cfg.height_px, self.cfg.width_px)
        return self._renderer

    def device_calibration(self) -> StereoCalibration:
        return nominal_calibration(self.cfg)

    def render_radiance(self, cam_id: int) -> np.ndarray:
        """Float32 grey image in [0, 255] before the optics' effects, exposure and noise."""
        r = self.renderer
        r.update_scene(self.d, camera=cam_id, scene_option=self.option)
        return r.render().astype(np.float32) @ LUMA

    def _to_y8(self, radiance: np.ndarray) -> np.ndarray:
        return to_y8(radiance, self.cfg, self.rng, self.effects)

    def capture(self) -> StereoFrame:
        mujoco.mj_kinematics(self.m, self.d)
        mujoco.mj_camlight(self.m, self.d)
        left, right = (self._to_y8(self.render_radiance(i)) for i in self.ids)
        return StereoFrame(left=left, right=right, time_ns=self.clock())

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
