"""The CLI as a user runs it: help, lazy imports, exit codes, no tracebacks for user errors."""

import subprocess
import sys
import time

import pytest

PEGHOLE = [sys.executable, "-m", "peghole_cli.cli"]
VERBS = ["run", "scan", "reconstruct", "insert", "replay", "viz", "detect", "backends", "config"]


def peghole(*args, cwd=None):
    return subprocess.run([*PEGHOLE, *args], capture_output=True, text=True, cwd=cwd, timeout=120)


def test_help_lists_every_verb():
    r = peghole("--help")
    assert r.returncode == 0
    for verb in VERBS:
        assert f"  {verb} " in r.stdout


def test_help_does_not_import_heavy_modules():
    code = ("import sys; from peghole_cli.cli import main; "
            "rc = main(['--help']); "
            "heavy = [m for m in ('mujoco', 'pybullet', 'pinocchio', 'onnxruntime', 'numpy', "
            "'pydantic', 'cv2') if m in sys.modules]; "
            "print('HEAVY', heavy); sys.exit(rc)")
    t0 = time.perf_counter()
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    elapsed = time.perf_counter() - t0
    assert r.returncode == 0
    assert "HEAVY []" in r.stdout
    del elapsed  # speed is measured by tools/, not asserted here


def test_backends_lists_all():
    r = peghole("backends")
    assert r.returncode == 0
    for name in ("mujoco", "pybullet", "libfranka_stub", "replay"):
        assert name in r.stdout


def test_config_show_default():
    r = peghole("config", "show", "-c", "configs/default.yaml")
    assert r.returncode == 0
    assert "kind: mujoco" in r.stdout and "seed: 0" in r.stdout


def test_config_schema_is_json():
    import json

    r = peghole("config", "schema")
    assert r.returncode == 0
    schema = json.loads(r.stdout)
    assert "scene" in schema["properties"]


@pytest.mark.parametrize("content, args, needle", [
    ("nosuchsection: {a: 1}\n", [], "nosuchsection: unknown key"),
    ("scene: {seed: [1\n", [], "malformed YAML"),
    ("", ["--set", "scene.seed=notanumber"], "scene.seed"),
])
def test_config_errors_exit_2_without_traceback(tmp_path, content, args, needle):
    p = tmp_path / "bad.yaml"
    p.write_text(content)
    for verb in (["config", "show"], ["run"]):
        run_dir = ("--run-dir", str(tmp_path / "r")) if verb == ["run"] else ()
        r = peghole(*verb, "-c", str(p), *args, *run_dir)
        assert r.returncode == 2, r.stderr
        assert needle in r.stderr
        assert "Traceback" not in r.stderr


def test_unknown_stage_option_exits_2(tmp_path):
    r = peghole("run", "--only", "nosuchstage", "--run-dir", str(tmp_path / "r"))
    assert r.returncode == 2 and "unknown stage" in r.stderr and "Traceback" not in r.stderr


def test_unknown_verb_exits_2():
    r = peghole("fly")
    assert r.returncode == 2


def test_replay_of_missing_file_exits_2(tmp_path):
    r = peghole("replay", str(tmp_path / "nope.mcap"))
    assert r.returncode == 2 and "not found" in r.stderr and "Traceback" not in r.stderr


def test_a_robot_reflex_is_a_failed_task_without_traceback(monkeypatch, capsys):
    """A reflex or limit violation (libfranka's ControlException) that ends a stage is reported
    in one line with exit 1, like any failed task; other exceptions still propagate."""
    from peghole_cli import cli as cli_mod
    from peghole_cli.interfaces import ControlException

    def reflex(**kwargs):
        raise ControlException("joint_position_limits_violation", "joint 7 at 2.9000 rad")

    monkeypatch.setattr(cli_mod.cli, "main", reflex)
    assert cli_mod.main(["run"]) == 1
    err = capsys.readouterr().err
    assert err.strip() == ("failed: the robot stopped: joint_position_limits_violation: "
                           "joint 7 at 2.9000 rad")

    def bug(**kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(cli_mod.cli, "main", bug)
    with pytest.raises(ZeroDivisionError):
        cli_mod.main(["run"])
