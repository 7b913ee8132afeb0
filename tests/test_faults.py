"""The fault layer (`peghole_cli.faults`) on the MuJoCo backend, and how capture recovers.

Each fault is injected through `FaultyBackend` around a real MuJoCo backend; the assertions are
on the outcome: recovered (a fresh, clear frame; the motion ends), or stopped with the one
typed error and its message.
"""

from __future__ import annotations

from typing import Any, cast

import numpy as np
import pytest

from peghole_cli import faults
from peghole_cli.config import Config, load_config
from peghole_cli.errors import ConfigError, TaskFailed
from peghole_cli.interfaces import ControlException, JointVelocities, RobotMode
from peghole_cli.planning.capture import capture_at, capture_fresh, covered_view

pytest.importorskip("mujoco")

from backends.mujoco.backend import MujocoBackend  # noqa: E402
from tests.backend_contract import contract_config, run_for  # noqa: E402


def faulty(scene_seed: int = 0, **faults_section) -> faults.FaultyBackend:
    cfg = contract_config(scene_seed, faults=faults_section)
    b = faults.wrap(MujocoBackend(cfg), cfg)
    assert isinstance(b, faults.FaultyBackend)
    return b


def inner_mode(b: faults.FaultyBackend) -> RobotMode:
    """The simulated robot's own mode (braked in reflex mode after an abort)."""
    return cast(Any, b.robot)._inner.mode


def next_view(b, warn):
    """What the pipeline does at a view: time passes (a move, a settle), then a capture."""
    run_for(b.robot, 3)
    return capture_fresh(b.camera, warn)


@pytest.fixture
def warnings() -> list[str]:
    return []


def test_no_faults_means_no_wrapper_and_bad_numbers_are_refused():
    cfg = contract_config(0)
    assert not cfg.faults.active
    b = MujocoBackend(cfg)
    try:
        assert faults.wrap(b, cfg) is b
    finally:
        b.close()
    with pytest.raises(ConfigError, match="drop_probability"):
        load_config(None, ["faults.camera.drop_probability=1.5"])
    with pytest.raises(ConfigError, match="max_missed_in_row"):
        load_config(None, ["faults.robot.max_missed_in_row=0"])
    assert load_config(None, ["faults.robot.tau_noise_Nm=0.5"]).faults.active


def test_the_same_seed_gives_the_same_faults_and_another_seed_others():
    def trace(fault_seed: int) -> tuple[list, list]:
        b = faulty(0, seed=fault_seed, camera={"drop_probability": 0.5},
                   robot={"late_probability": 0.3})
        try:
            seen, _ = run_for(b.robot, 60)
            drops = []
            for _ in range(12):
                try:
                    b.camera.capture()
                    drops.append(False)
                except Exception:  # noqa: BLE001 - the injected timeout
                    drops.append(True)
            return [p for _, p in seen], drops
        finally:
            b.close()

    a, again, other = trace(1), trace(1), trace(2)
    assert a == again
    assert a != other
    assert 0 < sum(a[1]) < 12 and max(a[0]) >= 0.002


def test_a_dropped_frame_is_captured_again(warnings):
    b = faulty(camera={"drop_probability": 0.5})
    try:
        frames = [next_view(b, warnings.append) for _ in range(4)]
    finally:
        b.close()
    assert all(f.left.shape == f.right.shape for f in frames)
    assert any("didn't arrive" in w for w in warnings), warnings
    assert b.camera.captures > 4  # the retries really asked the camera again


def test_a_stale_frame_is_told_by_its_time_stamp_and_captured_again(warnings):
    b = faulty(camera={"stale_probability": 0.4})
    try:
        times = [next_view(b, warnings.append).time_ns for _ in range(5)]
    finally:
        b.close()
    assert times == sorted(set(times))  # every accepted frame is newer than the last
    assert any("stale" in w for w in warnings), warnings


def test_a_camera_that_keeps_repeating_itself_stops_with_one_message(warnings):
    b = faulty(camera={"stale_probability": 1.0})
    try:
        capture_fresh(b.camera, warnings.append)
        run_for(b.robot, 3)
        with pytest.raises(TaskFailed, match="no usable stereo pair in 6 captures: a stale"):
            capture_fresh(b.camera, warnings.append)
    finally:
        b.close()


