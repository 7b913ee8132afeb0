"""Hostile and careless input, as a user types it: every case exits with the documented code
(2 bad input) and one line naming the file, key or problem, with no traceback, in bounded time
and under a memory limit (each case is its own process under ``RLIMIT_AS``)."""

from __future__ import annotations

import hashlib
import os
import resource
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[1]
MEM_LIMIT_MB = 1536  # address space; a default detect or dry run needs < 1 GiB
TIME_LIMIT_S = 90  # a case takes 2-5 s (imports) on the shared 2-core machine


def _limits() -> None:
    lim = MEM_LIMIT_MB << 20
    resource.setrlimit(resource.RLIMIT_AS, (lim, lim))


def peghole(*args: str, cwd: Path = REPO, stdin=subprocess.DEVNULL) -> subprocess.CompletedProcess:
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    return subprocess.run([sys.executable, "-m", "peghole_cli.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=TIME_LIMIT_S,
                          preexec_fn=_limits, stdin=stdin)


def assert_one_line_error(r: subprocess.CompletedProcess, needle: str, code: int = 2) -> None:
    err = r.stderr.strip()
    assert r.returncode == code, (r.returncode, err[-2000:])
    assert "Traceback" not in r.stderr
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert len(lines) == 1, err[-2000:]
    assert lines[0].startswith("error: "), lines[0]
    assert needle in lines[0], lines[0]
    assert len(r.stderr) < 600 and len(r.stdout) < 600  # never the expanded input


def tree_digest(folder: Path) -> dict[str, str]:
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            if p.is_file() else "dir" for p in sorted(folder.rglob("*"))}


# ---------------------------------------------------------------------------- configs

BOMB_495 = (
    'a: &a ["lol","lol","lol","lol","lol","lol","lol","lol","lol"]\n'
    'b: &b [*a,*a,*a,*a,*a,*a,*a,*a,*a]\nc: &c [*b,*b,*b,*b,*b,*b,*b,*b,*b]\n'
    'd: &d [*c,*c,*c,*c,*c,*c,*c,*c,*c]\ne: &e [*d,*d,*d,*d,*d,*d,*d,*d,*d]\n'
    'f: &f [*e,*e,*e,*e,*e,*e,*e,*e,*e]\ng: &g [*f,*f,*f,*f,*f,*f,*f,*f,*f]\n'
    'h: &h [*g,*g,*g,*g,*g,*g,*g,*g,*g]\ni: &i [*h,*h,*h,*h,*h,*h,*h,*h,*h]\n')
BOMB_IN_KEY = ('scene: {seed: &a [1, 2, 3]}\ncamera: {fx_px: [*a, *a, *a, *a, *a, *a]}\n')

