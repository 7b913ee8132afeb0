"""The hole centre step (`vision.hole_centre`) on synthetic holes with a known centre, and the
training script's warm start (`tools/train_detector.py --init`).

Images are drawn 8x supersampled and area-averaged, so the true centre is known to ~0.01 px: a
dark ellipse (the hole, grey 25) on paper (220) with ink speckles (grey 60) stuck to its rim or a
dark region beside its box.
"""

from __future__ import annotations

import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from peghole_cli.config import HoleCentreConfig
from peghole_cli.vision.hole_centre import fit_grey_rim, grey_rim_model, hole_centre

SS = 8
ROOT = Path(__file__).resolve().parents[1]


def render(centre, axes, angle_deg, blobs=(), size=(64, 64), blur=0.6, noise=1.5, seed=0):
    """(image, true box) for an ellipse hole; ``blobs``: (x, y, r, grey) discs drawn first."""
    h, w = size
    big = np.full((h * SS, w * SS), 220, np.uint8)
    to_big = lambda v: int(round((v + 0.5) * SS - 0.5))  # noqa: E731  (pixel centres at integers)
    for x, y, r, g in blobs:
        cv2.circle(big, (to_big(x), to_big(y)), int(round(r * SS)), int(g), -1, cv2.LINE_8)
    cv2.ellipse(big, (((centre[0] + 0.5) * SS - 0.5, (centre[1] + 0.5) * SS - 0.5),
                      (2 * axes[0] * SS, 2 * axes[1] * SS), angle_deg), 25, -1, cv2.LINE_8)
    img = cv2.resize(big.astype(np.float32), (w, h), interpolation=cv2.INTER_AREA)
    if blur:
        img = cv2.GaussianBlur(img, (0, 0), blur)
    img = img + np.random.default_rng(seed).normal(0, noise, img.shape)
    t = np.deg2rad(angle_deg)
    ex = np.hypot(axes[0] * np.cos(t), axes[1] * np.sin(t))
    ey = np.hypot(axes[0] * np.sin(t), axes[1] * np.cos(t))
    box = np.array([centre[0] - ex - 0.5, centre[1] - ey - 0.5,
                    centre[0] + ex + 0.5, centre[1] + ey + 0.5])
    return np.clip(img, 0, 255).astype(np.uint8), box


def err(img, box, centre, params=None):
    c = hole_centre(img, box, HoleCentreConfig() if params is None else params)
    assert c is not None
    return float(np.hypot(*(c.centre_xy - np.asarray(centre))))


def test_clean_hole_centre_is_sub_tenth_pixel():
    centre = (31.3, 30.7)
    img, box = render(centre, (8.0, 5.5), 25.0)
    assert err(img, box, centre) < 0.1


def test_speckles_stuck_to_the_rim_do_not_pull_the_centre():
    centre = (31.3, 30.7)
    # three ink dots overlapping the rim (the ellipse's outer edge) on one side
    blobs = [(31.3 + 8.6, 30.7, 2.2, 60), (31.3 + 6.5, 30.7 + 4.5, 2.0, 60),
             (31.3, 30.7 - 6.4, 2.4, 60)]
    img, box = render(centre, (8.0, 5.5), 0.0, blobs)
    assert err(img, box, centre) < 0.3


def test_dark_region_beside_the_box_is_not_taken_for_the_hole():
    centre = (30.2, 31.6)
    # a large dark patch touching the hole's box from the left, as dark as the hole
    blobs = [(30.2 - 18.0, 31.6, 11.0, 25)]
    img, box = render(centre, (7.0, 6.0), 0.0, blobs)
    assert err(img, box, centre) < 0.5


def test_box_off_by_a_few_pixels_still_finds_the_rim():
    centre = (32.4, 31.1)
    img, box = render(centre, (7.5, 5.0), 40.0)
    assert err(img, box + [2.0, -1.5, 2.0, -1.5], centre) < 0.15


