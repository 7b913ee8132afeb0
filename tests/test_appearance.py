"""Appearance randomization (`scene.appearance`, issue 20): the defaults change nothing, each
factor does what it says, and randomized worlds are a function of the seed."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from peghole_cli.config import AppearanceConfig, CameraConfig, Config
from peghole_cli.errors import ConfigError
from peghole_cli.scene import appearance as A
from peghole_cli.scene.sensor import to_y8
from peghole_cli.scene.speckle import HOLE_GL
from peghole_cli.scene.world import build_scene


@pytest.fixture(scope="module")
def workpiece():
    return build_scene(Config()).workpiece


def _hole_patch(tex: np.ndarray, wp, k: int = 0, grow: float = 0.0):
    c, r, _ = A.hole_discs_px(wp)
    yy, xx = np.mgrid[0:tex.shape[0], 0:tex.shape[1]]
    x, y = c[k]
    R = int(r * (1 + grow)) + 4
    sl = (slice(int(y) - R, int(y) + R), slice(int(x) - R, int(x) + R))
    d = np.hypot(xx[sl] - x, yy[sl] - y)
    return tex[sl].astype(float), d, r


def test_default_appearance_is_identity():
    app = A.resolve_appearance(Config())
    assert app.is_default and not app.paints_holes and not app.lit_differently
    assert app.effects.is_identity


def test_default_texture_untouched(workpiece):
    app = A.resolve_appearance(Config())
    assert A.sheet_texture(workpiece, app) is workpiece.texture


def test_repainting_dark_at_hole_level_is_exact(workpiece):
    """The edge formula bg (1 - a) + I a with I = HOLE_GL reproduces the texture bit for bit."""
    app = dataclasses.replace(A.Appearance(), rim_highlight=1e-12, rim_width_m=0.0)
    assert app.paints_holes
    c, r, ppm = A.hole_discs_px(workpiece)
    out = A.paint_holes(workpiece.texture, c, r, ppm, app)
    assert np.array_equal(out, workpiece.texture)


@pytest.mark.parametrize("interior", ["bright", "textured"])
def test_interior_changes_only_the_holes(workpiece, interior):
    cfg = Config(scene={"appearance": {"hole_interior": interior}})
    tex = A.sheet_texture(workpiece, A.resolve_appearance(cfg))
    patch, d, r = _hole_patch(tex, workpiece)
    inside = patch[d < r - 2]
    if interior == "bright":
        assert np.all(inside == A.BRIGHT_GL)
    else:
        assert abs(inside.mean() - A.TEXTURED_MEAN_GL) < 15 and inside.std() > 15
    changed = tex != workpiece.texture
    c, rr, _ = A.hole_discs_px(workpiece)
    yy, xx = np.nonzero(changed)
    dist = np.min(np.hypot(xx[:, None] - c[None, :, 0], yy[:, None] - c[None, :, 1]), axis=1)
    assert dist.max() <= rr + 1.5  # nothing outside the hole discs moved


def test_rim_highlight_brightens_inside_the_rim(workpiece):
    cfg = Config(scene={"appearance": {"rim_highlight": 1.0}})
    app = A.resolve_appearance(cfg)
    tex = A.sheet_texture(workpiece, app)
    patch, d, r = _hole_patch(tex, workpiece)
    w = app.rim_width_m * A.hole_discs_px(workpiece)[2]
    ring = patch[(d < r - 1) & (d > r - w + 1)]
    assert ring.mean() > HOLE_GL + 40 and ring.max() > 200
    assert np.all(patch[d < r - w - 2] == HOLE_GL)


def test_image_effects_identity_is_bit_identical():
    cam = CameraConfig()
    rad = np.random.default_rng(0).uniform(0, 255, (48, 64)).astype(np.float32)
    a = to_y8(rad.copy(), cam, np.random.default_rng(5))
    b = to_y8(rad.copy(), cam, np.random.default_rng(5), A.ImageEffects())
    assert np.array_equal(a, b)


def test_image_effects_shape_the_image():
    cam = CameraConfig(noise_sigma_gl=0.0)
    flat = np.full((120, 160), 128.0, dtype=np.float32)
    vig = to_y8(flat, cam, np.random.default_rng(0), A.ImageEffects(vignetting=0.4))
    assert vig[60, 80] >= 127 and vig[0, 0] < 0.65 * 128 + 1
    grad = to_y8(flat, cam, np.random.default_rng(0), A.ImageEffects(gradient=0.3))
    assert grad[60, -1] > grad[60, 80] > grad[60, 0]  # angle 0: brighter towards +x
    exp = to_y8(flat, cam, np.random.default_rng(0), A.ImageEffects(exposure=1.5))
    assert np.all(exp == 192)
    step = np.zeros((40, 40), dtype=np.float32)
    step[:, 20:] = 200
    blur = to_y8(step, cam, np.random.default_rng(0), A.ImageEffects(blur_px=1.5))
    assert 40 < blur[20, 19] < 160 and blur[20, 0] == 0 and blur[20, -1] == 200


def test_randomized_draws_follow_the_seed():
    def app(seed, cell=None):
        return A.resolve_appearance(Config(scene={"seed": seed, "cell_seed": cell,
                                                  "appearance": {"randomize": True}}))

    assert app(3) == app(3)
    draws = [app(s) for s in range(60)]
    assert len({d.hole_interior for d in draws}) == 3
    assert len({round(d.effects.blur_px, 6) for d in draws}) == 60
    for d in draws:
        for key, v in (("blur_px", d.effects.blur_px), ("vignetting", d.effects.vignetting),
                       ("specular", d.specular), ("light_tilt_deg", d.light_tilt_deg)):
            lo, hi = A.RANGES[key]
            assert lo <= v <= hi
    # the optics and light belong to the cell: one cell_seed, several worlds, one set of optics
    a, b = app(11, cell=7), app(12, cell=7)
    assert a.effects == b.effects and a.light_tilt_deg == b.light_tilt_deg
    assert (a.hole_interior, a.interior_gl) != (b.hole_interior, b.interior_gl)


def test_config_rejects_bad_values():
    from pydantic import ValidationError

    from peghole_cli.config import load_config

    with pytest.raises(ValidationError):
        AppearanceConfig(hole_interior="glowing")
    with pytest.raises(ValidationError):
        AppearanceConfig(vignetting=2.0)
    with pytest.raises(ConfigError, match="hole_interior"):
        load_config(None, ["scene.appearance.hole_interior=glowing"])


def test_set_override_parses():
    from peghole_cli.config import load_config

    try:
        cfg = load_config(None, ["scene.appearance.randomize=true",
                                 "scene.appearance.hole_interior=bright"])
    except ConfigError as e:  # pragma: no cover - the message is the failure
        pytest.fail(str(e))
    assert cfg.scene.appearance.randomize and cfg.scene.appearance.hole_interior == "bright"


# ---------------------------------------------------------------------------- the backends


def _mj_texture(model, name: str) -> np.ndarray:
    t = model.texture(name)
    h, w, n = int(t.height[0]), int(t.width[0]), int(t.nchannel[0])
    adr = int(model.tex_adr[t.id])
    return model.tex_data[adr:adr + h * w * n].reshape(h, w, n)[:, :, 0]


def test_mujoco_default_world_takes_the_plain_paths():
    """Defaults: the model carries the workpiece's own texture, matte materials, the light
    straight down and no image effects, and a capture is exactly the plain sensor model of the
    render (no effects), so the default run's images are those of before the appearance."""
    import mujoco

    from backends.mujoco import world as W
    from backends.mujoco.backend import MujocoBackend

    cfg = Config()
    be = MujocoBackend(cfg)
    try:
        m = be.model
        assert np.array_equal(_mj_texture(m, "speckle"), be.scene.workpiece.texture)
        assert W.image_effects(m) is None and be.camera.effects is None
        assert float(m.mat_specular[m.material("speckle").id]) == 0.0
        light = m.light("room")
        assert np.allclose(m.light_dir[light.id], (0, 0, -1))
        assert np.all(m.light_specular[light.id] == 0)
        assert not any(m.material(i).name.startswith("flange_steel") for i in range(m.nmat))
        mujoco.mj_kinematics(m, be.data)
        cam = be.camera
        rng_state = cam.rng.bit_generator.state
        frame = cam.capture()
        cam.rng.bit_generator.state = rng_state
        plain = to_y8(cam.render_radiance(m.cam(W.LEFT_CAM).id), cfg.camera, cam.rng)
        assert np.array_equal(frame.left, plain)
    finally:
        be.close()


