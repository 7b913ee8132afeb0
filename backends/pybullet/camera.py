"""The simulated D435 IR pair rendered by pybullet: its EGL renderer plugin (OpenGL, offscreen)
where it loads, else TinyRenderer (CPU, no OpenGL context).

The EGL plugin must be loaded before the world's visual shapes are created (it only draws the
shapes it was told about), so `load_renderer` runs right after ``connect``.  Both renderers get
the same lights and a projection in their own pixel convention (`gl_projection`).

Images are 8-bit grey (Y8), as in the MuJoCo backend: luminance of the RGB render (the light
tilted as ``scene.appearance`` asks), shaded and blurred by the optics (`ImageEffects`), times the
exposure, plus seeded Gaussian noise.  The appearance's specular steel is not rendered here
(TinyRenderer and the EGL plugin take one specular coefficient for the whole scene).

The projection matrix is built from fx, fy and the principal point of the device calibration
(OpenCV pixel centres), so that a point projects to the same pixel as ``K`` says.  The device
reports the NOMINAL calibration; the true mount (the scene's ``T_flange_camera``) may differ
(Perturbation).
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import os
import sys

import numpy as np
import pybullet as p

from peghole_cli.config import CameraConfig
from peghole_cli.interfaces import CameraIntrinsics, StereoCalibration, StereoFrame
from peghole_cli.scene.appearance import Appearance
from peghole_cli.scene.sensor import LUMA, to_y8
from peghole_cli.scene.tool import T_left_right, nominal_calibration

from .world import world_appearance

R_CV_GL = np.diag([1.0, -1.0, -1.0])
"""OpenCV optical frame (z forward, y down) → OpenGL camera frame (-z forward, y up)."""
Z_NEAR_M, Z_FAR_M = 0.005, 20.0
LIGHT = {"lightDirection": (0.0, 0.0, 1.0), "lightColor": (1.0, 1.0, 1.0),
         "lightAmbientCoeff": 0.55, "lightDiffuseCoeff": 0.40, "lightSpecularCoeff": 0.0,
         "shadow": 0}
"""Room light from above, soft, no shadows (the IR emitter is off), as the MuJoCo scene's."""


EGL_PIXEL_CENTRE = (0.5, 0.5)
"""Where the EGL renderer samples a pixel (x, y): at its centre, as OpenGL does."""
EGL_MAX_TILE_PX = (1024, 768)
"""The EGL plugin's window: a larger image is the window's rendering stretched by nearest-pixel
resampling (at 1280 x 720 checkerboard corners moved by up to 0.6 px, 0.16 px RMS), so larger
images are rendered in tiles no larger than this (corners then within 0.03 px RMS)."""
_NOTE_PRINTED = [False]


def light_for(app: Appearance) -> dict:
    """`LIGHT`, with the room light tilted when the appearance tilts it (pybullet wants the
    direction towards the light)."""
    if app.light_tilt_deg == 0.0:
        return LIGHT
    return {**LIGHT, "lightDirection": tuple(float(v) for v in -app.light_dir())}


_LIBC = ctypes.CDLL(None)


@contextlib.contextmanager
def quiet_plugin_output():
    """The EGL plugin prints its device choice and GL strings on the C stdout and stderr when it
    loads, first renders and unloads; keep the CLI's output clean."""
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    try:
        with open(os.devnull, "wb") as null:
            os.dup2(null.fileno(), 1)
            os.dup2(null.fileno(), 2)
        yield
    finally:
        _LIBC.fflush(None)  # what C stdio buffered while muted goes to /dev/null too
        for fd, old in zip((1, 2), saved):
            os.dup2(old, fd)
            os.close(old)


def load_renderer(client: int, choice: str) -> tuple[int, int | None]:
    """The renderer to use (``ER_BULLET_HARDWARE_OPENGL`` with the EGL plugin, or
    ``ER_TINY_RENDERER``) and the plugin id (None without it).

    ``choice``: "auto" (EGL where the plugin loads, else TinyRenderer with a one-line note),
    "egl" (the plugin or an error), "tiny".
    """
    if choice == "tiny":
        return p.ER_TINY_RENDERER, None
    spec = importlib.util.find_spec("eglRenderer")
    plugin = -1
    if spec is not None and spec.origin:
        with quiet_plugin_output():
            plugin = p.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=client)
    if plugin >= 0:
        return p.ER_BULLET_HARDWARE_OPENGL, plugin
    why = "pybullet has no eglRenderer module" if spec is None else "its EGL plugin did not load"
    if choice == "egl":
        raise RuntimeError(f"backend.renderer=egl: {why}")
    if not _NOTE_PRINTED[0]:
        print(f"note: {why}; pybullet renders with TinyRenderer (CPU, ~10x slower)",
              file=sys.stderr)
        _NOTE_PRINTED[0] = True
    return p.ER_TINY_RENDERER, None


def unload_renderer(client: int, plugin: int | None) -> None:
    if plugin is not None and p.isConnected(client):
        with quiet_plugin_output():
            p.unloadPlugin(plugin, physicsClientId=client)