def thin_holes_with_ink(n, seed=5):
    """Grazing-view holes (thin ellipses) with four ink dots nearly as dark as the hole (grey 40)
    merged with the rim at random places; yields (image, box, true centre)."""
    rng = np.random.default_rng(seed)
    for k in range(n):
        c = (31.0 + rng.uniform(-1, 1), 30.0 + rng.uniform(-1, 1))
        ang = rng.uniform(0, 180)
        ax = (rng.uniform(8, 12), rng.uniform(2.2, 4))
        t = np.deg2rad(ang)
        blobs = []
        for _ in range(4):
            phi = rng.uniform(0, 2 * np.pi)
            u, v = (ax[0] + 1.2) * np.cos(phi), (ax[1] + 1.2) * np.sin(phi)
            blobs.append((c[0] + np.cos(t) * u - np.sin(t) * v,
                          c[1] + np.sin(t) * u + np.cos(t) * v, rng.uniform(1.5, 2.5), 40))
        img, box = render(c, ax, ang, blobs, blur=rng.uniform(0.3, 1.0), noise=2.0, seed=k)
        yield img, box, c


def test_grazing_holes_with_merged_ink_centre_within_a_third_of_a_pixel():
    # The rim-crossing fit alone (before the grey-level model) gave mean 0.59 px, p90 2.0 px
    # on these; with the grey-level rim model 0.31 / 0.9; with its narrow passes 0.24 / 0.41.
    e = np.array([err(img, box, c) for img, box, c in thin_holes_with_ink(40)])
    assert e.mean() < 0.3 and np.median(e) < 0.1 and np.percentile(e, 90) < 0.6


def blurred_holes_with_ink(n, seed=3):
    """Blurred holes with five ink dots (grey 42, 17 above the hole) merged with the rim."""
    rng = np.random.default_rng(seed)
    for k in range(n):
        c = (31.0 + rng.uniform(-1, 1), 30.0 + rng.uniform(-1, 1))
        ax, ang = (rng.uniform(7, 10), rng.uniform(5, 8)), rng.uniform(0, 180)
        t = np.deg2rad(ang)
        blobs = []
        for _ in range(5):
            phi = rng.uniform(0, 2 * np.pi)
            u, v = (ax[0] + 1.0) * np.cos(phi), (ax[1] + 1.0) * np.sin(phi)
            blobs.append((c[0] + np.cos(t) * u - np.sin(t) * v,
                          c[1] + np.sin(t) * u + np.cos(t) * v, rng.uniform(1.5, 2.5), 42))
        img, box = render(c, ax, ang, blobs, blur=rng.uniform(0.6, 1.2), noise=2.0, seed=k)
        yield img, box, c


def test_narrow_passes_reject_ink_merged_with_a_blurred_rim():
    e = np.array([err(img, box, c) for img, box, c in blurred_holes_with_ink(30)])
    wide_only = HoleCentreConfig(grey_passes=(HoleCentreConfig().grey_passes[0], 0))
    e_wide = np.array([err(img, box, c, wide_only) for img, box, c in blurred_holes_with_ink(30)])
    # measured: wide only mean 0.16 / p90 0.30 px; with the narrow pass 0.07 / 0.13
    assert e.mean() < 0.1 and np.percentile(e, 90) < 0.2
    assert e.mean() < 0.6 * e_wide.mean()


def test_grey_rim_model_jacobian_matches_finite_differences():
    rng = np.random.default_rng(1)
    xs, ys = rng.uniform(0, 30, 300), rng.uniform(0, 20, 300)
    p = np.array([15.2, 10.1, np.log(8.0), np.log(3.0), 0.4, 30.0, 200.0, np.log(0.9)])
    _, d, J = grey_rim_model(p, xs, ys, jac=True)
    for k in range(8):
        dp = np.zeros(8)
        dp[k] = 1e-6
        num = (grey_rim_model(p + dp, xs, ys)[0] - grey_rim_model(p - dp, xs, ys)[0]) / 2e-6
        assert np.abs(J[:, k] - num).max() < 1e-5 * max(1.0, np.abs(num).max())
    # d is the signed distance to the rim to first order: on the rim 0, outside > 0
    t = np.linspace(0, 2 * np.pi, 50)
    ex = 15.2 + 8 * np.cos(t) * np.cos(0.4) - 3 * np.sin(t) * np.sin(0.4)
    ey = 10.1 + 8 * np.cos(t) * np.sin(0.4) + 3 * np.sin(t) * np.cos(0.4)
    assert np.abs(grey_rim_model(p, ex, ey)[1]).max() < 1e-9
    on_rim = grey_rim_model(p, np.array([15.2 + 9 * np.cos(0.4)]),
                            np.array([10.1 + 9 * np.sin(0.4)]))[1][0]
    assert on_rim \
        == pytest.approx(1.0, abs=1e-9)