def test_mujoco_randomized_world_carries_its_appearance():
    from backends.mujoco import world as W
    from backends.mujoco.backend import MujocoBackend

    # a seed whose draw has a non-dark interior and specular steel (asserted, not assumed)
    for seed in range(40):
        cfg = Config(scene={"seed": seed, "appearance": {"randomize": True}})
        app = A.resolve_appearance(cfg)
        if app.hole_interior != "dark" and app.specular > 0.1:
            break
    assert app.hole_interior != "dark"
    be = MujocoBackend(cfg)
    try:
        m = be.model
        wp = be.scene.workpiece
        assert np.array_equal(_mj_texture(m, "speckle"), A.sheet_texture(wp, app))
        assert not np.array_equal(_mj_texture(m, "speckle"), wp.texture)
        assert W.image_effects(m) == app.effects
        assert be.camera.effects == app.effects
        assert np.isclose(float(m.mat_specular[m.material("speckle").id]), app.specular)
        assert np.allclose(m.light_dir[m.light("room").id], app.light_dir())
    finally:
        be.close()


def test_pybullet_world_shares_the_appearance(tmp_path):
    """pybullet: the same painted texture and image effects as MuJoCo; defaults are the plain
    ones (specular steel is MuJoCo only)."""
    pytest.importorskip("pybullet")
    from backends.pybullet import camera as PC
    from backends.pybullet import world as PW
    from backends.pybullet.backend import PybulletBackend

    be = PybulletBackend(Config(backend={"kind": "pybullet"}))
    try:
        assert be.camera.effects.is_identity and be.camera._light is PC.LIGHT
    finally:
        be.close()
    cfg = Config(backend={"kind": "pybullet"},
                 scene={"seed": 5, "appearance": {"randomize": True}})
    app = A.resolve_appearance(cfg)
    be = PybulletBackend(cfg)
    try:
        assert PW.world_appearance(be.client) == app
        assert be.camera.effects == app.effects
        if app.light_tilt_deg > 0:
            assert np.allclose(be.camera._light["lightDirection"], -app.light_dir())
        png = cv2_read(be._tmp / "speckle.png")
        painted = A.sheet_texture(be.scene.workpiece, app)
        assert np.array_equal(png, painted)
        assert app.paints_holes == (not np.array_equal(png, be.scene.workpiece.texture))
    finally:
        be.close()


def cv2_read(path):
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    assert img is not None, path
    return img
