"""calibrate → scan → detect → reconstruct → localize on MuJoCo (12 calibration views, the default
scan), against the simulator's truth: the four holes' centres and axes, merge and surface errors,
and bit-identical outputs on a rerun.

Without the shipped detector model the detect stage is stood in for by the true hole boxes with
the detector's own sub-pixel centroid (`vision.hole_centre`) -- a perfect CNN.
"""

from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("backends.mujoco.backend")  # sets MUJOCO_GL before mujoco loads

from peghole_cli.config import load_config  # noqa: E402
from peghole_cli.scene.world import build_scene  # noqa: E402
from peghole_cli.vision.detector import BUILTIN_MODEL  # noqa: E402
from peghole_cli.vision.hole_centre import hole_centre  # noqa: E402
from tests import reconstruct_synth as RS  # noqa: E402

pytestmark = pytest.mark.slow
REPO = Path(__file__).resolve().parents[1]
SETTINGS = ("scene.seed=3", "calibrate.n_views=12")


def peghole(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=600)


def with_settings(verb: str, run_dir: Path) -> list[str]:
    args = [verb, "--run-dir", str(run_dir)]
    for s in SETTINGS:
        args += ["--set", s]
    return args


def oracle_detections(run_dir: Path, config, gt) -> None:
    """detect/detections.json from the true hole rims (boxes) and `hole_centre` (centroids)."""
    cam = config.camera
    K = np.array([[cam.fx_px, 0, (cam.width_px - 1) / 2], [0, cam.fy_px, (cam.height_px - 1) / 2],
                  [0, 0, 1.0]])
    r = 0.5 * config.scene.workpiece.hole_diameter_m
    th = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    records = []
    for v in json.loads((run_dir / "scan" / "views.json").read_text())["views"]:
        T_left = np.asarray(v["T_base_flange"]) @ gt.T_flange_camera
        for side, off in (("left", 0.0), ("right", cam.baseline_m)):
            Tc = T_left @ RS.pose(np.eye(3), [off, 0.0, 0.0])
            img = np.asarray(cv2.imread(str(run_dir / "scan" / v[side]), cv2.IMREAD_GRAYSCALE))
            dets = []
            for h in gt.holes:
                T = h.T_base_hole
                rim = T[:3, 3] + r * (np.cos(th)[:, None] * T[:3, 0]
                                      + np.sin(th)[:, None] * T[:3, 1])
                uv = RS.project(Tc, K, rim)
                box = np.concatenate([uv.min(0) - 2.5, uv.max(0) + 2.5])
                if (box[0] < 0 or box[1] < 0 or box[2] > cam.width_px - 1
                        or box[3] > cam.height_px - 1):
                    continue
                hc = hole_centre(img, box)
                dets.append({"box_xyxy": box, "score": 0.99, "class": "hole",
                             "centroid_xy": None if hc is None else hc.centre_xy,
                             "centroid_sigma_px": None if hc is None else hc.sigma_px})
            records.append({"view": str(v["index"]), "side": side, "image": v[side],
                            "detections": dets})
    (run_dir / "detect").mkdir(exist_ok=True)
    RS.write_json(run_dir / "detect" / "detections.json", {"images": records})


class TruthOnly:
    def __init__(self, gt):
        self.gt = gt

    def __call__(self):
        return self

    def ground_truth(self):
        return self.gt


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    d = tmp_path_factory.mktemp("localize_mujoco")
    r = peghole(*with_settings("scan", d))
    assert r.returncode == 0, r.stderr[-3000:]
    config = load_config(d / "config.yaml")
    gt = build_scene(config).ground_truth(False)
    if BUILTIN_MODEL.is_file():
        r = peghole(*with_settings("reconstruct", d))
        assert r.returncode == 0, r.stderr[-3000:]
        metrics = {s: json.loads((d / s / "manifest.json").read_text())["metrics"]
                   for s in ("reconstruct", "localize")}
    else:
        oracle_detections(d, config, gt)
        metrics = {s: RS.run_stage(s, d, config, TruthOnly(gt))
                   for s in ("reconstruct", "localize")}
    return d, config, gt, metrics


