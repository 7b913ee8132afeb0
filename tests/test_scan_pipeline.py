"""`peghole scan` end to end on MuJoCo (reduced: 12 calibration views, 640 x 360 images): the
calibration recovers the true camera, the scan writes its artefacts, no command breaks the
libfranka limits, a second invocation skips both stages, and the recording replays bit-exactly."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

pytest.importorskip("backends.mujoco.backend")  # sets MUJOCO_GL before mujoco loads

from peghole_cli.config import Config  # noqa: E402
from peghole_cli.interfaces import ControlException  # noqa: E402
from peghole_cli.limits import JointLimitChecker  # noqa: E402
from peghole_cli.recording import codec  # noqa: E402
from peghole_cli.recording.mcap_io import iter_messages  # noqa: E402
from peghole_cli.scene.tool import nominal_T_flange_camera  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
REDUCED = ("camera.width_px=640", "camera.height_px=360", "camera.fx_px=320", "camera.fy_px=320",
           "calibrate.n_views=12", "calibrate.stand_off_m=0.22", "scan.image_margin_px=15",
           # The true mount is off the nominal one: the hand-eye calibration has to find it.
           "backend.perturbation.enabled=true", "backend.perturbation.camera_mount_mm=3",
           "backend.perturbation.camera_mount_deg=1")


def peghole(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], cwd=REPO,
                          capture_output=True, text=True, timeout=300)


def scan_args(run_dir: Path, *extra: str) -> list[str]:
    args = ["scan", "--run-dir", str(run_dir)]
    for s in (*REDUCED, *extra):
        args += ["--set", s]
    return args


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("scan")
    r = peghole(*scan_args(d))
    assert r.returncode == 0, r.stderr[-3000:]
    return d


def manifest(run_dir: Path, stage: str) -> dict:
    return json.loads((run_dir / stage / "manifest.json").read_text())


def test_calibration_recovers_the_true_camera(run_dir):
    m = manifest(run_dir, "calibrate")["metrics"]
    assert m["reprojection_error_px_left"] <= 0.05
    assert m["reprojection_error_px_right"] <= 0.05
    assert m["hand_eye_error_mm"] <= 0.5
    assert m["hand_eye_error_deg"] <= 0.1
    assert m["target_error_mm_mean"] <= 0.3
    gt = next(iter_messages(run_dir / "recording.mcap", ["/ground_truth"])).json()
    X_true = codec.decode_ground_truth(gt).T_flange_camera
    X_nominal = nominal_T_flange_camera(Config().camera)
    assert np.linalg.norm(X_true[:3, 3] - X_nominal[:3, 3]) > 1e-3  # the test means something
    c = json.loads((run_dir / "calibrate" / "calibration.json").read_text())
    for side in ("left", "right"):
        K = np.array(c[side]["K"])
        # The simulated imagers: pinhole, f = 320 px, principal point at the image centre.
        assert np.allclose(K[[0, 1], [0, 1]], 320.0, atol=0.3)
        assert np.allclose(K[:2, 2], [319.5, 179.5], atol=0.5)
        assert np.abs(c[side]["dist"]).max() < 5e-3
    assert c["baseline_m"] == pytest.approx(0.050, abs=1e-4)
    assert np.allclose(c["T_right_left_m"], [-0.05, 0.0, 0.0], atol=2e-4)
    assert c["image_size_px"] == [640, 360]


def test_calibration_yaml_is_what_opencv_reads(run_dir):
    c = json.loads((run_dir / "calibrate" / "calibration.json").read_text())
    fs = cv2.FileStorage(str(run_dir / "calibrate" / "calibration.yml"), cv2.FILE_STORAGE_READ)
    try:
        assert np.allclose(fs.getNode("K_left").mat(), c["left"]["K"])
        assert np.allclose(fs.getNode("T").mat().ravel(), c["T_right_left_m"])
        assert np.allclose(fs.getNode("T_flange_camera").mat(), c["T_flange_camera"])
        assert int(fs.getNode("image_width").real()) == 640
    finally:
        fs.release()


def test_scan_artefacts(run_dir):
    d = run_dir / "scan"
    views = json.loads((d / "views.json").read_text())
    assert manifest(run_dir, "scan")["metrics"]["n_views"] == len(views["views"]) == 4
    for v in views["views"]:
        for side in ("left", "right"):
            img = cv2.imread(str(d / v[side]), cv2.IMREAD_UNCHANGED)
            assert img.shape == (360, 640) and img.dtype == np.uint8
        T = np.array(v["T_base_flange"])
        assert np.allclose(np.array(v["T_base_camera"]), T @ np.array(views["T_flange_camera"]))
        # The robot got where the plan sent it (the camera, to within a millimetre).
        assert np.linalg.norm(np.array(v["T_base_camera"])[:3, 3]
                              - np.array(v["T_base_camera_planned"])[:3, 3]) < 1e-3
    assert views["A_p_star"] == views["views"][0]["T_base_flange"]
    times = [v["capture_time_ns"] for v in views["views"]]
    assert times == sorted(times) and len(set(times)) == 4
    plan = json.loads((d / "plan.json").read_text())
    assert min(plan["contiguous_overlap"]) >= 0.5
    m = manifest(run_dir, "scan")["metrics"]
    assert m["hole_views_min"] >= 2


def test_no_recorded_command_breaks_the_limits(run_dir):
    checker = JointLimitChecker()
    n_motions = n_cmds = 0
    last = None
    for msg in iter_messages(run_dir / "recording.mcap", ["/robot/control", "/robot/event"]):
        if msg.topic == "/robot/event":
            e = msg.json()
            if e["event"] == "motion_start":
                n_motions += 1
                checker.reset(np.zeros(7) if last is None else last.dq)
            continue
        for _state, cmd in msg.control_block():
            try:
                checker.check(cmd.dq)
            except ControlException as exc:  # pragma: no cover - the failure message is the point
                pytest.fail(f"recorded command {n_cmds} breaks the limits: {exc}")
            last = cmd
            n_cmds += 1
    assert n_motions >= 2 * (12 + 4) and n_cmds > 1000
    assert last is not None and last.motion_finished and not np.any(last.dq)


def test_second_invocation_skips_both_stages(run_dir):
    before = {s: manifest(run_dir, s) for s in ("calibrate", "scan")}
    r = peghole(*scan_args(run_dir))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "calibrate    up to date" in r.stderr and "scan         up to date" in r.stderr
    assert {s: manifest(run_dir, s) for s in ("calibrate", "scan")} == before


def test_recording_replays_bit_exactly(run_dir, tmp_path):
    rec = run_dir / "history"
    recs = sorted(rec.glob("recording-*.mcap")) if rec.exists() else []
    first = recs[0] if recs else run_dir / "recording.mcap"
    r = peghole("replay", str(first), "--run-dir", str(tmp_path / "replayed"))
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    for stage in ("calibrate", "scan"):
        a = manifest(run_dir, stage)["outputs"]
        b = json.loads((tmp_path / "replayed" / stage / "manifest.json").read_text())["outputs"]
        assert a == b


def test_undetectable_target_is_a_clear_error(tmp_path):
    """The operator 'forgot' the target: nothing to detect → CalibrationError, no calibration."""
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.config import load_config
    from peghole_cli.pipeline.session import Invocation, execute
    from peghole_cli.vision.calibration import CalibrationError

    class NoTarget(MujocoBackend):
        def place_calibration_target(self, present: bool) -> None:
            pass

    cfg = load_config(None, ["backend.kind=mujoco", *REDUCED, "calibrate.n_views=4",
                             "calibrate.min_views=3"])
    inv = Invocation("scan", ("calibrate", "scan"), cfg, None, tmp_path)
    with pytest.raises(CalibrationError, match=r"only 0 of 4 views .*calibrate.min_views=3"):
        execute(inv, backend_factory=NoTarget)
    assert not (tmp_path / "calibrate" / "manifest.json").exists()


def test_nominal_mount_is_not_what_the_scan_uses(run_dir):
    """The scan plans with the calibrated mount, read from calibrate/calibration.json."""
    c = json.loads((run_dir / "calibrate" / "calibration.json").read_text())
    plan = json.loads((run_dir / "scan" / "plan.json").read_text())
    assert plan["T_flange_camera"] == c["T_flange_camera"]
    assert not np.array_equal(np.array(plan["T_flange_camera"]),
                              nominal_T_flange_camera(Config().camera))
