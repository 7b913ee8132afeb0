"""Appearance of the simulated cell (`scene.appearance`): what a real IR image brings that the
plain simulation lacks, resolved to one `Appearance` per world.

Three places apply it, so that every simulated backend shares the same numbers:
  - the sheet's texture (`paint_holes`, called by the backends' world builders): what is seen
    through the hole (``dark`` / ``bright`` / ``textured``: the floor, a lit panel, the table
    under the sheet) and a rim highlight (the glint of a chamfer just inside the rim, strongest
    towards the light);
  - the renderer's materials and lights (the backends' world builders): specular steel, the
    room light's direction;
  - the image (`ImageEffects`, applied by `scene.sensor.to_y8`): an illumination gradient,
    vignetting, optical blur and an exposure gain.

Painting the interior into the texture gives no parallax and no bore wall: the hole's boundary
is the rim circle in every view (the labels' rim), its interior moves with the sheet.

With ``randomize: true`` every factor is drawn (`RANGES` below): the workpiece's (interior,
rim, specular) from the ``appearance`` stream of ``scene.seed``, the cell's (light, optics,
exposure) from the ``appearance_cell`` stream of the cell seed (``scene.cell_seed``, else
``scene.seed``), so that the calibration, which trials of one cell share, sees one cell's optics.
Otherwise the configured values are used, and the defaults change nothing
(`Appearance.is_default`: the world builders and the sensor then take exactly today's paths).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from peghole_cli.config import AppearanceConfig, Config
from peghole_cli.scene.speckle import HOLE_GL, draw_discs
from peghole_cli.scene.workpiece import texture_hole_discs

INTERIORS = ("dark", "bright", "textured")
INTERIOR_P = (0.4, 0.3, 0.3)
"""Share of each hole interior in randomized worlds."""
BRIGHT_GL = 215.0
"""Grey level of a ``bright`` interior when not randomized (paper is 235)."""
TEXTURED_MEAN_GL, TEXTURED_STD_GL = 110.0, 35.0
RIM_WIDTH_M = 0.3e-3
"""Width of the chamfer that catches light when not randomized."""
SPECULAR_SHININESS = 0.5

RANGES = {
    "dark_gl": (0.0, 45.0),
    "bright_gl": (150.0, 250.0),
    "textured_mean_gl": (40.0, 190.0),
    "textured_std_gl": (10.0, 55.0),
    "textured_scale_m": (0.4e-3, 3.0e-3),
    "rim_highlight": (0.0, 1.0),  # drawn on 70 % of the worlds, else 0
    "rim_width_m": (0.1e-3, 0.5e-3),
    "specular": (0.0, 0.7),
    "shininess": (0.2, 0.9),
    "light_tilt_deg": (0.0, 35.0),
    "illumination_gradient": (0.0, 0.45),
    "vignetting": (0.0, 0.45),
    "blur_px": (0.0, 1.3),
    "exposure": (0.6, 1.6),  # log-uniform
}
"""Ranges of the randomized factors (uniform unless noted)."""


@dataclass(frozen=True)
class ImageEffects:
    """Image-space factors, applied to the radiance before the sensor noise (`scene.sensor`).

    ``gradient``: relative gain change from the image centre to the end of the half diagonal
    along ``gradient_angle_rad`` (gain 1 ± gradient there); ``vignetting``: relative darkening at
    the corners, (1 - v r² / r_corner²); ``blur_px``: Gaussian sigma of the optics [px];
    ``exposure``: gain on top of ``camera.exposure``.
    """

    gradient: float = 0.0
    gradient_angle_rad: float = 0.0
    vignetting: float = 0.0
    blur_px: float = 0.0
    exposure: float = 1.0
    _gain_cache: dict = field(default_factory=dict, compare=False, repr=False, hash=False)

    @property
    def is_identity(self) -> bool:
        return (self.gradient == 0.0 and self.vignetting == 0.0 and self.blur_px == 0.0
                and self.exposure == 1.0)

    def to_vector(self) -> np.ndarray:
        return np.array([self.gradient, self.gradient_angle_rad, self.vignetting, self.blur_px,
                         self.exposure], dtype=np.float64)

    @classmethod
    def from_vector(cls, v) -> ImageEffects:
        g, a, vig, b, e = (float(x) for x in v)
        return cls(g, a, vig, b, e)

    def gain(self, shape: tuple[int, int]) -> np.ndarray | None:
        """(h, w) float32 gain field (gradient × vignetting × exposure), None if it is all 1."""
        if self.gradient == 0.0 and self.vignetting == 0.0 and self.exposure == 1.0:
            return None
        key = tuple(shape)
        if key not in self._gain_cache:
            h, w = shape
            y, x = np.mgrid[0:h, 0:w].astype(np.float64)
            x -= (w - 1) / 2
            y -= (h - 1) / 2
            rc = np.hypot((w - 1) / 2, (h - 1) / 2)
            t = (x * np.cos(self.gradient_angle_rad) + y * np.sin(self.gradient_angle_rad)) / rc
            g = (1.0 + self.gradient * t) * (1.0 - self.vignetting * (x * x + y * y) / rc**2)
            self._gain_cache[key] = (self.exposure * g).astype(np.float32)
        return self._gain_cache[key]

    def apply(self, radiance: np.ndarray) -> np.ndarray:
        """Radiance (float32, [0, 255]) → blurred and shaded radiance."""
        img = radiance
        if self.blur_px > 0.0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_px, borderType=cv2.BORDER_REFLECT)
        g = self.gain(img.shape[:2])
        if g is not None:
            img = img * g
        return img


@dataclass(frozen=True)
class Appearance:
    """The resolved appearance of one world."""

    hole_interior: str = "dark"
    interior_gl: float = float(HOLE_GL)
    interior_std_gl: float = 0.0
    interior_scale_m: float = 1e-3
    rim_highlight: float = 0.0
    rim_width_m: float = RIM_WIDTH_M
    rim_angle_rad: float = 0.0
    specular: float = 0.0
    shininess: float = SPECULAR_SHININESS
    light_tilt_deg: float = 0.0
    light_azimuth_rad: float = 0.0
    effects: ImageEffects = field(default_factory=ImageEffects)
    pattern_seed: int = 0

    @property
    def paints_holes(self) -> bool:
        """Whether the texture differs from the workpiece's own (dark discs, no highlight)."""
        return not (self.hole_interior == "dark" and self.interior_gl == HOLE_GL
                    and self.rim_highlight == 0.0)

    @property
    def lit_differently(self) -> bool:
        return self.specular != 0.0 or self.light_tilt_deg != 0.0

    @property
    def is_default(self) -> bool:
        return not self.paints_holes and not self.lit_differently and self.effects.is_identity

    def light_dir(self) -> np.ndarray:
        """Direction of the room light (from the light, pointing down), unit."""
        t = np.deg2rad(self.light_tilt_deg)
        a = self.light_azimuth_rad
        return np.array([np.sin(t) * np.cos(a), np.sin(t) * np.sin(a), -np.cos(t)])

    def summary(self) -> dict:
        e = self.effects
        return {"hole_interior": self.hole_interior, "interior_gl": round(self.interior_gl, 1),
                "rim_highlight": round(self.rim_highlight, 3),
                "rim_width_mm": round(self.rim_width_m * 1e3, 3),
                "specular": round(self.specular, 3),
                "light_tilt_deg": round(self.light_tilt_deg, 1),
                "illumination_gradient": round(e.gradient, 3),
                "vignetting": round(e.vignetting, 3),
                "blur_px": round(e.blur_px, 3), "exposure": round(e.exposure, 3)}


