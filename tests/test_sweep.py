"""`peghole sweep`: validation before anything runs, reproducible draws, the Wilson interval,
failure categories, and real sweeps of the MuJoCo pipeline (calibrate + scan on a small camera)
on the local executor (killed and resumed) and on a local Ray started inside the test, which
must give bit-identical per-trial results."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from peghole_cli.cli import main
from peghole_cli.config import load_config
from peghole_cli.sweep.dist import VaryError, parse_dist, parse_vary
from peghole_cli.sweep.report import wilson
from peghole_cli.sweep.trial import categorize

ROOT = Path(__file__).resolve().parents[1]

# A cell cheap enough for a test: 320 x 180 images, 4 calibration views, brisk motions.
TINY = """\
backend: {kind: mujoco}
camera: {width_px: 320, height_px: 180, fx_px: 160, fy_px: 160, noise_sigma_gl: 0.0}
scene:
  target: {square_m: 0.02}
  workpiece: {texture_px: 1024}
calibrate: {n_views: 4, min_views: 4, speed_scale: 1.0, settle_s: 0.02}
scan: {speed_scale: 1.0, settle_s: 0.05, image_margin_px: 5.0}
"""


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    p = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    p.write_text(TINY)
    return p


# --------------------------------------------------------------------------- before any trial


@pytest.mark.parametrize("vary, words", [
    ("scene.seedx=1", ["scene.seedx", "unknown config key"]),
    ("nosuch.key=choice(1,2)", ["nosuch.key", "unknown config key"]),
    ("insert.dead_zone_force_N=gauss(1,2)", ["insert.dead_zone_force_N", "unknown distribution"]),
    ("insert.dead_zone_force_N=uniform(3,1)", ["insert.dead_zone_force_N", "lo < hi"]),
    ("insert.dead_zone_force_N=normal(0,-1)", ["sigma > 0"]),
    ("insert.dead_zone_force_N=normal(0,5)",
     ["insert.dead_zone_force_N", "greater than or equal to 0"]),
    ("calibrate.n_views=uniform(5,9)", ["calibrate.n_views", "integer"]),
    ("detect.nms_iou=choice(0.4,abc)", ["detect.nms_iou", "'abc'"]),
    ("insert.dead_zone_force_N", ["expected KEY=DIST"]),
])
def test_bad_vary_is_exit_2_naming_it_and_writes_nothing(tmp_path, tiny, capsys, vary, words):
    out = tmp_path / "sw"
    rc = main(["sweep", "-c", str(tiny), "--trials", "6", "--vary", vary, "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2
    assert len(err.strip().splitlines()) == 1, err
    for w in words:
        assert w in err
    assert not out.exists()


def test_other_bad_options_are_exit_2(tmp_path, tiny, capsys):
    out = tmp_path / "sw"
    assert main(["sweep", "-c", str(tiny), "--trials", "0", "--out", str(out)]) == 2
    assert main(["sweep", "-c", str(tiny), "--trials", "2", "--address", "auto", "--out",
                 str(out)]) == 2
    assert main(["sweep", "-c", str(tiny), "--trials", "2"]) == 2  # no --out
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "mine.txt").write_text("x")
    assert main(["sweep", "-c", str(tiny), "--trials", "2", "--out", str(junk)]) == 2
    assert "not a sweep folder" in capsys.readouterr().err
    assert sorted(p.name for p in junk.iterdir()) == ["mine.txt"]


def test_sweep_file_is_read_and_checked(tmp_path, tiny, capsys):
    spec = tmp_path / "s.yaml"
    spec.write_text(f"sweep:\n  config: {tiny}\n  trials: 3\n  out: o\n"
                    "  vary: {insert.dead_zone_force_N: 'uniform(5,1)'}\n")
    assert main(["sweep", "--spec", str(spec)]) == 2
    assert "sweep.vary.insert.dead_zone_force_N" in capsys.readouterr().err
    spec.write_text("sweep:\n  trials: 3\n  bogus: 1\n")
    assert main(["sweep", "--spec", str(spec)]) == 2
    assert "sweep.bogus: unknown key" in capsys.readouterr().err


def test_draws_are_reproducible_per_key_and_seed():
    u = parse_dist("uniform(1.5, 3)", "x")
    c = parse_dist("choice(a, [1, 2], 3)", "x")
    n = parse_dist("normal(10, 0.5)", "x")
    vals = [u.draw("insert.dead_zone_force_N", s) for s in range(200)]
    assert vals == [u.draw("insert.dead_zone_force_N", s) for s in range(200)]
    assert all(1.5 <= v < 3 for v in vals) and len(set(vals)) == 200
    assert vals != [u.draw("insert.dead_zone_moment_Nm", s) for s in range(200)]
    assert {json.dumps(c.draw("k", s)) for s in range(100)} == {'"a"', "[1, 2]", "3"}
    xs = [n.draw("k", s) for s in range(400)]
    assert abs(sum(xs) / 400 - 10) < 0.1
    key, fixed = parse_vary("scene.peg.diameter_m=0.0121")
    assert key == "scene.peg.diameter_m" and fixed.draw(key, 3) == 0.0121
    with pytest.raises(VaryError):
        parse_dist("choice()", "x")


def test_wilson_interval():
    lo, hi = wilson(20, 20)
    assert hi == 1.0 and abs(lo - 0.8389) < 1e-4  # the textbook 20/20 case
    lo, hi = wilson(50, 100)
    assert abs(lo - 0.4038) < 1e-4 and abs(hi - 0.5962) < 1e-4
    assert wilson(0, 0) == (0.0, 1.0)


def test_failure_categories_from_the_stage_and_the_insert_metrics():
    cfg = load_config(None)
    all_ = ["calibrate", "scan", "detect", "reconstruct", "localize", "approach", "insert"]
    loc = {"target_hole": 0, "hole_lateral_error_mm": [0.02]}
    ok_app = {"converged": True}

    def cat(ins, **kw):
        stages = {"localize": kw.get("loc", loc), "approach": kw.get("app", ok_app), "insert": ins}
        return categorize(stages, all_, None, None, cfg)

    assert cat({"success": True}) == ""
    timeout = "timeout: the insertion took more than 120 s"
    assert cat({"success": False, "reflex": timeout}) == "insertion:timeout"
    force = "force reflex: |f_hat| = 41 N > 40 N"
    assert cat({"success": False, "reflex": force}) == "insertion:reflex"
    assert cat({"success": False, "reflex": "", "insertion_depth_mm_estimated": 29.8,
                "insertion_depth_mm": 28.0}) == "insertion:false_seat"
    jam = {"success": False, "reflex": "", "insertion_depth_mm_estimated": 12.0}
    assert cat(jam) == "insertion:jam"
    refused = {"success": False, "reflex": "", "refused": "lateral uncertainty 0.031 mm exceeds"
               " 0.025 mm (0.5 of the 0.050 mm radial clearance)"}
    assert cat(refused) == "localization:refused"
    # target_hole: all — the first hole not seated decides, not the first hole's scalars
    first_ok = {"success": True, "insertion_depth_mm": 29.9, "insertion_depth_mm_estimated": 30.0,
                "lateral_error_mm": 0.01}
    short = {"success": False, "insertion_depth_mm": 29.47, "insertion_depth_mm_estimated": 29.9,
             "lateral_error_mm": 0.01, "reason": "not seated: depth 29.47 mm < 29.50 mm"}
    many = {"success": False, "reflex": "", "insertion_depth_mm_estimated": 30.0}
    assert cat({**many, "per_hole": [first_ok, short]}) == "insertion:false_seat"
    stuck = {**short, "insertion_depth_mm_estimated": 12.0}
    assert cat({**many, "per_hole": [first_ok, stuck]}) == "insertion:jam"
    refused_2 = {"success": False, "refused": refused["refused"], "reason": refused["refused"]}
    assert cat({**many, "per_hole": [first_ok, refused_2]}) == "localization:refused"
    off = {**stuck, "lateral_error_mm": 0.3}
    assert cat({**many, "per_hole": [first_ok, off]}) == "localization"
    skipped = {"success": False, "skipped": "not attempted: the withdrawal from hole 1 stopped",
               "reason": "not attempted: the withdrawal from hole 1 stopped"}
    assert cat({**many, "per_hole": [first_ok, skipped]}) == "insertion:reflex"
    assert cat({"success": False, "reflex": ""},
               loc={"target_hole": 0, "hole_lateral_error_mm": [0.4]}) == "localization"
    assert cat({"success": False, "reflex": ""}, app={"converged": False}) == "approach"
    from peghole_cli.errors import UserError
    assert categorize({}, all_, "detect", UserError("no holes"), cfg) == "detection"
    assert categorize({}, all_, "reconstruct", ValueError("bug"), cfg) == "crash"


# --------------------------------------------------------------------------- real sweeps

# Four trials of calibrate + scan, four placements (seeds 0-3) of one cell, with a varied settle
# time: the trials share one calibration (one calibrate key), the scans differ per trial.
ARGS = ["--trials", "4", "--until", "scan",
        "--vary", "scan.settle_s=uniform(0.03,0.06)"]


def _env():
    return {**os.environ, "MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl"}


def _rows(out: Path) -> list[dict]:
    rows = [json.loads(p.read_text()) for p in sorted(out.glob("trial-*/sweep_result.json"))]
    return [{k: r[k] for k in ("trial", "seed", "values", "success", "category",
                               "output_digests")} for r in rows]


@pytest.fixture(scope="module")
def local_sweep(tiny, tmp_path_factory):
    """The local executor, killed (SIGKILL to the whole process group: driver and workers)
    after its first finished trial, then resumed."""
    out = tmp_path_factory.mktemp("local") / "sw"
    cmd = [sys.executable, "-m", "peghole_cli.cli", "sweep", "-c", str(tiny), *ARGS,
           "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(cmd, cwd=ROOT, env=_env(), start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.monotonic() + 600
    while time.monotonic() < deadline and proc.poll() is None:
        if list(out.glob("trial-*/sweep_result.json")):
            break
        time.sleep(0.5)
    killed = proc.poll() is None
    if killed:
        os.killpg(proc.pid, signal.SIGKILL)
    log = proc.communicate(timeout=60)[0]
    finished = {p.parent.name: p.read_text() for p in out.glob("trial-*/sweep_result.json")}
    assert finished, log
    resumed = subprocess.run([*cmd[:-4], "--workers", "2", "--out", str(out)], cwd=ROOT,
                             env=_env(), capture_output=True, text=True, timeout=900)
    return out, killed, finished, resumed


def test_local_sweep_is_killed_and_resumed(local_sweep):
    out, killed, finished, resumed = local_sweep
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert f"resuming: {len(finished)} of 4 trials already finished, skipped" in resumed.stderr
    for name, text in finished.items():  # finished trials were not run again
        assert (out / name / "sweep_result.json").read_text() == text
    rows = _rows(out)
    assert [r["trial"] for r in rows] == [0, 1, 2, 3] and all(r["success"] for r in rows)
    # One calibration for the four trials, verified and skipped by each trial's runner.
    shared = list((out / "_shared").glob("calibrate-*/calibrate/manifest.json"))
    assert len(shared) == 1
    key = json.loads(shared[0].read_text())["key"]
    for i in range(4):
        tm = json.loads((out / f"trial-{i:04d}" / "calibrate" / "manifest.json").read_text())
        assert tm["key"] == key
        assert (out / f"trial-{i:04d}" / "scan" / "manifest.json").is_file()
    assert len({r["output_digests"]["calibrate"] for r in rows}) == 1
    settle = [r["values"]["scan.settle_s"] for r in rows]
    assert len(set(settle)) == 4 and all(0.03 <= s < 0.06 for s in settle)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["n_trials"] == 4 and summary["n_success"] == 4
    assert summary["success_rate"] == 1.0
    assert summary["success_rate_ci95"] == pytest.approx([wilson(4, 4)[0], 1.0])
    csv = (out / "trials.csv").read_text().splitlines()
    assert len(csv) == 5 and "scan.settle_s" in csv[0] and "wall_scan_s" in csv[0]
    assert "peghole viz" in resumed.stdout and "95 % CI (Wilson)" in resumed.stdout
    assert (out / "plots" / "vs_scan.settle_s.png").stat().st_size > 1000


def test_ray_sweep_gives_the_same_per_trial_results(local_sweep, tiny, tmp_path, capsys):
    pytest.importorskip("ray")
    local_out = local_sweep[0]
    out = tmp_path / "ray"
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    rc = main(["sweep", "-c", str(tiny), *ARGS, "--executor", "ray", "--workers", "2",
               "--out", str(out)])
    captured = capsys.readouterr()
    assert rc == 0, captured.err[-3000:]
    import ray

    assert not ray.is_initialized()  # the sweep shut down the Ray it started
    ray_rows = _rows(out)
    assert len(ray_rows) == 4
    assert ray_rows == _rows(local_out)
    pids = {json.loads(p.read_text())["pid"] for p in out.glob("trial-*/sweep_result.json")}
    assert os.getpid() not in pids  # the trials ran in Ray's workers


def test_ray_sweep_joins_a_running_cluster_and_leaves_it_running(local_sweep, tiny, tmp_path,
                                                                 capsys):
    """`--address` joins a cluster started beforehand (`ray start --head` on 127.0.0.1, what a
    cluster's head node runs); the trials run in that cluster's workers with the same results as
    the local executor, and the sweep leaves the cluster up for the next job."""
    pytest.importorskip("ray")
    import socket
    import subprocess
    import sys

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ray_cli = Path(sys.executable).with_name("ray")
    env = {**_env(), "RAY_USAGE_STATS_ENABLED": "0"}
    head = subprocess.run([str(ray_cli), "start", "--head", f"--port={port}",
                           "--node-ip-address=127.0.0.1", "--num-cpus=2",
                           "--include-dashboard=false", "--disable-usage-stats"],
                          env=env, capture_output=True, text=True, timeout=120)
    assert head.returncode == 0, head.stderr[-2000:]
    try:
        out = tmp_path / "cluster"
        rc = main(["sweep", "-c", str(tiny), *ARGS, "--executor", "ray",
                   "--address", f"127.0.0.1:{port}", "--out", str(out)])
        captured = capsys.readouterr()
        assert rc == 0, captured.err[-3000:]
        assert _rows(out) == _rows(local_sweep[0])
        summary = json.loads((out / "summary.json").read_text())
        assert summary["executor"] == "ray"
        status = subprocess.run([str(ray_cli), "status", "--address", f"127.0.0.1:{port}"],
                                env=env, capture_output=True, text=True, timeout=60)
        assert status.returncode == 0, status.stderr[-2000:]  # the cluster is still up
        import ray
        import ray._private.state as ray_state  # the GCS job table (ray is pinned)

        assert not ray.is_initialized()  # the sweep left the cluster when it ended
        ray.init(address=f"127.0.0.1:{port}", logging_level="ERROR")
        try:
            drivers = {(j["DriverPid"], j["IsDead"]) for j in ray_state.jobs()}
        finally:
            ray.shutdown()
        assert (os.getpid(), True) in drivers  # this process's sweep was a job of the cluster
    finally:
        subprocess.run([str(ray_cli), "stop", "--force"], env=env, capture_output=True,
                       timeout=120)
