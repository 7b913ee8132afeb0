"""A backend from another distribution, registered by entry point, selected from YAML.

``tests/plugin_backend`` holds a tiny out-of-tree package (``mysim_peghole``) and its
distribution's metadata (``mysim_peghole-0.1.dist-info`` with the ``peghole.backends`` entry
point).  Put on ``PYTHONPATH`` of a ``peghole`` process, importlib.metadata finds it as it finds
an installed wheel; peghole knows neither the name ``mysim`` nor its config model.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
PLUGIN = Path(__file__).resolve().parent / "plugin_backend"


def peghole(*args: str, plugin: bool = True, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL=os.environ.get("MUJOCO_GL", "egl"))
    paths = [str(PLUGIN)] if plugin else []
    env["PYTHONPATH"] = os.pathsep.join([*paths, str(ROOT), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], capture_output=True,
                          text=True, cwd=cwd, env=env, timeout=600)


@pytest.fixture
def mysim_yaml(tmp_path: Path) -> Path:
    p = tmp_path / "mysim.yaml"
    p.write_text(yaml.safe_dump({
        "backend": {"kind": "mysim", "greeting": "hi from yaml",
                    "opened_file": str(tmp_path / "opened.txt")},
        "calibrate": {"n_views": 6, "min_views": 4},
    }))
    return p


def test_the_plugin_is_listed_with_the_builtin_backends():
    r = peghole("backends")
    assert r.returncode == 0, r.stderr
    rows = {line.split()[0]: line for line in r.stdout.splitlines()}
    assert {"mujoco", "pybullet", "libfranka_stub", "replay", "mysim"} <= set(rows)
    assert rows["mysim"].split()[1] == "ok"
    assert "mysim_peghole.backend:MySimBackend" in rows["mysim"]


@pytest.fixture
def plugin_on_path(monkeypatch: pytest.MonkeyPatch) -> None:
    """The distribution on sys.path of this process (importlib.metadata reads it per call)."""
    monkeypatch.syspath_prepend(str(PLUGIN))


def test_its_section_is_validated_by_its_own_model(plugin_on_path, mysim_yaml: Path):
    from peghole_cli.config import dump_config, load_config
    from peghole_cli.errors import ConfigError

    cfg = load_config(mysim_yaml)
    assert type(cfg.backend).__name__ == "MySimConfig" and cfg.backend.kind == "mysim"
    backend = yaml.safe_load(dump_config(cfg))["backend"]
    assert backend["greeting"] == "hi from yaml"
    assert backend["timestep_s"] == 0.001  # its model's default, filled in
    for bad, key in (("backend.greeting=", "backend.greeting"), ("backend.nope=1", "backend.nope"),
                     ("backend.timestep_s=1", "backend.timestep_s")):
        with pytest.raises(ConfigError) as exc:
            load_config(mysim_yaml, [bad])
        assert key in str(exc.value) and len(str(exc.value).splitlines()) == 1, bad


def test_the_schema_lists_the_plugins_model(plugin_on_path):
    from peghole_cli.config import config_schema

    schema = config_schema()
    mapping = schema["properties"]["backend"]["discriminator"]["mapping"]
    assert mapping["mysim"] == "#/$defs/MySimConfig"
    assert "greeting" in schema["$defs"]["MySimConfig"]["properties"]
    assert {"mujoco", "pybullet", "libfranka_stub", "replay"} <= set(mapping)


def test_without_the_distribution_the_kind_is_unknown_in_one_line(mysim_yaml: Path):
    r = peghole("config", "show", "-c", str(mysim_yaml), plugin=False)
    assert r.returncode == 2, r.stderr
    line, = r.stderr.strip().splitlines()
    assert "backend.kind" in line and "mysim" in line
    for kind in ("libfranka_stub", "mujoco", "pybullet", "replay"):
        assert kind in line


def test_a_stage_runs_on_the_plugin_backend(mysim_yaml: Path, tmp_path: Path):
    """Constructed from YAML by the ordinary verb, it runs the calibration (placing the target,
    moving the robot, capturing frames) and its traffic is recorded like any backend's."""
    run_dir = tmp_path / "run"
    r = peghole("scan", "--only", "calibrate", "-c", str(mysim_yaml), "--run-dir", str(run_dir))
    assert r.returncode == 0, r.stderr[-2000:]
    assert "[mysim] hi from yaml" in r.stderr
    assert (tmp_path / "opened.txt").read_text() == "hi from yaml\n"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["backend"] == "mysim"
    assert summary["stages"]["calibrate"]["reprojection_error_px_left"] < 0.1

    from peghole_cli.recording.mcap_io import iter_messages

    topics = [m.topic for m in iter_messages(run_dir / "recording.mcap")]
    assert topics.count("/camera/left/image") >= 4 and "/robot/control" in topics
    assert "/ground_truth/contact" in topics  # its simulator truth is forwarded and recorded
