"""A failed task stays failed, a forged manifest is not trusted, peghole deletes only what it
made, SIGTERM stops cleanly, the viewer answers only local Host names, MuJoCo leaves no log in
the working directory."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from peghole_cli.config import load_config
from peghole_cli.errors import BackendUnavailable, UserError
from peghole_cli.pipeline import preflight
from peghole_cli.pipeline.graph import STAGES, StageSpec
from peghole_cli.pipeline.runner import (
    MANIFEST,
    Runner,
    digest,
    hash_outputs,
    manifest_digest,
    read_manifest,
)
from peghole_cli.stages.context import Progress
from tests.fake_stages import first, second

REPO = Path(__file__).resolve().parents[1]
FAKE = (
    StageSpec("detect", (), ("detect",), False, module="tests.fake_stages.first"),
    StageSpec("reconstruct", ("detect",), ("reconstruct",), False,
              module="tests.fake_stages.second"),
)
BOTH = ("detect", "reconstruct")


def peghole(*args: str, cwd: Path = REPO, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], cwd=cwd,
                          capture_output=True, text=True, timeout=timeout)


def fake_runner(run_dir: Path, *overrides: str) -> Runner:
    return Runner(load_config(None, list(overrides)), run_dir, stages=FAKE,
                  progress=Progress(quiet=True))


# ---------------------------------------------------------------------------- task state


def test_a_failed_task_is_reported_failed_when_its_stages_are_skipped(tmp_path):
    run = tmp_path / "run"
    r1 = fake_runner(run, "detect.score_threshold=0.95").run(BOTH)
    assert r1.task_failed and r1.failure == "reconstruct: success is false"
    first.RUNS.clear(), second.RUNS.clear()
    r2 = fake_runner(run, "detect.score_threshold=0.95").run(BOTH)
    assert [o.action for o in r2.outcomes] == ["skipped", "skipped"]
    assert r2.task_failed and r2.failure == r1.failure
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stages"]["reconstruct"]["success"] is False


def test_a_forged_manifest_reruns_its_stage(tmp_path):
    run = tmp_path / "run"
    fake_runner(run).run(BOTH)
    m = read_manifest(run / "reconstruct")
    m["metrics"]["double"] = 1234.0  # as someone editing manifest.json by hand
    (run / "reconstruct" / MANIFEST).write_text(json.dumps(m))
    second.RUNS.clear()
    r = fake_runner(run).run(BOTH)
    assert [o.action for o in r.outcomes] == ["skipped", "ran"]
    assert second.RUNS == ["second"]
    summary = json.loads((run / "summary.json").read_text())
    assert summary["stages"]["reconstruct"]["double"] == pytest.approx(1.0)


def test_a_manifest_without_digest_is_not_current(tmp_path):
    run = tmp_path / "run"
    fake_runner(run).run(BOTH)
    m = read_manifest(run / "detect")
    del m["digest"]
    (run / "detect" / MANIFEST).write_text(json.dumps(m))
    assert not fake_runner(run).is_current("detect")


def _forge_complete_run(run_dir: Path, config, insert_metrics: dict) -> None:
    """A run folder whose every stage is current for ``config`` (real stage keys), with one
    small output file each, as a finished run leaves it."""
    runner = Runner(config, run_dir)

    def outputs_of(stage: str) -> dict:
        manifest = read_manifest(run_dir / stage)
        assert manifest is not None, stage
        return manifest["outputs"]

    (run_dir / preflight.MARKER).parent.mkdir(parents=True, exist_ok=True)
    (run_dir / preflight.MARKER).write_text("")
    for s in STAGES:
        d = run_dir / s.name
        d.mkdir()
        (d / "out.json").write_text(json.dumps({"stage": s.name}))
        metrics = insert_metrics if s.name == "insert" else {"n": 1}
        m = {"stage": s.name, "key": runner.key(s.name),
             "inputs": {i: runner.key(i) for i in s.inputs},
             "input_outputs": {i: digest(outputs_of(i)) for i in s.inputs},
             "outputs": hash_outputs(d), "duration_s": 0.1, "metrics": metrics}
        m["digest"] = manifest_digest(m)
        (d / MANIFEST).write_text(json.dumps(m))


def test_cli_exit_code_is_the_tasks_state_every_time(tmp_path):
    """`peghole run` over a finished, failed run: every stage is skipped and it still exits 1
    with the same reason, twice; the summary says so too."""
    run = tmp_path / "run"
    cfg = load_config(REPO / "configs" / "default.yaml")
    _forge_complete_run(run, cfg,
                        {"success": False, "reflex": "workspace: tip 10.2 mm off the axis",
                                   "insertion_depth_mm": 3.0})
    outs = []
    for _ in range(2):
        r = peghole("run", "-c", "configs/default.yaml", "--run-dir", str(run))
        assert r.returncode == 1, r.stderr[-2000:]
        assert "result: the task FAILED" in r.stdout
        assert r.stdout.count("skipped") == 7
        outs.append([ln for ln in r.stderr.splitlines() if ln.startswith("failed:")])
    assert outs[0] == outs[1] == ["failed: insert: stopped by workspace: tip 10.2 mm off the axis"]
    assert json.loads((run / "summary.json").read_text())["success"] is False


def test_a_manifest_nested_too_deep_or_too_big_is_not_current(tmp_path):
    run = tmp_path / "run"
    fake_runner(run).run(BOTH)
    (run / "detect" / MANIFEST).write_text("[" * 200_000 + "]" * 200_000)
    assert read_manifest(run / "detect") is None
    with open(run / "reconstruct" / MANIFEST, "w") as f:
        f.truncate(17 << 20)  # sparse: 17 MiB of zeros, never read
    assert read_manifest(run / "reconstruct") is None
    r = fake_runner(run).run(BOTH)
    assert [o.action for o in r.outcomes] == ["ran", "ran"]


# ---------------------------------------------------------------------------- a recording's config


@pytest.mark.parametrize("text, needle", [
    ('a: &a [1, 2, 3]\nb: [*a, *a, *a]\n', "alias"),
    ("scene: {seed: 1}\nscene: {seed: 2}\n", "duplicate key 'scene'"),
    ("scene: {seed: [1\n", "malformed YAML at line"),
    ("scene: {seed: \x00}\n", "malformed YAML"),
    ("scene: " + "[" * 100 + "]" * 100, "nested deeper than 32"),
    ("#" * 300_000, "larger than 256 KiB"),
    ("- 1\n", "top level must be a mapping"),
])
def test_a_recordings_stored_config_is_parsed_as_untrusted(text, needle):
    """`load_config_text` is what replay uses on the config stored in a recording's metadata."""
    from peghole_cli.config import load_config_text
    from peghole_cli.errors import ConfigError

    with pytest.raises(ConfigError) as exc:
        load_config_text(text, "rec.mcap (recorded config)")
    msg = str(exc.value)
    assert msg.startswith("rec.mcap (recorded config): ") and needle in msg
    assert "\n" not in msg and len(msg) < 400