def gl_projection(intr: CameraIntrinsics, near: float = Z_NEAR_M, far: float = Z_FAR_M,
                  pixel_centre=(0.0, 0.0)) -> list[float]:
    """OpenGL projection (column-major, as pybullet takes it) of a pinhole in OpenCV pixel
    coordinates (u = fx X/Z + ppx, v = fy Y/Z + ppy, pixel centres at integers).

    ``pixel_centre`` (x, y) is where the renderer samples pixel (i, j) inside it.  TinyRenderer
    samples pixel (i, j) (j counted from the bottom, the image then flipped) at screen point
    (i, j) of the viewport (``(0, 0)``), so u maps to x_ndc = 2 u / W - 1 and v to
    y_ndc = 1 - 2 (v + 1) / H; for the EGL renderer see `EGL_PIXEL_CENTRE`.  Checked against
    the MuJoCo render of the same scene: TinyRenderer within 0.01 px (phase correlation).
    """
    W, H = intr.width, intr.height
    P = np.zeros((4, 4))
    P[0, 0] = 2.0 * intr.fx / W
    P[0, 2] = 1.0 - 2.0 * (intr.ppx + pixel_centre[0]) / W
    P[1, 1] = 2.0 * intr.fy / H
    P[1, 2] = 2.0 * (intr.ppy + 1.0 - pixel_centre[1]) / H - 1.0
    P[2, 2] = -(far + near) / (far - near)
    P[2, 3] = -2.0 * far * near / (far - near)
    P[3, 2] = -1.0
    return P.T.ravel().tolist()


def render_tiles(intr: CameraIntrinsics, renderer: int):
    """((x0, y0, w, h), projection) of the tiles an image is rendered in: one for TinyRenderer,
    equal tiles within `EGL_MAX_TILE_PX` for the EGL renderer, each the pinhole of the whole
    image seen through its window (principal point moved by the tile's corner)."""
    if renderer != p.ER_BULLET_HARDWARE_OPENGL:
        return [((0, 0, intr.width, intr.height), gl_projection(intr))]
    nx = -(-intr.width // EGL_MAX_TILE_PX[0])
    ny = -(-intr.height // EGL_MAX_TILE_PX[1])
    xs = np.linspace(0, intr.width, nx + 1).round().astype(int)
    ys = np.linspace(0, intr.height, ny + 1).round().astype(int)
    tiles = []
    for y0, y1 in zip(ys[:-1], ys[1:]):
        for x0, x1 in zip(xs[:-1], xs[1:]):
            sub = CameraIntrinsics(int(x1 - x0), int(y1 - y0), intr.fx, intr.fy,
                                   intr.ppx - x0, intr.ppy - y0)
            tiles.append(((int(x0), int(y0), sub.width, sub.height),
                          gl_projection(sub, pixel_centre=EGL_PIXEL_CENTRE)))
    return tiles


def gl_view(T_base_cam: np.ndarray) -> list[float]:
    """View matrix (column-major) of an OpenCV optical frame given in the world (base) frame."""
    T = T_base_cam.copy()
    T[:3, :3] = T[:3, :3] @ R_CV_GL
    return np.linalg.inv(T).T.ravel().tolist()


class PybulletStereoCamera:
    """`peghole_cli.interfaces.StereoCamera` rendering the backend's pybullet client."""

    def __init__(self, client: int, cam: CameraConfig, T_flange_left: np.ndarray, flange_pose,
                 rng: np.random.Generator, clock, renderer: int = p.ER_TINY_RENDERER):
        self.c, self.cfg = client, cam
        self.renderer = renderer
        self.T_flange_left = T_flange_left
        self.T_flange_right = T_flange_left @ T_left_right(cam)
        self.flange_pose = flange_pose
        self.rng = rng
        self.clock = clock
        self._tiles = render_tiles(nominal_calibration(cam).left, renderer)
        self._egl = renderer == p.ER_BULLET_HARDWARE_OPENGL
        app = world_appearance(client)
        self.effects = app.effects
        self._light = light_for(app)

    def device_calibration(self) -> StereoCalibration:
        return nominal_calibration(self.cfg)

    def render_radiance(self, T_base_cam: np.ndarray) -> np.ndarray:
        """Float32 grey image in [0, 255] before the optics' effects, exposure and noise."""
        out = np.empty((self.cfg.height_px, self.cfg.width_px), dtype=np.float32)
        view = gl_view(T_base_cam)
        for (x0, y0, w, h), proj in self._tiles:
            with quiet_plugin_output() if self._egl else contextlib.nullcontext():
                _, _, rgba, _, _ = p.getCameraImage(w, h, view, proj, renderer=self.renderer,
                                                    flags=p.ER_NO_SEGMENTATION_MASK,
                                                    physicsClientId=self.c, **self._light)
            rgb = np.asarray(rgba, dtype=np.uint8).reshape(h, w, 4)[:, :, :3]
            out[y0:y0 + h, x0:x0 + w] = rgb.astype(np.float32) @ LUMA
        return out

    def _to_y8(self, radiance: np.ndarray) -> np.ndarray:
        return to_y8(radiance, self.cfg, self.rng, self.effects)

    def capture(self) -> StereoFrame:
        T_base_flange = self.flange_pose()
        left, right = (self._to_y8(self.render_radiance(T_base_flange @ T))
                       for T in (self.T_flange_left, self.T_flange_right))
        return StereoFrame(left=left, right=right, time_ns=self.clock())

    def close(self) -> None:
        pass
