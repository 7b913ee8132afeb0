"""Calibration is a property of the cell: the calibrate stage's key leaves out the placement,
the workpiece and scene.seed, and this shows that this is safe — two placements of one cell
calibrate to bit-identical files on each simulator — while another cell seed, whose plant and
camera mount are perturbed differently, changes both the key and the calibration."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from peghole_cli.config import load_config
from peghole_cli.pipeline.runner import Runner, hash_outputs, read_manifest

ROOT = Path(__file__).resolve().parents[1]

# A cell cheap enough for a test: 320 x 180 images, 4 calibration views, brisk motions; the
# perturbations on, so that the cell's seed matters.
CELL = """\
camera: {width_px: 320, height_px: 180, fx_px: 160, fy_px: 160}
scene:
  target: {square_m: 0.02}
  workpiece: {texture_px: 1024}
calibrate: {n_views: 4, min_views: 4, speed_scale: 1.0, settle_s: 0.02}
"""


def _config(tmp_path: Path, kind: str, *sets: str):
    p = tmp_path / "cell.yaml"
    p.write_text(CELL)
    return load_config(p, [f"backend.kind={kind}", "backend.perturbation.enabled=true",
                           "backend.perturbation.camera_mount_mm=1.0",
                           "backend.perturbation.link_mass_rel=0.05", *sets])


def _calibrate(cfg, run_dir: Path) -> tuple[str, dict]:
    from peghole_cli.registry import create_backend

    runner = Runner(cfg, run_dir, backend_factory=create_backend)
    try:
        result = runner.run(("calibrate",))
    finally:
        runner.close()
    assert result.success, result.failure
    m = read_manifest(run_dir / "calibrate")
    assert m is not None
    return runner.key("calibrate"), hash_outputs(run_dir / "calibrate")


@pytest.mark.parametrize("kind", ["mujoco", "pybullet"])
def test_placements_of_one_cell_calibrate_identically(tmp_path, kind):
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("PYOPENGL_PLATFORM", "egl")
    a = _config(tmp_path, kind, "scene.seed=1", "scene.cell_seed=7")
    b = _config(tmp_path, kind, "scene.seed=2", "scene.cell_seed=7",
                "scene.workpiece.hole_diameter_m=0.0123")
    from peghole_cli.scene.world import build_scene

    moved = build_scene(a).T_base_workpiece[:3, 3] - build_scene(b).T_base_workpiece[:3, 3]
    assert abs(moved).max() > 1e-3  # two placements
    key_a, files_a = _calibrate(a, tmp_path / "a")
    key_b, files_b = _calibrate(b, tmp_path / "b")
    assert key_a == key_b
    assert files_a == files_b  # bit-identical calibration files, placement and holes aside
    c = _config(tmp_path, kind, "scene.seed=1", "scene.cell_seed=8")
    key_c, files_c = _calibrate(c, tmp_path / "c")
    assert key_c != key_a
    assert files_c["calibration.json"] != files_a["calibration.json"]


def test_unset_cell_seed_is_the_scene_seed(tmp_path):
    a = _config(tmp_path, "mujoco", "scene.seed=3")
    b = _config(tmp_path, "mujoco", "scene.seed=3", "scene.cell_seed=3")
    c = _config(tmp_path, "mujoco", "scene.seed=4")
    key = lambda cfg: Runner(cfg, tmp_path / "k").key("calibrate")  # noqa: E731
    assert key(a) == key(b) != key(c)
    assert a.scene.cell == 3 and c.scene.cell == 4


def test_faults_stay_out_of_the_calibrate_key(tmp_path):
    # Faults are not part of any stage key: a calibration a fault interrupted is redone without
    # them, and one made under faults is current without them (README, Faults), for placements
    # of one cell as for one placement.
    f = ("faults.camera.drop_probability=0.1",)
    key = lambda cfg: Runner(cfg, tmp_path / "k").key("calibrate")  # noqa: E731
    a = _config(tmp_path, "mujoco", "scene.seed=1", "scene.cell_seed=7", *f)
    b = _config(tmp_path, "mujoco", "scene.seed=2", "scene.cell_seed=7")
    c = _config(tmp_path, "mujoco", "scene.seed=2", "scene.cell_seed=8", *f)
    assert key(a) == key(b) != key(c)