def test_a_recordings_stored_config_round_trips():
    from peghole_cli.config import Config, dump_config, load_config_text, validate_config

    cfg = load_config(REPO / "configs" / "recording-small.yaml")
    assert validate_config(load_config_text(dump_config(cfg), "rec"), "rec") == cfg
    assert validate_config(load_config_text("", "rec"), "rec") == Config()


# ---------------------------------------------------------------------------- what peghole deletes


def test_only_its_own_leftovers_are_cleaned(tmp_path):
    run = tmp_path / "run"
    (run / ".tmp-detect").mkdir(parents=True)  # a killed run of ours
    (run / ".old-reconstruct").mkdir()
    (run / ".tmp-mine").mkdir()  # not a stage's name: not ours
    (run / ".old-notes.txt").write_text("keep")
    fake_runner(run).run(BOTH)
    assert not (run / ".tmp-detect").exists() and not (run / ".old-reconstruct").exists()
    assert (run / ".tmp-mine").is_dir() and (run / ".old-notes.txt").read_text() == "keep"


def test_run_folder_ownership(tmp_path):
    names = tuple(s.name for s in STAGES)
    preflight.check_run_dir(tmp_path / "new" / "deeper", names)  # can be made
    empty = tmp_path / "empty"
    empty.mkdir()
    preflight.check_run_dir(empty, names)
    preflight.claim_run_dir(empty)
    assert (empty / preflight.MARKER).is_file()
    (empty / "anything").write_text("x")
    preflight.check_run_dir(empty, names)  # marked: ours
    legacy = tmp_path / "legacy"  # a run folder of a peghole from before the marker
    (legacy / "calibrate").mkdir(parents=True)
    (legacy / "calibrate" / MANIFEST).write_text(json.dumps({"stage": "calibrate"}))
    (legacy / "config.yaml").write_text("{}")
    preflight.check_run_dir(legacy, names)
    crashed = tmp_path / "crashed"  # an older peghole killed in its first stage
    crashed.mkdir()
    (crashed / "summary.json").write_text(json.dumps({"backend": "mujoco", "stages": {},
                                                      "success": False}))
    preflight.check_run_dir(crashed, names)
    foreign = tmp_path / "foreign"
    (foreign / "calibrate").mkdir(parents=True)
    (foreign / "calibrate" / MANIFEST).write_text(json.dumps({"stage": "something else"}))
    (foreign / "summary.json").write_text(json.dumps({"total": 3}))
    with pytest.raises(Exception, match="not a peghole run folder"):
        preflight.check_run_dir(foreign, names)


