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

from peghole_cli.vision.hole_centre import hole_centre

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
    box = np.array([centre[0] - ex - 0.5, centre[1] - ey - 0.5, centre[0] + ex + 0.5, centre[1] + ey + 0.5])
    return np.clip(img, 0, 255).astype(np.uint8), box


def err(img, box, centre):
    c = hole_centre(img, box)
    assert c is not None
    return float(np.hypot(*(c.centre_xy - np.asarray(centre))))


def test_clean_hole_centre_is_sub_tenth_pixel():
    centre = (31.3, 30.7)
    img, box = render(centre, (8.0, 5.5), 25.0)
    assert err(img, box, centre) < 0.1


def test_speckles_stuck_to_the_rim_do_not_pull_the_centre():
    centre = (31.3, 30.7)
    # three ink dots overlapping the rim (the ellipse's outer edge) on one side
    blobs = [(31.3 + 8.6, 30.7, 2.2, 60), (31.3 + 6.5, 30.7 + 4.5, 2.0, 60), (31.3, 30.7 - 6.4, 2.4, 60)]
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
    for p, q in zip(a, b):
        assert np.abs(p - q).max() < 1e-4
