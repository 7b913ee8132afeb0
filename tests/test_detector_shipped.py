"""The shipped detector: its metadata, a fresh scan image from an unseen seed, the CLI and stage.

The scan image is rendered by the MuJoCo backend from ``scene.seed = 4321`` (the training worlds
are seeds 10000-10074, the test split's 900000-): camera 300 mm above the placed workpiece,
looking down, as the scan stage's first view does.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from peghole_cli.cli import main
from peghole_cli.vision.detector import BUILTIN_MODEL, HoleDetector, read_image
from peghole_cli.vision.hole_labels import Pinhole, hole_labels

pytestmark = pytest.mark.skipif(not BUILTIN_MODEL.is_file(), reason="no shipped detector model")
SEED = 4321


@pytest.fixture(scope="module")
def scan_scene():
    """(left image, hole labels, T_base_cam, Pinhole) of a fresh scan-like view."""
    pytest.importorskip("mujoco")
    import backends.mujoco  # noqa: F401  (MUJOCO_GL before mujoco is imported)
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.config import Config
    from peghole_cli.control.ik import ik
    from peghole_cli.control.model import PandaModel

    cfg = Config(scene={"seed": SEED})
    b = MujocoBackend(cfg)
    gt = b.ground_truth()
    model = PandaModel.from_config(cfg)
    T_bw = gt.T_base_workpiece
    T_bc = np.eye(4)
    T_bc[:3, :3] = T_bw[:3, :3] @ np.diag([1.0, -1.0, -1.0])
    T_bc[:3, 3] = T_bw[:3, 3] + [0.0, 0.0, 0.07 + 0.30]
    res = ik(model, T_bc, cfg.robot.q_home_rad, gt.T_flange_camera)
    assert res.converged
    b._set_joint_positions(res.q)
    frame = b.camera.capture()
    T_base_cam = model.fk(b.robot.read_once().q, gt.T_flange_camera)
    c = cfg.camera
    cam = Pinhole.centred(c.width_px, c.height_px, c.fx_px, c.fy_px)
    labels = hole_labels(np.array([h.T_base_hole for h in gt.holes]),
                         0.5 * gt.holes[0].diameter_m, T_base_cam, cam)
    b.close()
    return frame.left, labels, T_base_cam, cam


@pytest.fixture(scope="module")
def scan_view(scan_scene):
    return scan_scene[:2]


def test_shipped_model_metadata():
    det = HoleDetector("builtin", centroids=False)
    m = det.meta
    assert m.names == ("hole",) and m.strides == (16, 32)
    assert len(m.dataset_sha256) == 64 and m.image_scale == 0.6
    assert m.input_size == (384, 288)  # a 640 x 480 frame at 0.6, a multiple of 32 already
    assert all(a.shape == (3, 2) for a in m.anchors.values())
    assert BUILTIN_MODEL.stat().st_size < 10e6
    # training.json beside the model describes this very file
    import hashlib

    tj = json.loads((BUILTIN_MODEL.parent / "training.json").read_text())
    assert tj["onnx_sha256"] == hashlib.sha256(BUILTIN_MODEL.read_bytes()).hexdigest()
    assert tj["image_scale"] == m.image_scale and tj["dataset_sha256"] == m.dataset_sha256
    for s, a in m.anchors.items():
        np.testing.assert_allclose(a, tj["anchors"][str(s)], atol=0.01)


def test_finds_the_four_holes_of_an_unseen_scan_image(scan_view):
    img, labels = scan_view
    assert img.shape == (720, 1280) and len(labels) == 4
    assert all(lab.status == "full" for lab in labels)
    dets = HoleDetector("builtin").detect(img)
    assert len(dets) == 4
    truth = np.array([lab.centre_xy for lab in labels])
    for d in dets:
        err = np.linalg.norm(truth - d.centroid_xy, axis=1)
        assert err.min() < 0.35, (d.box_xyxy, err.min())  # measured: 0.07-0.26 px
        assert d.score > 0.5 and 0 < d.centroid_sigma_px < 0.5
    found = {int(np.argmin(np.linalg.norm(truth - d.centroid_xy, axis=1))) for d in dets}
    assert found == {0, 1, 2, 3}
    # The same holes in the paper's 640 x 480 frame size: a crop around the image centre.
    crop = img[120:600, 320:960]
    inside = [lab for lab in labels
              if 330 < lab.centre_xy[0] < 950 and 130 < lab.centre_xy[1] < 590]
    dets = HoleDetector("builtin").detect(crop)
    assert len(dets) >= len(inside)


def test_cli_prints_boxes_and_writes_overlays(scan_view, tmp_path, capsys):
    img, labels = scan_view
    p = tmp_path / "view_00_left.png"
    cv2.imwrite(str(p), img)
    assert main(["detect", str(p), "--json", "--out", str(tmp_path / "ov")]) == 0
    out = json.loads(capsys.readouterr().out)
    dets = out["images"][0]["detections"]
    assert len(dets) == 4
    assert all(len(d["box_xyxy"]) == 4 and d["centroid_xy"] is not None for d in dets)
    ov = cv2.imread(str(tmp_path / "ov" / "view_00_left_detect.png"))
    assert ov.shape == (720, 1280, 3)
    assert main(["detect", str(p)]) == 0
    table = capsys.readouterr().out
    assert "4 holes" in table and len(table.strip().splitlines()) == 6


def test_detect_stage_on_scan_folder(scan_view, tmp_path):
    from peghole_cli.config import Config
    from peghole_cli.stages import detect
    from peghole_cli.stages.context import Progress, StageContext

    img, _ = scan_view
    scan = tmp_path / "scan"
    scan.mkdir()
    cv2.imwrite(str(scan / "view_00_left.png"), img)
    cv2.imwrite(str(scan / "view_00_right.png"), img[:, ::-1].copy())
    (scan / "views.json").write_text(json.dumps(
        {"views": [{"index": 0, "left": "view_00_left.png", "right": "view_00_right.png"}]}))
    out = tmp_path / "detect"
    out.mkdir()
    ctx = StageContext("detect", Config(), out, {"scan": scan}, lambda: None, Progress(quiet=True))
    metrics = detect.run(ctx)
    assert metrics["n_detections"] == 8 and metrics["ms_per_image"] > 0
    rec = json.loads((out / "detections.json").read_text())["images"]
    assert [(r["view"], r["side"]) for r in rec] == [("0", "left"), ("0", "right")]
    # The mirrored right image: same holes, mirrored centres.
    cl = sorted(d["centroid_xy"][1] for d in rec[0]["detections"])
    cr = sorted(d["centroid_xy"][1] for d in rec[1]["detections"])
    np.testing.assert_allclose(cl, cr, atol=0.3)
    m = rec[0]["detections"][0]["mask"]
    assert cv2.imread(str(out / m["file"]), cv2.IMREAD_GRAYSCALE).max() == 255
    assert (out / "overlays" / "view_00_left.png").is_file()
    assert len(detect.key_extra(Config())) == 64


def test_non_image_and_wrong_shape_inputs_are_clear_errors(tmp_path, capsys):
    txt = tmp_path / "notes.txt"
    txt.write_text("not an image")
    assert main(["detect", str(txt)]) == 2
    err = capsys.readouterr().err
    assert "notes.txt" in err and "not an image" in err and "Traceback" not in err
    tiny = tmp_path / "tiny.png"
    cv2.imwrite(str(tiny), np.zeros((8, 500), np.uint8))
    assert main(["detect", str(tiny)]) == 2
    err = capsys.readouterr().err
    assert "tiny.png" in err and "(8, 500)" in err
    assert main(["detect", str(tmp_path / "missing.png")]) == 2
    assert "missing.png" in capsys.readouterr().err
    with pytest.raises(Exception, match="uint16|8-bit"):
        read_image(_png16(tmp_path))


def _png16(tmp_path):
    p = tmp_path / "deep.png"
    cv2.imwrite(str(p), np.zeros((64, 64), np.uint16))
    return p