def test_a_missing_driver_is_found_before_anything_runs(monkeypatch):
    cfg = load_config(None, ["backend.kind=libfranka_stub"])
    choice = cfg.backend.driver
    monkeypatch.setitem(preflight._DRIVER_MODULES, ("libfranka_stub", "driver", choice),
                        ("peghole_no_such_module_x", "panda"))
    with pytest.raises(BackendUnavailable,
                       match=r"peghole_no_such_module_x.*pip install 'peghole\[panda\]'"):
        preflight.check_backend(cfg)


# ---------------------------------------------------------------------------- SIGTERM


def test_sigterm_stops_cleanly_like_ctrl_c(tmp_path):
    run = tmp_path / "run"
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    proc = subprocess.Popen([sys.executable, "-m", "peghole_cli.cli", "run", "--run-dir", str(run),
                             "--set", "calibrate.n_views=8", "--set", "calibrate.min_views=6"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    assert proc.stderr is not None
    lines = []
    deadline = time.monotonic() + 180
    for line in proc.stderr:  # wait until the first stage is under way
        lines.append(line)
        if "calibrate" in line and "running" in line or time.monotonic() > deadline:
            break
    time.sleep(2.0)
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=120)
    err = "".join(lines) + err
    assert proc.returncode == 143, err[-3000:]
    assert "Traceback" not in err
    assert "terminated (SIGTERM)" in err and "resume with: peghole run" in err
    assert not list(run.glob(".tmp-*")), "the interrupted stage's temporary folder is removed"
    assert not (run / "calibrate" / MANIFEST).exists()
    assert not (run / "recording.mcap.partial").exists()  # finalised as on Ctrl-C


# ---------------------------------------------------------------------------- viewer, MuJoCo


def test_viewer_answers_only_local_host_names():
    pytest.importorskip("meshcat")
    from peghole_cli.viz.server import MeshcatServer

    with MeshcatServer() as server:
        url = server.web_url.rstrip("/") + "/"
        port = url.split(":")[2].split("/")[0]

        def get(host: str) -> int:
            req = urllib.request.Request(url, headers={"Host": host})
            try:
                with urllib.request.urlopen(req, timeout=10) as resp:
                    return resp.status
            except urllib.error.HTTPError as exc:
                return exc.code

        assert get(f"127.0.0.1:{port}") == 200
        assert get(f"localhost:{port}") == 200
        assert get(f"evil.example:{port}") == 403  # DNS rebinding
        assert get("evil.example") == 403


def test_mujoco_writes_no_log_into_the_working_directory(tmp_path):
    pytest.importorskip("mujoco")
    code = ("import backends.mujoco.backend, mujoco\n"
            "m = mujoco.MjModel.from_xml_string('<mujoco><worldbody><body><freejoint/>"
            "<geom size=\"1\"/></body></worldbody></mujoco>')\n"
            "d = mujoco.MjData(m); d.qpos[:] = float('nan'); mujoco.mj_step(m, d)\n"
            "assert d.warning[mujoco.mjtWarning.mjWARN_BADQPOS].number == 1\n")
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl", PYTHONPATH=str(REPO))
    r = subprocess.run([sys.executable, "-c", code], cwd=tmp_path, env=env, capture_output=True,
                       text=True, timeout=120)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "QPOS" in r.stdout + r.stderr  # the warning is still printed
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()


def test_two_invocations_cannot_share_a_run_folder(tmp_path):
    """The second peghole in a run folder is refused (exit 2, one line) while the first holds
    it; the lock goes with the first process, however it ends."""
    import fcntl

    from peghole_cli.pipeline.preflight import MARKER, claim_run_dir
    from peghole_cli.pipeline.session import _lock_run_dir

    run = tmp_path / "run"
    claim_run_dir(run)
    holder = subprocess.Popen([sys.executable, "-c", (
        "import fcntl, sys, time; f = open(sys.argv[1], 'a'); "
        "fcntl.flock(f, fcntl.LOCK_EX); print('held', flush=True); time.sleep(60)"),
        str(run / MARKER)], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(UserError, match="another peghole is running in this folder"):
            _lock_run_dir(run)
    finally:
        holder.kill()
        holder.wait()
    lock = _lock_run_dir(run)  # free again once the holder is gone
    fcntl.flock(lock, fcntl.LOCK_UN)
    lock.close()