def test_grey_rim_fit_shrinks_a_seed_grown_over_paper():
    centre, axes, ang = (31.3, 30.7), (9.0, 4.0), 20.0
    img, _ = render(centre, axes, ang, blur=0.7, noise=1.5)
    seed = ((centre[0] + 0.8, centre[1] - 0.6), (2 * axes[0] + 3.0, 2 * axes[1] + 2.0), ang + 6.0)
    fit = fit_grey_rim(img.astype(np.float32), seed, 25.0, 220.0, 1.5)
    assert fit is not None
    (cx, cy), (w, h), a = fit[0]
    assert np.hypot(cx - centre[0], cy - centre[1]) < 0.05
    assert abs(w - 2 * axes[0]) < 0.15 and abs(h - 2 * axes[1]) < 0.15 and abs(a - ang) < 1.0
    assert 0 < fit[1] < 0.05


def test_warm_start_from_onnx_reproduces_the_shipped_network(tmp_path):
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")
    sys.path.insert(0, str(ROOT / "tools"))
    import train_detector as td

    from peghole_cli.vision.detector import BUILTIN_MODEL, load_session, parse_meta

    model = td.build_torch_model(td.infer_width(BUILTIN_MODEL))
    td.init_from_onnx(model, BUILTIN_MODEL, torch.rand(4, 1, 96, 128))
    model.eval()
    meta = parse_meta(load_session(BUILTIN_MODEL, 1).get_modelmeta().custom_metadata_map)
    out = tmp_path / "re.onnx"
    td.export_onnx(model, meta, out)
    x = np.random.default_rng(0).random((1, 1, 128, 160)).astype(np.float32)
    a = load_session(BUILTIN_MODEL, 1).run(None, {"images": x})
    b = load_session(out, 1).run(None, {"images": x})
    for p, q in zip(a, b, strict=False):
        assert np.abs(p - q).max() < 1e-4


def test_warm_start_at_another_image_scale_scales_the_anchors():
    sys.path.insert(0, str(ROOT / "tools"))
    import train_detector as td

    assert td.vga_input_size(0.5) == (320, 256)
    assert td.vga_input_size(0.6) == (384, 288)
    assert td.vga_input_size(0.75) == (480, 384)
    assert td.anchor_rescale(0.5, 0.6) == pytest.approx(1.2)
    assert td.anchor_rescale(None, 0.75) == pytest.approx(1.5)
    assert td.anchor_rescale(0.6, 0.6) == 1.0


def test_a_diverged_seed_fit_does_not_reach_cv2_remap():
    """A seed ellipse of thousands of px (a diverged fit, seen on randomized-appearance worlds)
    made the rays longer than cv2.remap accepts (SHRT_MAX columns): an OpenCV error in the
    detect stage.  The rays now stay within the ROI and a non-finite seed gives no fit."""
    from peghole_cli.vision.hole_centre import _fit_rim

    img, _ = render((31.3, 30.7), (8.0, 5.5), 25.0)
    roi = img.astype(np.float32)
    smooth = cv2.GaussianBlur(roi, (0, 0), 1.0)
    c0 = np.array([31.3, 30.7])
    huge = _fit_rim(roi, smooth, c0, (5.0e4, 3.0e4, 0.3), 120.0, None, 2.0, HoleCentreConfig())
    assert huge is None  # nothing near a 50 000 px rim: no fit, and no exception
    sane = _fit_rim(roi, smooth, c0, (8.0, 5.5, np.deg2rad(25.0)), 120.0, None, 2.0,
                    HoleCentreConfig())
    assert sane is not None and np.hypot(*(np.asarray(sane[0][0]) - c0)) < 0.3
    assert _fit_rim(roi, smooth, c0, (np.nan, 5.5, 0.0), 120.0, None, 2.0,
                    HoleCentreConfig()) is None