CONFIG_CASES = {
    "alias bomb": (BOMB_495, "alias"),
    "alias inside a value": (BOMB_IN_KEY, "alias"),
    "fx inf": ("camera: {fx_px: .inf}\n", "camera.fx_px: Input should be a finite number"),
    "yaw nan": ("scene: {placement: {nominal_yaw_deg: .nan}}\n", "scene.placement.nominal_yaw_deg"),
    "target xyz nan": ("scene: {target: {xyz_m: [0.5, .nan, 0.0]}}\n", "scene.target.xyz_m.1"),
    "q_home nan": ("robot: {q_home_rad: [0, -0.78, 0, -2.36, 0, 1.57, .nan]}\n",
                   "robot.q_home_rad.6"),
    "q_home outside the joint range": ("robot: {q_home_rad: [0, 0, 0, 0, 0, 0, 0]}\n", "joint 4"),
    "azimuth nan": ("scan: {start_azimuth_deg: .nan}\n", "scan.start_azimuth_deg"),
    "even subset": ("reconstruct: {subset_px: 20}\n", "reconstruct.subset_px: must be odd"),
    "max force inf": ("insert: {max_force_N: .inf}\n", "insert.max_force_N"),
    "max force huge": ("insert: {max_force_N: 1.0e6}\n", "insert.max_force_N"),
    "reflex off": ("backend: {kind: mujoco, reflex_contact_force_N: 0}\n",
                   "backend.reflex_contact_force_N"),
    "pause reversed": ("insert: {pause_force_N: [10, 3]}\n", "insert.pause_force_N"),
    "annulus reversed": ("localize: {annulus_m: [0.018, 0.009]}\n", "localize.annulus_m"),
    "no such hole": ("localize: {target_hole: 5}\n", "localize.target_hole 5 does not exist"),
    "negative seed": ("scene: {seed: -1}\n", "scene.seed"),
    "5000-digit seed": ("scene: {seed: " + "9" * 5000 + "}\n", "4300 digits"),
    "month 13": ("scene: {seed: 2001-13-01}\n", "month must be in 1..12"),
    "python tag": ("scene: !!python/object/apply:os.system [ls]\n", "malformed YAML"),
    "duplicate section": ("scene: {seed: 1}\nscene: {seed: 2}\n", "duplicate key 'scene'"),
    "duplicate key": ("insert: {max_force_N: 40, max_force_N: 1000}\n", "duplicate key"),
    "flow nested 3000": ("scene: " + "[" * 3000 + "]" * 3000 + "\n", "nested deeper than 32"),
    "block nested 3000": ("scene:\n  seed:\n" + "    " + "- " * 3000 + "1\n",
                          "nested deeper than 32"),
    "300 KB": ("# " + "x" * 300_000 + "\n", "larger than 256 KiB"),
    "not utf-8": (b"scene: {seed: \xff\xfe}\n", "not UTF-8"),
    "unknown backend": ("backend: {kind: gazebo}\n", "backend"),
    "long unknown tag": ("backend: {kind: " + "g" * 100_000 + "}\n", "backend"),
    "control characters": ("scene: {seed: \x01}\n", "malformed YAML"),
    "top level list": ("- 1\n- 2\n", "top level must be a mapping"),
    "10000 unknown keys": ("".join(f"k{i}: {i}\n" for i in range(10000)), "and 9997 more"),
    "unhashable key": ("scene: {[1, 2]: 3}\n", "malformed YAML"),
    "binary seed": ("scene: {seed: !!binary aGVsbG8=}\n", "scene.seed"),
    "workpiece that cannot be built": ("scene: {workpiece: {flat_length_m: 0.4}}\n",
                                       "scene.workpiece"),
}


@pytest.mark.parametrize("case", sorted(CONFIG_CASES))
def test_bad_config_file(tmp_path, case):
    text, needle = CONFIG_CASES[case]
    cfg = tmp_path / "bad.yaml"
    cfg.write_bytes(text if isinstance(text, bytes) else text.encode())
    run_dir = tmp_path / "run"
    r = peghole("run", "-c", str(cfg), "--run-dir", str(run_dir))
    assert_one_line_error(r, needle)
    assert str(cfg) in r.stderr or needle.startswith("scene.workpiece")
    assert not run_dir.exists(), "nothing may be written for bad input"


SET_CASES = {
    "alias bomb in --set": ("robot.q_home_rad=[&a [1,2,3,4,5,6,7], &b [*a,*a,*a,*a], [*b,*b,*b]]",
                            "alias"),
    "20000 levels": ("robot.q_home_rad=" + "[" * 20000 + "]" * 20000, "longer than 16 KiB"),
    "100 levels": ("robot.q_home_rad=" + "[" * 100 + "]" * 100, "nested deeper than 32"),
    "control byte": ("scene.seed=\x01", "special characters are not allowed"),
    "nan": ("scene.placement.nominal_yaw_deg=.nan", "scene.placement.nominal_yaw_deg"),
    "inf force": ("insert.max_force_N=.inf", "insert.max_force_N"),
    "bad key path": ("scene..seed=1", "bad key path"),
    "key with spaces": ("scene seed=1", "bad key path"),
    "no value sign": ("scene.seed", "expected KEY.PATH=VALUE"),
    "value of a value": ("scene.seed.x=1", "scene.seed is a value"),
    "replay without recording": ("backend.kind=replay", "backend.recording"),
    "hole 9": ("localize.target_hole=9", "localize.target_hole"),
    "missing model": ("detect.model=/no/such/model.onnx", "detect.model"),
}


@pytest.mark.parametrize("case", sorted(SET_CASES))
def test_bad_override(tmp_path, case):
    ov, needle = SET_CASES[case]
    run_dir = tmp_path / "run"
    r = peghole("run", "--set", ov, "--run-dir", str(run_dir))
    assert_one_line_error(r, needle)
    assert not run_dir.exists()


def test_config_that_never_ends_or_blocks(tmp_path):
    fifo = tmp_path / "fifo.yaml"
    os.mkfifo(fifo)
    for path in (fifo, Path("/dev/zero"), tmp_path):
        r = peghole("config", "show", "-c", str(path))
        assert_one_line_error(r, str(path))


# ---------------------------------------------------------------------------- run folders