def test_holes_within_the_task_tolerance(run):
    _, _, gt, m = run
    loc = m["localize"]
    assert loc["n_holes"] == len(gt.holes) == 4
    assert loc["unmatched_true_holes"] == [] and loc["unmatched_estimated_holes"] == []
    # Speckles touching a hole's rim bias the detector's centroids by up to ~1 px (0.47 mm)
    # alike in every view; the multi-view rim fit of the nominal circle is not pulled by them.
    assert loc["n_rim_fits"] == 4
    assert max(loc["hole_position_error_mm"]) < 0.2  # the task's tolerance
    assert np.median(loc["hole_position_error_mm"]) < 0.1
    assert max(loc["hole_lateral_error_mm"]) < 0.2
    assert max(loc["hole_axis_error_deg"]) < 0.3
    # (Which of the rim fit, the centroid rays and the triangulated centroids is closest differs
    # from seed to seed; over the 160 holes of seeds 0-39 the rim fit's mean error is 0.045 mm,
    # the rays' 0.050, the triangulation's 0.105, and the centre used, the mean of the first
    # two, 0.034 mm.)
    assert min(loc["hole_n_views"]) >= 3


def test_reconstruction_and_merge_errors(run):
    _, _, _, m = run
    rec = m["reconstruct"]
    assert rec["merge_methods"] == ["dic"] * 3
    tr = json.loads((run[0] / "reconstruct" / "transforms.json").read_text())
    assert [p["initial_guess"] for p in tr["pairs"]] == ["prediction"] * 3  # no SIFT
    assert rec["merge_error_mm_mean"] < 0.08
    assert rec["reconstruction_error_mm_rms"] < 0.06
    # calibration: 1e-4 of baseline = 0.03 mm
    assert abs(rec["reconstruction_error_mm_mean"]) < 0.05
    assert rec["reconstruction_outlier_fraction"] < 0.01
    assert rec["n_points"] > 15000


def test_holes_json_is_what_approach_reads(run):
    from peghole_cli.control.target import parse_holes

    d, _, gt, _ = run
    doc = json.loads((d / "localize" / "holes.json").read_text())
    target, T, _ = parse_holes(doc)
    true_axes = np.array([h.T_base_hole[:3, 2] for h in gt.holes])
    assert np.max(true_axes @ T[:3, 2]) > np.cos(np.radians(0.3))  # outward, like the truth


def test_rerun_is_bit_identical(run):
    d, config, gt, _ = run

    def digest(stage):
        return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted((d / stage).iterdir()) if p.name != "manifest.json" and p.is_file()}

    before = {s: digest(s) for s in ("reconstruct", "localize")}
    for s in ("reconstruct", "localize"):
        RS.run_stage(s, d, config, TruthOnly(gt))
    assert {s: digest(s) for s in ("reconstruct", "localize")} == before


def test_centre_is_a_weighted_mean_of_the_rim_fit_and_the_rays(run):
    """Step 5: with ``rim_weight`` 0.5 the centre is the midpoint of the two estimates (on the
    fitted surface), so its error is at most the mean of theirs; where they are farther apart
    than ``rim_fusion_gate_m`` it is another point between them (`holes.far_weight`), so its
    error is at most the larger of theirs."""
    d, config, _, m = run
    assert config.localize.rim_weight == 0.5
    holes = json.loads((d / "localize" / "holes.json").read_text())["holes"]
    loc = m["localize"]
    shift_mm, fused = 0.0, []
    for h in holes:
        assert h["p_base_m_rim"] is not None
        rim, rays = np.array(h["p_base_m_rim"]), np.array(h["p_base_m_rays"])
        a = np.array(h["a_base"])
        fused.append(np.linalg.norm(rim - rays) <= config.localize.rim_fusion_gate_m)
        d_lat = (rays - rim) - ((rays - rim) @ a) * a
        e = np.array(h["p_base_m"]) - rim
        e_lat = e - (e @ a) * a
        w_rays = float(e_lat @ d_lat / (d_lat @ d_lat))  # the rays' share across the axis
        assert np.linalg.norm(e_lat - w_rays * d_lat) < 1e-6  # on the line between the two
        assert (w_rays == pytest.approx(0.5, abs=1e-3)) if fused[-1] else (-1e-9 <= w_rays <= 1.0)
        shift_mm = max(shift_mm, abs(float((e - w_rays * (rays - rim)) @ a)) * 1e3)
    assert shift_mm < 0.03  # along the axis: onto the fitted surface (the rays' sit on each view's)
    assert any(fused)  # (seed 0: the two agree on some holes)
    # Triangle inequality: a point between the two is no farther off than the worse of them, the
    # midpoint than their mean; the move onto the fitted surface adds at most its own length.
    for e, e_rim, e_ray, f in zip(loc["hole_position_error_mm"],
                                  loc["hole_position_error_mm_rim_fit"],
                                  loc["hole_position_error_mm_centroid_rays"], fused, strict=True):
        assert e <= (0.5 * (e_rim + e_ray) if f else max(e_rim, e_ray)) + shift_mm + 1e-4