def draw_appearance(rng_world: np.random.Generator,
                    rng_cell: np.random.Generator | None = None) -> Appearance:
    """Every factor drawn: the workpiece's (interior, rim, specular) from ``rng_world``, the
    cell's (light, optics, exposure) from ``rng_cell`` (default: ``rng_world`` as well).  A fixed
    number of draws from each, made up front, so adding a factor shifts none of these."""
    u = rng_world.uniform(size=10)
    pattern_seed = int(rng_world.integers(2**31))
    v = (rng_world if rng_cell is None else rng_cell).uniform(size=8)

    def r(x: float, key: str) -> float:
        lo, hi = RANGES[key]
        return float(lo + (hi - lo) * x)

    interior = INTERIORS[int(np.searchsorted(np.cumsum(INTERIOR_P), u[0] * 0.999999))]
    level = {"dark": r(u[1], "dark_gl"), "bright": r(u[1], "bright_gl"),
             "textured": r(u[1], "textured_mean_gl")}[interior]
    lo_e, hi_e = RANGES["exposure"]
    effects = ImageEffects(
        gradient=r(v[0], "illumination_gradient"), gradient_angle_rad=float(2 * np.pi * v[1]),
        vignetting=r(v[2], "vignetting"), blur_px=r(v[3], "blur_px"),
        exposure=float(np.exp(np.log(lo_e) + (np.log(hi_e) - np.log(lo_e)) * v[4])))
    return Appearance(
        hole_interior=interior, interior_gl=level,
        interior_std_gl=r(u[2], "textured_std_gl") if interior == "textured" else 0.0,
        interior_scale_m=r(u[3], "textured_scale_m"),
        rim_highlight=r(u[4], "rim_highlight") if u[5] < 0.7 else 0.0,
        rim_width_m=r(u[6], "rim_width_m"), rim_angle_rad=float(2 * np.pi * u[7]),
        specular=r(u[8], "specular"), shininess=r(u[9], "shininess"),
        light_tilt_deg=r(v[5], "light_tilt_deg"), light_azimuth_rad=float(2 * np.pi * v[6]),
        effects=effects, pattern_seed=pattern_seed)


