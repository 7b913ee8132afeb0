"""The committed recordings replay, and the replay catches any change of behaviour -- on this
machine's instruction set and again on another one.

Bit-exact where the recording was made, within the documented tolerances elsewhere
(`peghole_cli.recording.compare`). CI runs every replay twice: natively, and in a subprocess that
runs numpy, OpenCV, numba and ONNX Runtime on other kernels (`other_isa_env`), as a machine of
another CPU family would. Regenerate the recordings after an intended change:
`python tools/make_recordings.py`.
"""

import json
import os
import subprocess
import sys
from functools import cache
from pathlib import Path

import pytest

from backends.replay.backend import ReplayDivergence
from peghole_cli.pipeline.replay import replay
from peghole_cli.recording import platform
from peghole_cli.recording.mcap_io import read_verified_metadata

ROOT = Path(__file__).resolve().parents[1]
RECORDINGS = sorted((ROOT / "recordings").glob("*.mcap"))
SMALL = ROOT / "recordings" / "small.mcap"


def peghole(*args, cwd=ROOT, env=None):
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], capture_output=True,
                          text=True, cwd=cwd, timeout=900, env=env)


@cache
def other_isa_env() -> dict:
    """This machine's environment with every dispatched SIMD target of numpy and OpenCV turned
    off, numba compiling for a generic x86-64, and ONNX Runtime fusing other kernels
    (OPENBLAS_CORETYPE is left alone: some machines set it for correctness)."""
    probe = subprocess.run([sys.executable, "-c", (
        "import json, cv2; from numpy._core._multiarray_umath import __cpu_dispatch__ as d, "
        "__cpu_features__ as f; print(json.dumps({'numpy': [k for k in d if f.get(k)], "
        "'opencv': cv2.getCPUFeaturesLine()}))")], capture_output=True, text=True, check=True)
    found = json.loads(probe.stdout)
    # OpenCV's dispatched features are starred, '?' marks those the CPU lacks.
    cv = [t.strip("*").replace("-", "_") for t in found["opencv"].split()
          if t.startswith("*") and not t.endswith("?") and not t.startswith("*SSE")]
    env = dict(os.environ)
    env.update(NUMBA_CPU_NAME="generic", PEGHOLE_ORT_OPTIMIZATION="basic")
    if found["numpy"]:
        env["NPY_DISABLE_CPU_FEATURES"] = " ".join(found["numpy"])
    if cv:
        env["OPENCV_CPU_DISABLE"] = ",".join(cv)
    return env


ISAS = ["native", "other-isa"]


def replay_cli(isa, *args):
    return peghole("replay", *args, env=None if isa == "native" else other_isa_env())


def test_there_is_a_full_pipeline_recording():
    assert SMALL in RECORDINGS
    assert sum(p.stat().st_size for p in RECORDINGS) <= 10 * 1024 * 1024


@pytest.mark.parametrize("path", RECORDINGS, ids=[p.stem for p in RECORDINGS])
def test_committed_recording_replays(path, tmp_path):
    report = replay(path, run_dir=tmp_path / "replay")
    assert report.stages == ["calibrate", "scan", "detect", "reconstruct", "localize",
                             "approach", "insert"]
    assert report.commands_checked > 10_000
    assert report.frames_served >= 12
    assert report.outputs_compared > 20
    same = read_verified_metadata(path).get("platform.fingerprint") == platform.fingerprint()
    assert report.bit_exact == same, report.text()  # bit-exact exactly where it was recorded


def test_committed_recording_replays_on_another_instruction_set(tmp_path):
    env = other_isa_env()
    assert env.get("NUMBA_CPU_NAME") == "generic"
    r = peghole("replay", str(SMALL), "--run-dir", str(tmp_path / "r"), env=env)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "replay equal: 7 stages" in r.stdout, r.stdout[-2000:]
    assert "comparison: within tolerance (another platform" in r.stdout
    assert "outputs differ in their bits, and this recording has no numeric digests" not in r.stdout


