"""Stage reconstruct on a synthetic scan: a speckled plane with two through-holes seen from two
views by the nominal rig (tests/reconstruct_synth.py); every artefact checked against the truth."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from peghole_cli import artefacts
from peghole_cli.config import ReconstructConfig
from peghole_cli.dic import read_cloud_ply, read_ply
from peghole_cli.dic import reconstruct as rec
from tests import reconstruct_synth as RS


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    return RS.reconstructed(tmp_path_factory)


def plane_distance_cam(run, T_base_cam, p_cam):
    p = p_cam @ T_base_cam[:3, :3].T + T_base_cam[:3, 3]
    return run.surface.plane.distance(p)


def test_each_view_cloud_lies_on_the_plane_in_its_own_camera_frame(run):
    for k, T in enumerate(run.T_base_cams):
        c = read_cloud_ply(run.root / "reconstruct" / f"view_{k:02d}.ply")
        assert c.valid.sum() > 4000
        d = plane_distance_cam(run, T, c.xyz[c.valid])
        assert np.sqrt(np.mean(d**2)) < 0.03e-3
        assert abs(d.mean()) < 0.01e-3


def test_holes_and_the_background_are_masked(run):
    """No subset straddles a hole's rim or the plane's edge: every point is at least half a
    subset (10 px = 4.7 mm here) inside the speckled surface."""
    e2 = np.cross(run.surface.plane.normal, run.surface.plane.e1)
    for k, T in enumerate(run.T_base_cams):
        c = read_cloud_ply(run.root / "reconstruct" / f"view_{k:02d}.ply")
        p = c.xyz @ T[:3, :3].T + T[:3, 3] - run.surface.plane.point
        s = np.column_stack([p @ run.surface.plane.e1, p @ e2])
        d_hole = np.min(np.linalg.norm(s[:, None] - run.surface.holes_s[None], axis=2), axis=1)
        assert d_hole.min() > RS.HOLE_RADIUS_M + 3.5e-3
        half = np.array(run.surface.plane.half_extent)
        assert (np.abs(s) < half - 3.5e-3).all()


def test_merge_recovers_the_relative_camera_pose(run):
    tr = json.loads((run.root / "reconstruct" / "transforms.json").read_text())
    T01 = np.asarray(tr["T_cam0_camk"][1])
    T01_true = np.linalg.inv(run.T_base_cams[0]) @ run.T_base_cams[1]
    dR = T01[:3, :3].T @ T01_true[:3, :3]
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.01
    assert np.linalg.norm(T01[:3, 3] - T01_true[:3, 3]) < 0.05e-3
    assert tr["pairs"][0]["method"] == "dic"
    assert tr["pairs"][0]["initial_guess"] == "prediction"  # seeded by the robot, no SIFT
    assert tr["merge_error_mm_mean"] < 0.03
    assert tr["pairs"][0]["kinematic_disagreement_mm"] < 0.05
    np.testing.assert_allclose(tr["T_base_camera0"], run.T_base_cams[0], atol=1e-12)


def test_merged_cloud_and_mesh_are_in_view0s_frame(run):
    v, _ = read_ply(run.root / "reconstruct" / "merged.ply")
    xyz = np.column_stack([v["x"], v["y"], v["z"]])
    assert set(np.unique(v["view"])) == {0, 1}
    d = plane_distance_cam(run, run.T_base_cams[0], xyz)
    assert np.sqrt(np.mean(d**2)) < 0.03e-3
    mv, faces = read_ply(run.root / "reconstruct" / "mesh.ply")
    fn = np.load(run.root / "reconstruct" / "mesh_face_normals.npy")
    assert len(faces) == len(fn) > 8000
    n_cam0 = run.T_base_cams[0][:3, :3].T @ run.surface.plane.normal  # towards the camera
    ang = np.degrees(np.arccos(np.clip(fn @ n_cam0, -1, 1)))
    assert np.median(ang) < 1.0  # per-triangle normals of ~2 mm triangles: noisy but unbiased
    mean_n = fn.mean(0) / np.linalg.norm(fn.mean(0))
    assert np.degrees(np.arccos(np.clip(mean_n @ n_cam0, -1, 1))) < 0.05


def test_metrics(run):
    m = RS.run_stage("reconstruct", run.root)
    assert m["n_points"] == sum(m["n_points_per_view"]) > 9000
    assert 0.5 < m["valid_fraction"] <= 1.0
    assert m["merge_error_mm_mean"] < 0.03 and m["merge_error_mm_std"] < 0.03
    assert m["points_per_second"] > 0
    assert "reconstruction_error_mm_rms" not in m  # no backend, no ground truth


def digest(folder):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.iterdir()) if p.is_file()}


def test_outputs_are_bit_identical_across_runs(run):
    first = digest(run.root / "reconstruct")
    RS.run_stage("reconstruct", run.root)
    assert digest(run.root / "reconstruct") == first


def test_masks():
    m = rec.hole_mask((100, 120), [{"box_xyxy": [40, 30, 60, 50]}], 2.0)
    assert not m[40, 50] and not m[40, 38] and m[40, 36] and m[10, 10]
    img = np.full((60, 80), 120, np.uint8)
    rng = np.random.default_rng(0)
    img[:, 40:] = np.where(rng.random((60, 40)) < 0.5, 20, 230)
    t = rec.texture_mask(img, 6.0)
    # the 7 px window reaches 3 px onto the plain side, no further
    assert not t[:, :37].any() and t[:, 37:].all()
    assert rec.mask_roi(t, 5) == (32, 0, 79, 59)


def test_merge_falls_back_to_the_kinematics_without_overlap(run):
    views = artefacts.load_views(run.root / "scan")
    rig, X = artefacts.load_rig(run.root / "calibrate")
    clouds = [read_cloud_ply(run.root / "reconstruct" / f"view_{k:02d}.ply") for k in (0, 1)]
    left0 = artefacts.read_gray(views[0].left)
    blank = np.full_like(left0, 128)
    logs = []
    T, pairs, d = rec.merge([left0, blank], clouds, views, X, ReconstructConfig(), logs.append)
    assert pairs[0]["method"] == "kinematic" and len(d) == 0 and logs
    np.testing.assert_allclose(T[1], np.linalg.inv(run.T_base_cams[0]) @ run.T_base_cams[1],
                               atol=1e-9)


def test_merge_redoes_a_pair_with_sift_when_the_kinematic_guess_is_wrong(run):
    """A flange pose 25 mm (~50 px) off seeds the DIC nowhere near the truth: too few of the
    predicted points match, and the pair is registered again from a SIFT homography."""
    from dataclasses import replace

    views = artefacts.load_views(run.root / "scan")
    rig, X = artefacts.load_rig(run.root / "calibrate")
    clouds = [read_cloud_ply(run.root / "reconstruct" / f"view_{k:02d}.ply") for k in (0, 1)]
    lefts = [artefacts.read_gray(v.left) for v in views]
    T_off = views[1].T_base_flange.copy()
    T_off[:3, 3] += [0.025, 0.0, 0.0]
    views = [views[0], replace(views[1], T_base_flange=T_off)]
    logs = []
    T, pairs, _ = rec.merge(lefts, clouds, views, X, ReconstructConfig(), logs.append, rig)
    assert pairs[0]["method"] == "dic" and pairs[0]["initial_guess"] == "sift"
    assert any("using SIFT" in m for m in logs)
    T_true = np.linalg.inv(run.T_base_cams[0]) @ run.T_base_cams[1]
    assert np.linalg.norm(T[1][:3, 3] - T_true[:3, 3]) < 0.05e-3
    assert pairs[0]["kinematic_disagreement_mm"] > 20.0


def test_stage_loader_keeps_the_image_depth(tmp_path):
    """A 16-bit PNG stays 16-bit (IMREAD_GRAYSCALE made a 12-bit camera's image grey levels
    2..13 and 0 % valid); a colour file is read as one grey channel."""
    import cv2

    a = (np.arange(64 * 48, dtype=np.uint32).reshape(48, 64) * 37 % 4096).astype(np.uint16)
    cv2.imwrite(str(tmp_path / "a.png"), a)
    back = artefacts.read_gray(tmp_path / "a.png")
    assert back.dtype == np.uint16
    np.testing.assert_array_equal(back, a)
    cv2.imwrite(str(tmp_path / "c.png"), np.dstack([a.astype(np.uint8)] * 3))
    assert artefacts.read_gray(tmp_path / "c.png").ndim == 2
    with pytest.raises(Exception, match="not an image"):
        artefacts.read_gray(tmp_path / "missing.png")



def test_scans_the_dic_cannot_use_fail_in_one_line(tmp_path):
    """Views without a usable speckle (overexposed to one grey level, as under a randomized
    exposure gain of 1.6; or left and right showing unrelated texture) fail the stage with a
    TaskFailed naming why, not a ValueError from the DIC or the mesher (which reached the
    command line as a traceback)."""
    import cv2

    from peghole_cli.errors import TaskFailed

    synth_run = RS.build(tmp_path)
    views = sorted((tmp_path / "scan").glob("view_*.png"))
    for p in views:
        cv2.imwrite(str(p), np.full((RS.H, RS.W), 255, np.uint8))
    with pytest.raises(TaskFailed, match=r"view 0 .*constant .*255"):
        RS.run_stage("reconstruct", synth_run.root)
    rng = np.random.default_rng(3)
    for p in views:  # texture, but nothing the two imagers share
        cv2.imwrite(str(p), cv2.GaussianBlur(rng.integers(0, 256, (RS.H, RS.W), np.uint8),
                                             (5, 5), 1.5))
    with pytest.raises(TaskFailed, match=r"matched [0-2] point\(s\) in 2 views"):
        RS.run_stage("reconstruct", synth_run.root)