def configured_appearance(cfg: AppearanceConfig, rng: np.random.Generator) -> Appearance:
    """The configured factors (``randomize: false``); ``rng`` only seeds a textured interior."""
    level = {"dark": float(HOLE_GL), "bright": BRIGHT_GL, "textured": TEXTURED_MEAN_GL}
    return Appearance(
        hole_interior=cfg.hole_interior, interior_gl=level[cfg.hole_interior],
        interior_std_gl=TEXTURED_STD_GL if cfg.hole_interior == "textured" else 0.0,
        rim_highlight=cfg.rim_highlight, specular=cfg.specular, shininess=SPECULAR_SHININESS,
        effects=ImageEffects(gradient=cfg.illumination_gradient, vignetting=cfg.vignetting,
                             blur_px=cfg.blur_px, exposure=cfg.exposure),
        pattern_seed=int(rng.integers(2**31)) if cfg.hole_interior == "textured" else 0)


def resolve_appearance(config: Config) -> Appearance:
    """The appearance of ``config``'s world: drawn from the seed, or as configured."""
    from peghole_cli.scene.world import stream

    cfg = config.scene.appearance
    rng = stream(config.scene.seed, "appearance")
    if not cfg.randomize:
        return configured_appearance(cfg, rng)
    # The light and the optics belong to the cell (trials of one cell_seed share a calibration,
    # so its images must not depend on the trial's seed); the workpiece's look to the world.
    return draw_appearance(rng, stream(config.scene.cell, "appearance_cell"))


def _disc_coverage(shape: tuple[int, int], centre_px: np.ndarray, radius_px: float,
                   origin: tuple[int, int]) -> np.ndarray:
    """Anti-aliased coverage in [0, 1] of a disc drawn by `speckle.draw_discs`, as the holes."""
    m = np.zeros(shape, dtype=np.uint8)
    if radius_px > 0:
        c = np.array([[centre_px[0] - origin[0], centre_px[1] - origin[1]]])
        draw_discs(m, c, np.array([radius_px]), 255)
    return m.astype(np.float32) / 255.0