def test_one_covered_view_is_captured_again_and_a_covered_camera_stops(warnings):
    b = faulty(camera={"occlude_probability": 0.5, "occlude_fraction": 0.4,
                       "occlude_grey_level": 255})
    try:
        frames = [next_view(b, warnings.append) for _ in range(4)]
        assert all(covered_view(f) == "" for f in frames)
        assert any("view is covered" in w for w in warnings), warnings
    finally:
        b.close()
    b = faulty(camera={"occlude_probability": 1.0})
    try:
        with pytest.raises(TaskFailed, match=r"view is covered \(\d+% of it at grey level 0"):
            capture_fresh(b.camera, warnings.append)
    finally:
        b.close()


def test_a_disconnected_camera_stops_at_once_with_one_message(warnings):
    b = faulty(camera={"disconnect_after_captures": 1})
    try:
        capture_fresh(b.camera, warnings.append)
        with pytest.raises(TaskFailed, match="the camera is disconnected"):
            capture_fresh(b.camera, warnings.append)
        assert b.camera.captures == 2  # no retry of a camera that is gone
    finally:
        b.close()


def test_torque_bias_and_noise_reach_every_state():
    bias = np.array([0.0, 2.0, 0.0, -1.5, 0.0, 0.0, 0.5])
    b = faulty(robot={"tau_bias_Nm": bias.tolist(), "tau_noise_Nm": 0.2})
    try:
        inner = b.robot._inner
        errors = []
        for _ in range(200):
            errors.append(b.robot.read_once().tau_J - inner.read_once().tau_J)
        seen, final = run_for(b.robot, 5)
    finally:
        b.close()
    e = np.array(errors)
    np.testing.assert_allclose(e.mean(axis=0), bias, atol=0.06)
    np.testing.assert_allclose(e.std(axis=0), 0.2, rtol=0.2)
    assert not np.allclose(seen[1][0].tau_J, seen[2][0].tau_J)


def test_late_callbacks_see_the_longer_period_and_time_still_adds_up():
    b = faulty(robot={"late_probability": 0.3})
    try:
        t0 = b.robot.read_once().time_ns
        seen, final = run_for(b.robot, 200)
    finally:
        b.close()
    periods = [p for _, p in seen]
    assert max(periods) >= 0.002  # a missed period shows as a longer one, as libfranka
    assert b.robot.missed > 20
    # the controller's clock (the sum of its periods) is the robot's
    elapsed_s = (seen[-1][0].time_ns - t0) * 1e-9
    assert sum(periods) == pytest.approx(elapsed_s, abs=1e-9)
    assert final.time_ns - t0 == pytest.approx((len(seen) + b.robot.missed) * 1e6)


@pytest.mark.parametrize("kind", ["late", "lost"])
def test_missing_commands_in_a_row_abort_with_communication_constraints_violation(kind):
    b = faulty(robot={f"{kind}_probability": 1.0, "max_missed_in_row": 20})
    try:
        with pytest.raises(ControlException) as exc:
            run_for(b.robot, 500)
        assert exc.value.reason == "communication_constraints_violation"
        assert "20 periods in a row" in exc.value.message
        assert inner_mode(b) == RobotMode.REFLEX
        b.robot.automatic_error_recovery()
        assert inner_mode(b) == RobotMode.IDLE
    finally:
        b.close()


def test_a_reflex_at_the_chosen_time_of_the_chosen_motion():
    b = faulty(robot={"reflex_motion": 2, "reflex_at_s": 0.05})
    try:
        run_for(b.robot, 100)  # motion 1 is untouched
        with pytest.raises(ControlException) as exc:
            run_for(b.robot, 100)
        assert exc.value.reason == "cartesian_reflex"
        assert "0.050 s into motion 2" in exc.value.message
        assert len(exc.value.log) > 40  # the last states, as libfranka's log
        assert inner_mode(b) == RobotMode.REFLEX
    finally:
        b.close()


