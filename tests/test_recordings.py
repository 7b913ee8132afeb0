"""The committed recordings replay bit-exactly, and the replay catches any change of behaviour.

Regenerate the recordings after an intended change: `python tools/make_recordings.py`.
"""

import subprocess
import sys
from pathlib import Path

import pytest

from backends.replay.backend import ReplayDivergence
from peghole_cli.recording.replay import replay

ROOT = Path(__file__).resolve().parents[1]
RECORDINGS = sorted((ROOT / "recordings").glob("*.mcap"))
SMALL = ROOT / "recordings" / "small.mcap"


def peghole(*args, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=600)


def test_there_is_a_full_pipeline_recording():
    assert SMALL in RECORDINGS
    assert sum(p.stat().st_size for p in RECORDINGS) <= 10 * 1024 * 1024


@pytest.mark.parametrize("path", RECORDINGS, ids=[p.stem for p in RECORDINGS])
def test_committed_recording_replays_bit_exactly(path, tmp_path):
    report = replay(path, run_dir=tmp_path / "replay")
    assert report.stages == ["calibrate", "scan", "detect", "reconstruct", "localize",
                             "approach", "insert"]
    assert report.commands_checked > 10_000
    assert report.frames_served >= 12
    assert report.outputs_compared > 20


def test_a_changed_controller_gain_diverges_in_insert(tmp_path):
    with pytest.raises(ReplayDivergence) as exc:
        replay(SMALL, run_dir=tmp_path / "r", overrides=("insert.Lambda=[150,150,151,20,20,20]",))
    d = exc.value
    assert d.stage == "insert" and d.topic == "/robot/control"
    assert d.time_ns > 0


def test_a_changed_dic_parameter_diverges_in_reconstruct(tmp_path):
    with pytest.raises(ReplayDivergence) as exc:
        replay(SMALL, run_dir=tmp_path / "r", overrides=("reconstruct.min_zncc=0.97",))
    assert exc.value.stage == "reconstruct"
    assert exc.value.topic.startswith("reconstruct/")


def test_cli_reports_divergence_with_exit_1(tmp_path):
    r = peghole("replay", str(SMALL), "--run-dir", str(tmp_path / "r"),
                "--set", "approach.K_position=[150,150,149]")
    assert r.returncode == 1, r.stderr[-2000:]
    assert "replay diverged" in r.stderr and "stage approach" in r.stderr
    assert "recorded:" in r.stderr and "replayed:" in r.stderr


def test_truncated_and_corrupt_recordings_are_clear_errors(tmp_path):
    data = SMALL.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 3])
    r = peghole("replay", str(cut), "--run-dir", str(tmp_path / "r1"))
    assert r.returncode == 2 and "truncated" in r.stderr and "Traceback" not in r.stderr
    info = peghole("replay", "--info", str(cut))
    assert info.returncode == 0 and "TRUNCATED" in info.stdout and "/camera/left/image" in info.stdout
    bad = bytearray(data)
    bad[len(bad) // 2: len(bad) // 2 + 4096] = bytes(4096)
    corrupt = tmp_path / "corrupt.mcap"
    corrupt.write_bytes(bytes(bad))
    r = peghole("replay", str(corrupt), "--run-dir", str(tmp_path / "r2"))
    assert r.returncode == 2 and "corrupt" in r.stderr and "Traceback" not in r.stderr
    text = tmp_path / "notes.mcap"
    text.write_text("not a recording")
    r = peghole("replay", str(text))
    assert r.returncode == 2 and "not an MCAP file" in r.stderr


def test_same_seed_twice_gives_byte_identical_recordings(tmp_path):
    """Nothing in a recording depends on the wall clock or the machine's state (the metadata
    holds the config, the library versions and the git revision, which are the same here)."""
    args = ["scan", "-c", "configs/recording-small.yaml", "--set", "calibrate.n_views=6",
            "--set", "camera.width_px=640", "--set", "camera.height_px=360",
            "--set", "camera.fx_px=320", "--set", "camera.fy_px=320",
            "--set", "scan.image_margin_px=15"]
    for k in (1, 2):
        r = peghole(*args, "--run-dir", str(tmp_path / f"run{k}"))
        assert r.returncode == 0, r.stderr[-2000:]
    a = (tmp_path / "run1" / "recording.mcap").read_bytes()
    b = (tmp_path / "run2" / "recording.mcap").read_bytes()
    assert len(a) > 100_000 and a == b
