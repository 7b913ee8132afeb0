"""Stage-output digests: equal within tolerance across platforms, any real change caught."""

import json

import numpy as np
import pytest

from peghole_cli.recording import platform
from peghole_cli.recording.compare import Tolerance, compare_digests, digest_dir


def write_outputs(d, points, valid, text_value=0.25, n_det=3, score=0.9):
    d.mkdir(parents=True, exist_ok=True)
    np.savez(d / "arrays.npz", points=points, valid=valid)
    dets = [{"score": 0.9, "box": [1.5, 2.5, 3.5, 400.5]} for _ in range(n_det)]
    dets[-1]["score"] = score
    (d / "result.json").write_text(json.dumps({"detections": dets, "ok": True}))
    (d / "calibration.yml").write_text(f"%YAML:1.0\nK: [ 640.{int(text_value * 1e6):06d}, 0. ]\n")
    return ["arrays.npz", "result.json", "calibration.yml"]


@pytest.fixture
def points():
    return np.random.default_rng(3).normal(0.3, 0.1, size=(5000, 3))


def digest_of(tmp_path, name, *args, **kw):
    files = write_outputs(tmp_path / name, *args, **kw)
    return digest_dir(tmp_path / name, files)


def test_last_bit_noise_is_within_tolerance(tmp_path, points):
    valid = points[:, 0] > 0.3
    rec = digest_of(tmp_path, "a", points, valid)
    noisy = points * (1 + np.random.default_rng(4).uniform(-1, 1, points.shape) * 1e-13)
    now = digest_of(tmp_path, "b", noisy, valid)
    tol = Tolerance.tolerant("test")
    assert compare_digests(rec, now, "localize", tol) is None
    assert 0 < tol.largest["relative to scale"][0] < 1e-11


@pytest.mark.parametrize("change", ["moved", "some_points", "one_score", "valid", "count",
                                    "text"])
def test_real_changes_are_caught(tmp_path, points, change):
    valid = points[:, 0] > 0.3
    rec = digest_of(tmp_path, "a", points, valid)
    p, v, kw = points.copy(), valid.copy(), {}
    if change == "moved":
        p *= 1 + 2e-5  # a 0.002 % scale change of a cloud
    elif change == "some_points":
        p[::10, 2] += 1e-5  # a tenth of a cloud 0.01 mm off
    elif change == "one_score":
        kw["score"] = 0.90002  # one small-array value (a score, a hole coordinate)
    elif change == "valid":
        v[5] = not v[5]
    elif change == "count":
        kw["n_det"] = 2
    elif change == "text":
        kw["text_value"] = 0.26
    now = digest_of(tmp_path, "b", p, v, **kw)
    assert compare_digests(rec, now, "localize", Tolerance.tolerant("test")) is not None


def test_fingerprint_follows_the_effective_kernels(monkeypatch):
    here = platform.describe()
    other = {**here, "numpy_dispatch": "baseline: X86_V2 dispatch:"}
    assert platform.fingerprint(here) == platform.fingerprint()
    assert platform.fingerprint(other) != platform.fingerprint(here)
    assert platform.differences(other, here) == [
        f"numpy_dispatch: baseline: X86_V2 dispatch: -> {here['numpy_dispatch']}"]
    # The OS release is not a numeric fact once the kernels are known.
    assert platform.fingerprint({**here, "os": "Linux 9.9"}) == platform.fingerprint(here)


def test_tolerances_are_per_stage(tmp_path, points):
    """The insertion's logs integrate thousands of periods: 1e-5 of their scale is noise there,
    a change in a hole frame."""
    valid = points[:, 0] > 0.3
    rec = digest_of(tmp_path, "a", points, valid)
    now = digest_of(tmp_path, "b", points + 1e-5 * np.abs(points).max(), valid)
    assert compare_digests(rec, now, "insert", Tolerance.tolerant("test")) is None
    assert compare_digests(rec, now, "localize", Tolerance.tolerant("test")) is not None