def test_capture_at_recovers_a_reflex_on_the_way_to_a_view(warnings):
    b = faulty(robot={"reflex_motion": 1, "reflex_at_s": 0.1})
    try:
        q0 = b.robot.read_once().q
        q = q0 + np.array([0.1, -0.05, 0.0, 0.05, 0.0, 0.05, 0.0])
        state, frame = capture_at(b.robot, b.camera, q, speed_scale=0.5, settle_s=0.05,
                                  warn=warnings.append)
    finally:
        b.close()
    assert any("cartesian_reflex" in w for w in warnings), warnings
    np.testing.assert_allclose(state.q, q, atol=2e-3)
    assert frame.time_ns >= state.time_ns


def _look_at_hole(b, cfg: Config, hole: int) -> None:
    from peghole_cli.control.model import PandaModel
    from peghole_cli.control.motion import move_joints
    from peghole_cli.geometry import frame_from_axis
    from peghole_cli.planning.views import solve_views

    gt = b.ground_truth()
    T_h = gt.holes[hole].T_base_hole
    T_cam = frame_from_axis(T_h[:3, 3] + 0.3 * T_h[:3, 2], -T_h[:3, 2])
    sol = solve_views(PandaModel.from_config(cfg), [T_cam], gt.T_flange_camera,
                      np.asarray(cfg.robot.q_home_rad))
    assert sol.q, "the view over the hole is not reachable"
    move_joints(b.robot, sol.q[0], speed_scale=0.5)