def _smooth_pattern(shape: tuple[int, int], scale_px: float, rng: np.random.Generator):
    """Zero-mean, unit-std smooth noise with features ≈ ``scale_px``."""
    h, w = shape
    sh, sw = max(2, int(np.ceil(h / scale_px)) + 2), max(2, int(np.ceil(w / scale_px)) + 2)
    small = rng.standard_normal((sh, sw)).astype(np.float32)
    big = cv2.resize(small, (int(sw * scale_px), int(sh * scale_px)),
                     interpolation=cv2.INTER_CUBIC)[:h, :w]
    big = cv2.resize(big, (w, h)) if big.shape != (h, w) else big
    return (big - big.mean()) / max(float(big.std()), 1e-6)


def paint_holes(texture: np.ndarray, centres_px: np.ndarray, radius_px: float,
                px_per_m: float, app: Appearance) -> np.ndarray:
    """The sheet texture with the holes' interiors and rim highlights of ``app`` (a copy).

    ``centres_px``/``radius_px`` are the hole discs as `workpiece.speckle_texture` painted them
    (pixel coordinates). A texel partly covered by the disc holds bg (1 - a) + HOLE_GL a, so
    adding (I - HOLE_GL) a with the same coverage a gives bg (1 - a) + I a: the edge is exact.
    """
    if not app.paints_holes:
        return texture
    out = texture.astype(np.float32)
    rng = np.random.default_rng(app.pattern_seed)
    rim_w = app.rim_width_m * px_per_m
    for c in np.asarray(centres_px, dtype=np.float64):
        r_box = int(np.ceil(radius_px)) + 3
        x0, y0 = max(int(c[0]) - r_box, 0), max(int(c[1]) - r_box, 0)
        x1 = min(int(c[0]) + r_box + 1, texture.shape[1])
        y1 = min(int(c[1]) + r_box + 1, texture.shape[0])
        if x1 <= x0 or y1 <= y0:
            continue
        shape = (y1 - y0, x1 - x0)
        a = _disc_coverage(shape, c, radius_px, (x0, y0))
        interior = np.full(shape, app.interior_gl, dtype=np.float32)
        if app.interior_std_gl > 0:
            scale = max(app.interior_scale_m * px_per_m, 2.0)
            interior += app.interior_std_gl * _smooth_pattern(shape, scale, rng)
        patch = out[y0:y1, x0:x1] + (np.clip(interior, 0, 255) - HOLE_GL) * a
        if app.rim_highlight > 0 and rim_w > 0:
            ring = a - _disc_coverage(shape, c, max(radius_px - rim_w, 0.0), (x0, y0))
            yy, xx = np.mgrid[y0:y1, x0:x1]
            th = np.arctan2(yy - c[1], xx - c[0])
            # a glint towards the light, a faint sheen round the rest of the chamfer
            k = app.rim_highlight * ring * (0.25 + 0.75 * ((1 + np.cos(th - app.rim_angle_rad))
                                                           / 2) ** 3)
            patch = patch * (1 - k) + 255.0 * k
        out[y0:y1, x0:x1] = patch
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def hole_discs_px(wp) -> tuple[np.ndarray, float, float]:
    """The hole discs of a `Workpiece`'s texture: centres (pixel coordinates), radius, px per m
    (`workpiece.texture_hole_discs`, what `workpiece.speckle_texture` painted)."""
    return texture_hole_discs(wp.config, wp.profile, wp.hole_s_y_m)


def sheet_texture(wp, app: Appearance) -> np.ndarray:
    """The texture the backends put on the sheet: the workpiece's own unless ``app`` paints."""
    if not app.paints_holes:
        return wp.texture
    centres, r, ppm = hole_discs_px(wp)
    return paint_holes(wp.texture, centres, r, ppm, app)
