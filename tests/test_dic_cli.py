"""``peghole dic``: a user's stereo pair (16-bit PNGs and an OpenCV FileStorage calibration as
the calibrate stage writes it) in, points / arrays / summary / overview out; bad inputs exit 2
with one line."""

import json

import cv2
import numpy as np
import pytest

from peghole_cli.cli import main
from peghole_cli.dic import read_ply, synth
from tests import dic_synth as S


@pytest.fixture(scope="module")
def pair_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("dic_cli")
    rig, T = synth.converging_rig(22.0, 0.3, width=320, height=240, f_px=500.0)
    plane = synth.Plane(np.array([0.0, 0, 0.3]), np.array([0, 0, -1.0]), np.array([1.0, 0, 0]),
                        (0.2, 0.2))  # fmt: skip
    pat = synth.make_pattern((-150, -150, 150, 150), radius=0.8, edge_sigma=0.2, black=15,
                             white=240, seed=4)  # fmt: skip
    left, right, _ = S.render_stereo(plane, rig, T, seed=2, pat=pat)
    cv2.imwrite(str(d / "L.png"), left.astype(np.uint16) * 257)
    cv2.imwrite(str(d / "R.png"), right.astype(np.uint16) * 257)
    K = np.array([[500.0, 0, 159.5], [0, 500.0, 119.5], [0, 0, 1]])
    fs = cv2.FileStorage(str(d / "cal.yml"), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 320)
    fs.write("image_height", 240)
    for k, v in (("K_left", K), ("dist_left", np.zeros((1, 5))), ("K_right", K),
                 ("dist_right", np.zeros((1, 5))), ("R", rig.right_from_left.R_to_from),
                 ("T", rig.right_from_left.t_to_from_m.reshape(3, 1))):  # fmt: skip
        fs.write(k, v)
    fs.release()
    roi = np.zeros((240, 320), np.uint8)
    roi[40:200, 60:260] = 255
    cv2.imwrite(str(d / "roi.png"), roi)
    return d, plane, T


def test_stereo_run_writes_every_artefact(pair_files, capsys):
    d, plane, T = pair_files
    out = d / "out"
    rc = main(["dic", str(d / "L.png"), str(d / "R.png"), "--calibration", str(d / "cal.yml"),
               "--out", str(out), "--roi", str(d / "roi.png"), "--step", "4"])  # fmt: skip
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    masked = s["failure_reasons"].get("MASKED", 0)  # subsets that cross the ROI's edge
    assert s["n_valid"] > 0.95 * (s["n_points"] - masked) and s["points_per_second"] > 0
    assert s["n_points"] == s["n_valid"] + sum(s["failure_reasons"].values())
    z = np.load(out / "dic.npz")
    for k in ("left_xy", "right_xy", "zncc", "valid", "xyz"):
        assert len(z[k]) == s["n_points"]
    v, _ = read_ply(out / "points.ply")
    xyz = np.column_stack([v["x"], v["y"], v["z"]])
    assert len(xyz) == s["n_valid"]
    dist = plane.distance(xyz @ T[:3, :3].T + T[:3, 3])
    assert np.sqrt(np.mean(dist**2)) < 0.05e-3
    png = cv2.imread(str(out / "overview.png"))
    assert png.shape == (240, 640, 3)
    assert "points valid" in capsys.readouterr().out


def test_2d_mode(pair_files, tmp_path):
    d, _, _ = pair_files
    ref = cv2.imread(str(d / "L.png"), cv2.IMREAD_UNCHANGED)
    M = np.float32([[1, 0, 3.4], [0, 1, -2.2]])
    cv2.imwrite(str(tmp_path / "def.tif"), cv2.warpAffine(ref.astype(np.float32), M, (320, 240),
                                                          flags=cv2.INTER_CUBIC))  # fmt: skip
    rc = main(["dic", str(d / "L.png"), str(tmp_path / "def.tif"), "--2d", "--out",
               str(tmp_path / "o")])  # fmt: skip
    assert rc == 0
    z = np.load(tmp_path / "o" / "dic.npz")
    disp = z["right_xy"][z["valid"]] - z["left_xy"][z["valid"]]
    assert z["valid"].mean() > 0.9
    np.testing.assert_allclose(np.median(disp, axis=0), [3.4, -2.2], atol=0.02)


def _bad_cal(d, tmp_path, drop=None, size=None):
    fs = cv2.FileStorage(str(d / "cal.yml"), cv2.FILE_STORAGE_READ)
    vals = {k: fs.getNode(k) for k in ("image_width", "image_height", "K_left", "dist_left",
                                         "K_right", "dist_right", "R", "T")}  # fmt: skip
    vals = {k: (n.real() if k.startswith("image") else n.mat()) for k, n in vals.items()}
    fs.release()
    if size:
        vals["image_width"] = size
    vals.pop(drop, None)
    p = tmp_path / "bad.yml"
    fs = cv2.FileStorage(str(p), cv2.FILE_STORAGE_WRITE)
    for k, v in vals.items():
        fs.write(k, int(v) if k.startswith("image") else v)
    fs.release()
    return p


@pytest.mark.parametrize("case, needle", [
    ("missing_image", "no such file"),
    ("not_an_image", "not an image"),
    ("no_calibration", "needs --calibration"),
    ("missing_key", "missing dist_right"),
    ("wrong_size", "is for 330x240"),
    ("text_calibration", "not an OpenCV FileStorage"),
    ("2d_with_calibration", "--2d takes no --calibration"),
    ("even_subset", "--subset must be an odd"),
    ("constant", "constant"),
])  # fmt: skip
def test_bad_inputs_exit_2_with_one_line(pair_files, tmp_path, capsys, case, needle):
    d, _, _ = pair_files
    L, R, cal = str(d / "L.png"), str(d / "R.png"), str(d / "cal.yml")
    extra = []
    if case == "missing_image":
        L = str(tmp_path / "nope.png")
    elif case == "not_an_image":
        (tmp_path / "x.png").write_text("hello")
        L = str(tmp_path / "x.png")
    elif case == "missing_key":
        cal = str(_bad_cal(d, tmp_path, drop="dist_right"))
    elif case == "wrong_size":
        cal = str(_bad_cal(d, tmp_path, size=330))
    elif case == "text_calibration":
        (tmp_path / "c.yml").write_text("this is not a calibration\n")
        cal = str(tmp_path / "c.yml")
    elif case == "2d_with_calibration":
        extra = ["--2d"]
    elif case == "even_subset":
        extra = ["--subset", "20"]
    elif case == "constant":
        cv2.imwrite(str(tmp_path / "flat.png"), np.full((240, 320), 99, np.uint8))
        L = str(tmp_path / "flat.png")
    args = ["dic", L, R, "--out", str(tmp_path / "o")] + extra
    if case != "no_calibration":
        args += ["--calibration", cal]
    rc = main(args)
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert needle in err[-1]
    assert "Traceback" not in "\n".join(err)
