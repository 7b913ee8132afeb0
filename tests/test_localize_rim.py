"""Model-based multi-view rim fit (`vision.localize.fit_hole_rim`): a hole in a tilted speckled
plane rendered by two cameras, with speckle ink (lighter than the hole, as the simulator paints
it) clinging to a third of its rim -- the bias that averaging centroids over views cannot remove."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from peghole_cli.camera import Camera
from peghole_cli.vision import localize as loc

W, H, F_PX = 480, 360, 640.0
K = np.array([[F_PX, 0, (W - 1) / 2], [0, F_PX, (H - 1) / 2], [0, 0, 1.0]])
R_M = 0.0062
PAPER, INK, HOLE = 220.0, 25.0, 8.0


def plane_frame(tilt_deg=12.0):
    a = np.radians(tilt_deg)
    n = np.array([0.0, np.sin(a), -np.cos(a)])  # towards the cameras
    e1 = np.array([1.0, 0.0, 0.0])
    return np.array([0.004, -0.003, 0.30]), e1, np.cross(n, e1), n


def render(T_cam_frame, specks, centre_s, ss=3, blur_px=0.6, seed=0):
    """Grey image of the plane: paper, ink discs (s1, s2, radius), the hole at ``centre_s``."""
    o, e1, e2, n = plane_frame()
    ys, xs = np.mgrid[0:H * ss, 0:W * ss]
    uv = np.column_stack([(xs.ravel() + 0.5) / ss - 0.5, (ys.ravel() + 0.5) / ss - 0.5])
    d = np.column_stack([(uv - K[:2, 2]) / F_PX, np.ones(len(uv))])
    R, t = T_cam_frame[:3, :3], T_cam_frame[:3, 3]
    c = -R.T @ t  # camera centre in the frame
    dw = d @ R  # directions in the frame
    lam = ((o - c) @ n) / (dw @ n)
    p = c + lam[:, None] * dw - o
    s = np.column_stack([p @ e1, p @ e2])
    img = np.full(len(s), PAPER)
    for s1, s2, r in specks:
        img[np.hypot(s[:, 0] - s1, s[:, 1] - s2) < r] = INK
    img[np.hypot(s[:, 0] - centre_s[0], s[:, 1] - centre_s[1]) < R_M] = HOLE
    img = img.reshape(H * ss, W * ss).reshape(H, ss, W, ss).mean((1, 3))
    img = cv2.GaussianBlur(img, (0, 0), blur_px)
    return img + np.random.default_rng(seed).normal(0, 1.5, img.shape)


@pytest.fixture(scope="module")
def scene():
    o, e1, e2, n = plane_frame()
    centre_s = np.array([0.0005, -0.0004])
    rng = np.random.default_rng(3)
    specks = [(x, y, 0.0008) for x, y in rng.uniform(-0.014, 0.014, (90, 2))
              if np.hypot(x - centre_s[0], y - centre_s[1]) > R_M + 0.0012]
    # ink clinging to the rim over about 120°, 0.5-2 mm wide
    for th in np.radians(np.arange(20, 140, 8)):
        specks.append((centre_s[0] + (R_M + 0.0006) * np.cos(th),
                       centre_s[1] + (R_M + 0.0006) * np.sin(th), 0.0011))
    cams = [np.eye(4), np.eye(4)]
    cams[1][:3, 3] = [-0.05, 0.0, 0.0]  # the right imager, 50 mm baseline
    images = [loc.RimImage(render(T, specks, centre_s, seed=i), T, Camera(K, np.zeros(5)))
              for i, T in enumerate(cams)]
    g1, g2 = np.meshgrid(np.linspace(-0.018, 0.018, 37), np.linspace(-0.018, 0.018, 37))
    ring = o + g1.reshape(-1, 1) * e1 + g2.reshape(-1, 1) * e2
    surf = loc.fit_local_surface(ring, o + 0.0005 * e1, 0.009, 0.018)
    true = o + centre_s[0] * e1 + centre_s[1] * e2
    return images, surf, true, n


def dark_centroid_error_m(images, true):
    """Error of the centroid of the dark region under half the paper level (view 0), in metres
    on the plane (0.47 mm a pixel)."""
    img = images[0].gray
    uv_true = images[0].project(true[None])[0]
    bw = (img < 0.5 * (PAPER + HOLE)).astype(np.uint8)
    _, lab = cv2.connectedComponents(bw, connectivity=4)
    m = lab == lab[int(round(uv_true[1])), int(round(uv_true[0]))]
    ys, xs = np.nonzero(m)
    return np.hypot(xs.mean() - uv_true[0], ys.mean() - uv_true[1]) * 0.30 / F_PX


def test_rim_fit_recovers_the_centre_despite_speckles_on_the_rim(scene):
    images, surf, true, n = scene
    assert dark_centroid_error_m(images, true) > 0.2e-3  # the bias this fit is for
    start = true + 0.0004 * np.array([-0.6, 0.8, 0.0])  # as far off as the biased centroid
    fit = loc.fit_hole_rim(images, surf, surf.project(start), R_M)
    e = fit.centre - true
    assert np.linalg.norm(e) < 0.05e-3
    assert abs(e @ n) < 0.01e-3  # on the surface
    assert loc.angle_deg(fit.axis, n) < 0.05
    assert fit.n_images == 2 and fit.n_edges > 0.4 * fit.n_profiles
    assert fit.rms_px < 0.2 and 0 < fit.sigma_m < 0.02e-3


def test_rim_fit_is_deterministic_and_fails_loudly_without_a_hole(scene):
    images, surf, true, _ = scene
    a = loc.fit_hole_rim(images, surf, true, R_M)
    b = loc.fit_hole_rim(images, surf, true, R_M)
    assert a.centre.tobytes() == b.centre.tobytes()
    blank = [loc.RimImage(np.full((H, W), PAPER), im.T_cam_frame, im.camera) for im in images]
    with pytest.raises(ValueError, match="rim edge samples"):
        loc.fit_hole_rim(blank, surf, true, R_M)


def test_rim_edge_offsets_reject_profiles_through_ink():
    s = np.arange(-4, 4.001, 0.25)
    clean = np.where(s < 0.3, HOLE, PAPER)
    inked = np.where(s < 0.0, HOLE, np.where(s < 2.0, INK, PAPER))
    prof = np.vstack([cv2.GaussianBlur(np.vstack([p] * 3), (0, 0), 2.4)[1] for p in (clean, inked)])
    off = loc.rim_edge_offsets(prof, s, HOLE, PAPER, INK)
    assert off[0] == pytest.approx(0.3, abs=0.08)
    assert np.isnan(off[1])
    assert np.isfinite(loc.rim_edge_offsets(prof, s, HOLE, PAPER)[1])  # without the ink level


def test_foot_level_edges_are_not_pushed_out_by_ink_near_the_rim():
    """Ink just OUTSIDE the rim (a gap of 0.8-1 px of paper between) leaves the profile hole ->
    paper and moves its half-level crossing outward by 0.1-0.2 px; the foot-level edge (``level``
    0.2) moves by a quarter of that or is dropped (too wide), and a clean edge is where the
    half-level one is."""
    s = np.arange(-4, 4.001, 0.25)
    fine = np.arange(-6, 6, 0.01)
    clean = np.where(fine < 0.0, HOLE, PAPER)
    near = [np.where(fine < 0.0, HOLE, np.where((fine > a) & (fine < a + w), INK, PAPER))
            for a, w in ((0.8, 0.5), (1.0, 1.0))]

    def blurred(p, shift):
        b = cv2.GaussianBlur(np.vstack([p] * 3), (0, 0), 65.0)[1]  # sigma 0.65 px (in 0.01 px)
        return np.interp(s, fine + shift, b)

    shifts = np.linspace(-0.3, 0.3, 12)
    prof = np.vstack([blurred(clean, d) for d in shifts] + [blurred(p, 0.0) for p in near] * 2)
    half = loc.rim_edge_offsets(prof, s, HOLE, PAPER, INK)
    foot = loc.rim_edge_offsets(prof, s, HOLE, PAPER, INK, level=0.2)
    assert np.abs(half[:12] - shifts).max() < 0.03  # the clean edges: right at the rim
    assert np.abs(foot[:12] - half[:12]).max() < 0.03
    assert np.all(half[12:] > 0.1)  # the ink beyond the gap drags the half level out ...
    assert np.all(np.isnan(foot[12:]) | (np.abs(foot[12:]) < 0.5 * half[12:]))  # ... the foot less


def test_foot_level_rim_fit_recovers_the_centre_too(scene):
    """The pipeline's default (``localize.rim_edge_level`` 0.2) on the same scene."""
    images, surf, true, n = scene
    start = true + 0.0004 * np.array([-0.6, 0.8, 0.0])
    fit = loc.fit_hole_rim(images, surf, surf.project(start), R_M, edge_level=0.2)
    assert np.linalg.norm(fit.centre - true) < 0.05e-3
    assert fit.n_edges > 0.3 * fit.n_profiles