def test_run_dir_that_is_a_file_or_under_one(tmp_path):
    f = tmp_path / "file.txt"
    f.write_text("mine\n")
    assert_one_line_error(peghole("run", "--run-dir", str(f)), "is not a folder")
    assert_one_line_error(peghole("run", "--run-dir", str(f / "sub")), "is not a folder")
    assert f.read_text() == "mine\n"


@pytest.mark.parametrize("extra", [[], ["--only", "insert"], ["--from", "detect"]])
def test_a_folder_of_someone_elses_files_is_left_alone(tmp_path, extra):
    d = tmp_path / "home"
    (d / ".tmp-thesis").mkdir(parents=True)
    (d / ".tmp-thesis" / "draft.tex").write_text("chapter 1\n")
    (d / ".old-photos").mkdir()
    (d / "config.yaml").write_text("my: own config\n")
    (d / "notes.txt").write_text("notes\n")
    before = tree_digest(d)
    r = peghole("run", "--run-dir", str(d), *extra)
    assert_one_line_error(r, "not a peghole run folder")
    assert tree_digest(d) == before


# ---------------------------------------------------------------------------- images


def _png(path: Path, w: int, h: int, bit_depth: int = 8) -> Path:
    """A valid greyscale PNG of w x h zeros, written row by row (a few hundred KB at 20000 px)."""
    comp = zlib.compressobj(9)
    row = b"\x00" * (1 + w * bit_depth // 8)
    body = b"".join(comp.compress(row) for _ in range(h)) + comp.flush()

    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I",
                                                                        zlib.crc32(kind + data))

    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR",
                                                  struct.pack(">IIBBBBB", w, h, bit_depth, 0, 0, 0,
                                                              0))
                     + chunk(b"IDAT", body) + chunk(b"IEND", b""))
    return path


def _header_only_png(path: Path, w: int, h: int) -> Path:
    """A PNG whose header declares w x h and whose pixel data is cut off (under 100 bytes)."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I",
                                                                        zlib.crc32(kind + data))

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 0, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 4096)[:20]
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat))
    return path


@pytest.fixture(scope="module")
def images(tmp_path_factory):
    d = tmp_path_factory.mktemp("images")
    rng = np.random.default_rng(0)
    import cv2

    cv2.imwrite(str(d / "ok.png"), (rng.random((120, 160)) * 255).astype(np.uint8))
    (d / "random.png").write_bytes(rng.bytes(5000))
    (d / "text.jpg").write_text("not an image\n")
    (d / "empty.png").write_bytes(b"")
    return {
        "ok": d / "ok.png",
        "20000x20000 png (390 KB)": _png(d / "big.png", 20000, 20000),
        "32000x32000 header": _header_only_png(d / "bomb.png", 32000, 32000),
        "9000x6000 header (54 Mpx)": _header_only_png(d / "wide.png", 9000, 6000),
        "17000x40 (long side)": _png(d / "long.png", 17000, 40),
        "random bytes": d / "random.png",
        "text as jpeg": d / "text.jpg",
        "empty file": d / "empty.png",
        "16-bit": _png(d / "deep.png", 64, 64, bit_depth=16),
        "a folder": d,
    }


IMAGE_CASES = {
    "20000x20000 png (390 KB)": "pixels",
    "32000x32000 header": "pixels",
    "9000x6000 header (54 Mpx)": "limits.image_max_pixels",
    "17000x40 (long side)": "limits.image_max_side_px",
    "random bytes": "not an image",
    "text as jpeg": "not an image",
    "empty file": "not an image",
    "16-bit": "16-bit",
    "a folder": "not a regular file",
}


@pytest.mark.parametrize("case", sorted(IMAGE_CASES))
def test_bad_image(images, case):
    r = peghole("detect", str(images["ok"]), str(images[case]))
    assert_one_line_error(r, IMAGE_CASES[case])
    assert str(images[case]) in r.stderr


def test_image_limits_are_configurable(images, tmp_path):
    r = peghole("detect", str(images["ok"]), "--set", "limits.image_max_pixels=10000")
    assert_one_line_error(r, "limits.image_max_pixels")
    r = peghole("detect", str(images["ok"]))
    assert r.returncode == 0, r.stderr[-2000:]


def test_detect_out_that_is_a_file(images, tmp_path):
    f = tmp_path / "out.png"
    f.write_text("mine")
    assert_one_line_error(peghole("detect", str(images["ok"]), "--out", str(f)), "is not a folder")
    assert f.read_text() == "mine"