@pytest.mark.slow
def test_a_hidden_hole_is_no_longer_found_and_the_others_still_are():
    from peghole_cli.vision.detector import HoleDetector

    cfg = Config.model_validate({"scene": {"seed": 0}, "faults": {"camera": {"hidden_holes": [0]}}})
    b = faults.wrap(MujocoBackend(cfg), cfg)
    det = HoleDetector(cfg.detect.model, score_threshold=cfg.detect.score_threshold,
                       nms_iou=cfg.detect.nms_iou, threads=1, centre=cfg.detect.centre)
    try:
        _look_at_hole(b, cfg, 0)
        hidden = b.camera.capture()
        seen = cast(Any, b.camera)._inner.capture()
    finally:
        b.close()
    n_seen, n_hidden = len(det.detect(seen.left)), len(det.detect(hidden.left))
    assert n_seen >= 2, n_seen  # the hole under the camera and a neighbour
    assert n_hidden == n_seen - 1, (n_seen, n_hidden)
    # two renders differ by the sensor noise (sigma 2 grey levels); the fill by the texture
    changed = np.abs(hidden.left.astype(int) - seen.left.astype(int)) > 30
    h, w = changed.shape
    assert changed[h // 2 - 15: h // 2 + 15, w // 2 - 15: w // 2 + 15].mean() > 0.2
    assert changed.mean() < 0.05  # only the hole's disc


def test_hidden_holes_need_ground_truth_and_existing_holes():
    cfg = contract_config(0, faults={"camera": {"hidden_holes": [7]}})
    b = MujocoBackend(cfg)
    try:
        with pytest.raises(ConfigError, match="hidden_holes"):
            faults.wrap(b, cfg)
    finally:
        b.close()


def test_a_callback_that_is_never_called_late_on_the_first_period():
    """libfranka answers the first period (period_s 0) always: the motion starts."""
    b = faulty(robot={"late_probability": 0.99, "max_missed_in_row": 1000})
    calls = []
    try:
        def cb(state, period_s):
            calls.append(period_s)
            return JointVelocities(np.zeros(7), motion_finished=len(calls) >= 3)

        b.robot.control_joint_velocities(cb)
    finally:
        b.close()
    assert calls[0] == 0.0 and len(calls) == 3


@pytest.mark.slow
def test_a_camera_unplugged_during_calibration_stops_the_run_with_one_line(tmp_path):
    """Through the command line: exit 1, one ``failed:`` line, the resume command, no traceback,
    and a run folder that resumes (the config and the recording are there, no half stage)."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    from peghole_cli.recording.mcap_io import iter_messages

    run_dir = tmp_path / "run"
    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    r = subprocess.run([sys.executable, "-m", "peghole_cli.cli", "scan", "--run-dir", str(run_dir),
                        "--set", "faults.camera.disconnect_after_captures=2"],
                       capture_output=True, text=True, timeout=900, env=env,
                       cwd=Path(__file__).resolve().parents[1], stdin=subprocess.DEVNULL)
    assert r.returncode == 1, r.stderr[-3000:]
    assert "Traceback" not in r.stderr
    failed = [line for line in r.stderr.splitlines() if line.startswith("failed:")]
    assert len(failed) == 1 and "the camera is disconnected" in failed[0], r.stderr[-2000:]
    assert "resume with: peghole scan" in r.stderr
    assert (run_dir / "config.yaml").is_file()
    assert not (run_dir / "calibrate" / "manifest.json").exists()
    assert not list(run_dir.glob(".tmp-*"))
    frames = list(iter_messages(run_dir / "recording.mcap", ["/camera/left/image"]))
    assert len(frames) == 2  # what crossed the boundary before the camera went


def test_the_same_layer_on_pybullet(warnings):
    """The layer is the backend contract's: on pybullet too, a reflex, a torque bias and a
    dropped frame behave as on MuJoCo."""
    pytest.importorskip("pybullet")
    from backends.pybullet.backend import PybulletBackend

    cfg = contract_config(0, kind="pybullet",
                          faults={"camera": {"drop_probability": 0.5},
                                  "robot": {"reflex_motion": 2, "reflex_at_s": 0.001,
                                            "tau_bias_Nm": [1.0, 0, 0, 0, 0, 0, 0]}})
    inner = PybulletBackend(cfg)
    b = faults.wrap(inner, cfg)
    try:
        d_tau = b.robot.read_once().tau_J - inner.robot.read_once().tau_J
        np.testing.assert_allclose(d_tau, [1.0, 0, 0, 0, 0, 0, 0], atol=1e-9)
        frames = [next_view(b, warnings.append) for _ in range(2)]  # motions 1 and 2 ...
    except ControlException as exc:
        assert exc.reason == "cartesian_reflex"  # ... motion 2 is the reflex
        b.robot.automatic_error_recovery()
        frames = [next_view(b, warnings.append) for _ in range(3)]
    else:
        pytest.fail("no reflex in motion 2")
    finally:
        b.close()
    assert len(frames) == 3 and any("didn't arrive" in w for w in warnings), warnings


def _peghole(*args: str) -> Any:
    import os
    import subprocess
    import sys
    from pathlib import Path

    env = {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], capture_output=True,
                          text=True, timeout=900, env=env, cwd=Path(__file__).resolve().parents[1],
                          stdin=subprocess.DEVNULL)


@pytest.mark.slow
def test_a_hidden_hole_the_pipeline_goes_on_without_or_stops_at_if_it_was_the_target(tmp_path):
    """Through the command line on the small recording config (8 calibration views)."""
    import json

    run = ["reconstruct", "-c", "configs/recording-small.yaml", "--run-dir", str(tmp_path),
           "--set", "faults.camera.hidden_holes=[1]"]
    # with camera faults on the way, recovered by re-capturing (seed 1: a few of each)
    flaky = ["--set", "faults.seed=1", "--set", "faults.camera.drop_probability=0.2",
             "--set", "faults.camera.stale_probability=0.1",
             "--set", "faults.camera.occlude_probability=0.1"]
    r = _peghole(*run, *flaky)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "didn't arrive" in r.stderr and "stale frame" in r.stderr and "covered" in r.stderr
    holes = json.loads((tmp_path / "localize" / "holes.json").read_text())
    assert [h["id"] for h in holes["holes"]] == [0, 2, 3]
    # the recording of the faulty run replays bit-exactly (what the pipeline saw is recorded)
    r = _peghole("replay", str(tmp_path / "recording.mcap"), "--run-dir", str(tmp_path / "re"))
    assert r.returncode == 0 and "bit-identical" in r.stdout + r.stderr, r.stderr[-3000:]
    r = _peghole(*run, *flaky, "--set", "localize.target_hole=1")  # only localize reruns
    assert "Traceback" not in r.stderr
    errors = [line for line in r.stderr.splitlines() if line.startswith("error:")]
    assert r.returncode == 2 and len(errors) == 1, r.stderr[-3000:]
    assert "hole 1 was not localized (holes found: [0, 2, 3]" in errors[0]
    assert "resume with: peghole reconstruct" in r.stderr