@pytest.mark.parametrize("isa", ISAS)
def test_a_0_1_percent_insertion_gain_change_diverges_in_insert(isa, tmp_path):
    r = replay_cli(isa, str(SMALL), "--run-dir", str(tmp_path / "r"),
                   "--set", "insert.Lambda=[150.15,150,150,20,20,20]")
    assert r.returncode == 1, r.stderr[-2000:]
    assert "replay diverged" in r.stderr and "in stage insert on /robot/control" in r.stderr


@pytest.mark.parametrize("isa", ISAS)
def test_a_0_1_percent_approach_gain_change_diverges_in_approach(isa, tmp_path):
    r = replay_cli(isa, str(SMALL), "--run-dir", str(tmp_path / "r"),
                   "--set", "approach.K_position=[150.15,150,150]")
    assert r.returncode == 1, r.stderr[-2000:]
    assert "replay diverged" in r.stderr and "stage approach" in r.stderr
    assert "recorded:" in r.stderr and "replayed:" in r.stderr


@pytest.mark.parametrize("isa", ISAS)
def test_a_changed_dic_parameter_diverges_in_reconstruct(isa, tmp_path):
    r = replay_cli(isa, str(SMALL), "--run-dir", str(tmp_path / "r"),
                   "--set", "reconstruct.min_zncc=0.97")
    assert r.returncode == 1, r.stderr[-2000:]
    assert "in stage reconstruct on reconstruct/" in r.stderr


def test_a_divergence_in_process_names_stage_and_topic(tmp_path):
    with pytest.raises(ReplayDivergence) as exc:
        replay(SMALL, run_dir=tmp_path / "r", overrides=("insert.Lambda=[150,150,151,20,20,20]",))
    d = exc.value
    assert d.stage == "insert" and d.topic == "/robot/control"
    assert d.time_ns > 0


def test_strict_is_bit_exact_anywhere(tmp_path):
    r = peghole("replay", str(SMALL), "--strict", "--run-dir", str(tmp_path / "r"))
    same = read_verified_metadata(SMALL).get("platform.fingerprint") == platform.fingerprint()
    if same:
        assert r.returncode == 0 and "comparison: bit-exact (--strict)" in r.stdout
    else:  # another machine's last bits differ somewhere: --strict says where, first
        assert r.returncode == 1 and "replay diverged" in r.stderr, r.stderr[-2000:]


def test_info_shows_the_platform(tmp_path):
    r = peghole("replay", "--info", str(SMALL))
    assert r.returncode == 0
    assert "platform:" in r.stdout and "fingerprint" in r.stdout and "numpy_dispatch" in r.stdout


def test_a_flipped_metadata_byte_is_caught(tmp_path):
    data = bytearray(SMALL.read_bytes())
    # The metadata record sits after the data section, outside every chunk (no CRC of its own).
    i = data.rfind(b"seed: 7")
    assert i > 0
    data[i + 6: i + 7] = b"3"
    bad = tmp_path / "flipped.mcap"
    bad.write_bytes(bytes(data))
    r = peghole("replay", str(bad), "--run-dir", str(tmp_path / "r"))
    assert r.returncode == 2 and "metadata record was altered" in r.stderr, r.stderr[-1000:]
    assert "Traceback" not in r.stderr


def test_truncated_and_corrupt_recordings_are_clear_errors(tmp_path):
    data = SMALL.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 3])
    r = peghole("replay", str(cut), "--run-dir", str(tmp_path / "r1"))
    assert r.returncode == 2 and "truncated" in r.stderr and "Traceback" not in r.stderr
    info = peghole("replay", "--info", str(cut))
    assert info.returncode == 0
    assert "TRUNCATED" in info.stdout and "/camera/left/image" in info.stdout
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


def test_replay_writes_only_into_its_own_run_folders(tmp_path):
    mine = tmp_path / "mine"
    mine.mkdir()
    (mine / "notes.txt").write_text("a user's file")
    r = peghole("replay", str(SMALL), "--run-dir", str(mine))
    assert r.returncode == 2 and "not a peghole run folder" in r.stderr
    assert sorted(p.name for p in mine.iterdir()) == ["notes.txt"]
