"""A tiny synthetic run directory for the viz tests (no simulator needed).

config.yaml, a recording with robot states (home → above hole 0 → into it), stage events for
approach and insert, the ground truth, two view clouds sampled from the true sheet (one per half),
a merged cloud, a small mesh and localize/holes.json with the true holes moved by 1 mm.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from peghole_cli.config import Config, dump_config
from peghole_cli.interfaces import GroundTruth, HoleTruth, RobotState
from peghole_cli.recording import codec
from peghole_cli.recording.mcap_io import RecordingWriter
from peghole_cli.scene.tool import nominal_T_flange_camera, nominal_T_flange_pegtip
from peghole_cli.scene.workpiece import hole_positions, make_profile
from peghole_cli.scene.world import nominal_T_base_workpiece

FLIP = np.diag([1.0, -1.0, -1.0, 1.0])
"""Tool frame pointing down (peg axis along -z of the base)."""


def write_ply_ascii(path: Path, xyz: np.ndarray, zncc: np.ndarray | None = None,
                    faces: np.ndarray | None = None) -> None:
    lines = ["ply", "format ascii 1.0", f"element vertex {len(xyz)}",
             "property float x", "property float y", "property float z"]
    if zncc is not None:
        lines.append("property float zncc")
    if faces is not None:
        lines += [f"element face {len(faces)}", "property list uchar int vertex_indices"]
    lines.append("end_header")
    cols = xyz if zncc is None else np.column_stack([xyz, zncc])
    body = [" ".join(f"{v:.6f}" for v in row) for row in cols]
    if faces is not None:
        body += [f"3 {a} {b} {c}" for a, b, c in faces]
    path.write_text("\n".join(lines + body) + "\n")


def write_ply_binary(path: Path, xyz: np.ndarray, zncc: np.ndarray) -> None:
    header = ("ply\nformat binary_little_endian 1.0\ncomment frame base\n"
              f"element vertex {len(xyz)}\nproperty float x\nproperty float y\nproperty float z\n"
              "property float zncc\nend_header\n").encode()
    rec = np.empty(len(xyz), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("zncc", "<f4")])
    rec["x"], rec["y"], rec["z"], rec["zncc"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], zncc
    path.write_bytes(header + rec.tobytes())


def _state(t_ns: int, q: np.ndarray, T: np.ndarray) -> RobotState:
    z = np.zeros(7)
    return RobotState(time_ns=t_ns, q=q, dq=z, tau_J=z, dq_d=z, O_T_EE=T)


def sheet_points(cfg: Config, T_bw: np.ndarray, n_s: int, n_y: int,
                 y_range: tuple[float, float]) -> np.ndarray:
    wc = cfg.scene.workpiece
    prof = make_profile(wc)
    s, y = np.meshgrid(np.linspace(0.005, prof.total_m - 0.005, n_s),
                       np.linspace(y_range[0], y_range[1], n_y))
    xz = prof.point(s.ravel())
    p_w = np.column_stack([xz[:, 0], y.ravel(), xz[:, 1]])
    return p_w @ T_bw[:3, :3].T + T_bw[:3, 3]


def make_run_dir(root: Path, *, n_states: int = 300, with_recording: bool = True) -> Path:
    """Build the run directory under ``root``; returns it."""
    from peghole_cli.control.ik import ik
    from peghole_cli.control.model import PandaModel

    cfg = Config()
    run = Path(root) / "run"
    (run / "reconstruct").mkdir(parents=True)
    (run / "localize").mkdir()
    (run / "config.yaml").write_text(dump_config(cfg))
    wc = cfg.scene.workpiece
    T_bw = nominal_T_base_workpiece(cfg.scene.placement, cfg.scene.table_height_m)
    T_bw[:3, 3] += [0.02, -0.015, 0.0]  # truth off the nominal, as in a real run
    prof = make_profile(wc)
    T_bh = [T_bw @ prof.T_workpiece_surface(s, y) for s, y in hole_positions(wc, prof)]
    T_fp = nominal_T_flange_pegtip(cfg.scene.peg)
    if with_recording:
        model = PandaModel.from_config(cfg)
        q_home = np.asarray(cfg.robot.q_home_rad, dtype=float)
        above = T_bh[0] @ FLIP
        above[:3, 3] = T_bh[0][:3, 3] + 0.05 * T_bh[0][:3, 2]
        q_above = ik(model, above, q_home, T_fp).q
        seated = above.copy()
        seated[:3, 3] = T_bh[0][:3, 3] - 0.01 * T_bh[0][:3, 2]
        q_in = ik(model, seated, q_above, T_fp).q
        gt = GroundTruth(T_bw, tuple(HoleTruth(T, wc.hole_diameter_m) for T in T_bh),
                         nominal_T_flange_camera(cfg.camera), T_fp)
        half = n_states // 2
        qs = np.concatenate([np.linspace(q_home, q_above, half),
                             np.linspace(q_above, q_in, n_states - half)])
        dt_ns = 10_000_000
        with RecordingWriter(run / "recording.mcap", chunk_size=8192) as w:  # cuttable
            w.write("/ground_truth", codec.encode_ground_truth(gt), 0)
            w.write("/pipeline/stage", {"event": "start", "stage": "approach", "key": "a"}, 0)
            for k, q in enumerate(qs):
                t = k * dt_ns
                if k == half:
                    w.write("/pipeline/stage", {"event": "end", "stage": "approach", "key": "a"}, t)
                    w.write("/pipeline/stage", {"event": "start", "stage": "insert", "key": "i"}, t)
                w.write("/robot/state", codec.encode_state(_state(t, q, model.fk_flange(q))), t)
            w.write("/pipeline/stage", {"event": "end", "stage": "insert", "key": "i"},
                    (len(qs) - 1) * dt_ns)
    rng = np.random.default_rng(0)
    left = sheet_points(cfg, T_bw, 60, 25, (-wc.width_m / 2, -0.005))
    right = sheet_points(cfg, T_bw, 60, 25, (0.005, wc.width_m / 2))
    left += 3e-4 * rng.standard_normal(left.shape)
    right += 3e-4 * rng.standard_normal(right.shape)
    write_ply_ascii(run / "reconstruct" / "view_00.ply", left, np.full(len(left), 0.97))
    write_ply_binary(run / "reconstruct" / "view_01.ply", right, np.full(len(right), 0.95))
    merged = np.concatenate([left, right])
    write_ply_binary(run / "reconstruct" / "merged.ply", merged, rng.uniform(0.9, 1.0, len(merged)))
    grid = sheet_points(cfg, T_bw, 12, 6, (-wc.width_m / 2, wc.width_m / 2))
    i, j = np.meshgrid(np.arange(11), np.arange(5), indexing="ij")
    a = (j * 12 + i).ravel()
    faces = np.concatenate([np.column_stack([a, a + 1, a + 13]),
                            np.column_stack([a, a + 13, a + 12])])
    write_ply_ascii(run / "reconstruct" / "mesh.ply", grid, faces=faces)
    holes = []
    for k, T in enumerate(T_bh):
        Te = T.copy()
        Te[:3, 3] += [0.001, -0.001, 0.0005]
        holes.append({"index": k, "p_base_m": Te[:3, 3].tolist(), "a_base": Te[:3, 2].tolist(),
                      "T_base_hole": Te.ravel().tolist()})
    (run / "localize" / "holes.json").write_text(json.dumps({"holes": holes, "target_hole": 0}))
    return run


# ============================================================================ tests

import pytest  # noqa: E402
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402

from peghole_cli.errors import InputError  # noqa: E402
from peghole_cli.viz.artefacts import load_run  # noqa: E402
from peghole_cli.viz.ply import read_ply  # noqa: E402


def _ply_bytes(fmt: str, xyz: np.ndarray, zncc: np.ndarray, polys: list[list[int]]) -> bytes:
    head = (f"ply\nformat {fmt} 1.0\ncomment any\nelement vertex {len(xyz)}\n"
            "property double x\nproperty double y\nproperty double z\nproperty float zncc\n"
            f"element face {len(polys)}\nproperty list uchar int vertex_indices\n"
            "element extra 1\nproperty short k\nend_header\n").encode()
    if fmt == "ascii":
        rows = [" ".join(repr(float(v)) for v in (*p, np.float32(z))) for p, z in zip(xyz, zncc)]
        rows += [" ".join(map(str, [len(p), *p])) for p in polys] + ["7"]
        return head + ("\n".join(rows) + "\n").encode()
    e = "<" if fmt == "binary_little_endian" else ">"
    rec = np.empty(len(xyz),
                   dtype=[("x", e + "f8"), ("y", e + "f8"), ("z", e + "f8"), ("zncc", e + "f4")])
    rec["x"], rec["y"], rec["z"], rec["zncc"] = xyz[:, 0], xyz[:, 1], xyz[:, 2], zncc
    body = rec.tobytes()
    for p in polys:
        body += bytes([len(p)]) + np.asarray(p, dtype=e + "i4").tobytes()
    return head + body + np.array([7], dtype=e + "i2").tobytes()


@settings(max_examples=40, deadline=None)
@given(st.sampled_from(["ascii", "binary_little_endian", "binary_big_endian"]),
       st.integers(3, 40), st.data())
def test_ply_reader_round_trips_points_scalars_and_fans_polygons(tmp_path_factory, fmt, n, data):
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    xyz = rng.normal(size=(n, 3))
    zncc = rng.uniform(0, 1, n).astype(np.float32)
    polys = [list(rng.choice(n, size=data.draw(st.integers(3, min(n, 6))), replace=False))
             for _ in range(data.draw(st.integers(0, 5)))]
    path = tmp_path_factory.mktemp("ply") / "c.ply"
    path.write_bytes(_ply_bytes(fmt, xyz, zncc, polys))
    d = read_ply(path)
    np.testing.assert_array_equal(d.points, xyz)
    np.testing.assert_array_equal(d.scalars["zncc"], zncc.astype(float))
    fans = [[p[0], p[k], p[k + 1]] for p in polys for k in range(1, len(p) - 1)]
    np.testing.assert_array_equal(d.faces, np.array(fans, dtype=np.int64).reshape(-1, 3))


def test_ply_reader_reads_what_the_dic_writer_writes(tmp_path):
    dic_ply = pytest.importorskip("peghole_cli.dic.ply")
    rng = np.random.default_rng(1)
    xyz = rng.normal(size=(50, 3)).astype(np.float32)
    faces = rng.integers(0, 50, size=(20, 3))
    for binary in (True, False):
        p = dic_ply.write_ply(tmp_path / f"m{binary}.ply",
                              {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                               "zncc": np.linspace(0, 1, 50, dtype=np.float32)}, faces,
                               binary=binary)
        d = read_ply(p)
        np.testing.assert_allclose(d.points, xyz, rtol=1e-6)
        np.testing.assert_array_equal(d.faces, faces)
        np.testing.assert_allclose(d.scalars["zncc"], np.linspace(0, 1, 50), atol=1e-6)


@pytest.mark.parametrize("content", [b"", b"not a ply", b"ply\nformat ascii 1.0\nend_header\n",
                                     b"ply\nformat binary_little_endian 1.0\nelement vertex 10\n"
                                     b"property float x\nproperty float y\nproperty float z\n"
                                     b"end_header\n\x00\x00"])
def test_ply_reader_rejects_broken_files_with_input_error(tmp_path, content):
    p = tmp_path / "bad.ply"
    p.write_bytes(content)
    with pytest.raises(InputError, match="bad.ply"):
        read_ply(p)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return make_run_dir(tmp_path_factory.mktemp("viz"))


def test_load_run_reads_every_artefact_of_the_synthetic_run(run_dir):
    from peghole_cli.control.model import PandaModel

    art = load_run(run_dir, fps=25)
    assert art.notes == []
    # 300 states over 2.99 s decimated to 25 fps: one state per 40 ms, the last state kept.
    assert 75 <= len(art.q) <= 77
    assert np.all(np.diff(art.time_ns)[:-1] >= 40_000_000)
    assert art.time_ns[-1] == 299 * 10_000_000
    assert set(art.stages) == {"approach", "insert"}
    assert art.truth is not None and len(art.truth.holes) == 4
    assert [c.name for c in art.clouds] == ["view_00", "view_01"]
    assert all(len(c.points_base) == 1500 for c in art.clouds)
    assert art.merged is not None and len(art.merged.points_base) == 3000
    assert art.mesh is not None and art.mesh[1].shape == (110, 3)
    assert [h.index for h in art.holes] == [0, 1, 2, 3] and art.target_hole == 0
    # Estimates were written 1.2 mm off the truth; the loader keeps them as they are.
    err = [np.linalg.norm(h.T_base_hole[:3, 3] - t.T_base_hole[:3, 3])
           for h, t in zip(art.holes, art.truth.holes)]
    np.testing.assert_allclose(err, np.sqrt(2e-6 + 0.25e-6), rtol=1e-9)
    # No NPZ logs: the insert path is the FK of the recorded joints; it ends 1 cm inside hole 0.
    model = PandaModel.from_config(art.config)
    tip = art.tip_paths["insert"][-1]
    np.testing.assert_allclose(tip, model.fk(art.q[-1], art.truth.T_flange_pegtip)[:3, 3])
    T_h = art.truth.holes[0].T_base_hole
    np.testing.assert_allclose(T_h[:3, :3].T @ (tip - T_h[:3, 3]), [0, 0, -0.01], atol=2e-4)


def test_tip_path_npz_is_preferred_over_fk(run_dir, tmp_path):
    import shutil

    run = Path(shutil.copytree(run_dir, tmp_path / "run"))
    (run / "approach").mkdir()
    path = np.linspace([0.3, 0.0, 0.3], [0.5, 0.1, 0.1], 17)
    np.savez(run / "approach" / "log.npz", t_s=np.arange(17.0), p_tip_base=path)
    art = load_run(run)
    np.testing.assert_array_equal(art.tip_paths["approach"], path)


def _pose(yaw: float, p) -> np.ndarray:
    c, s_ = np.cos(yaw), np.sin(yaw)
    T = np.eye(4)
    T[:3, :3] = [[c, -s_, 0], [s_, c, 0], [0, 0, 1]]
    T[:3, 3] = p
    return T


def _moved(base: np.ndarray, T: np.ndarray) -> np.ndarray:
    return base @ T[:3, :3].T + T[:3, 3]


def test_camera_frame_clouds_are_moved_to_the_base_by_the_runs_own_transforms(run_dir, tmp_path):
    """reconstruct writes view k in camera k, merged/mesh in camera 0, and transforms.json."""
    import shutil

    run = Path(shutil.copytree(run_dir, tmp_path / "run"))
    T_b0, T_01 = _pose(0.3, [0.4, 0.1, 0.5]), _pose(-0.2, [0.05, 0.0, 0.01])
    (run / "reconstruct" / "transforms.json").write_text(json.dumps(
        {"T_base_camera0": T_b0.tolist(), "T_cam0_camk": [np.eye(4).tolist(), T_01.tolist()]}))
    ref, art = load_run(run_dir), load_run(run)
    np.testing.assert_allclose(art.clouds[0].points_base, _moved(ref.clouds[0].points_base, T_b0))
    np.testing.assert_allclose(art.clouds[1].points_base,
                               _moved(ref.clouds[1].points_base, T_b0 @ T_01))
    np.testing.assert_allclose(art.merged.points_base, _moved(ref.merged.points_base, T_b0))
    np.testing.assert_allclose(art.mesh[0], _moved(ref.mesh[0], T_b0))


def test_without_transforms_json_scan_poses_and_calibrated_mount_place_the_views(run_dir, tmp_path):
    import shutil

    run = Path(shutil.copytree(run_dir, tmp_path / "run"))
    flanges = [_pose(0.1, [0.4, 0.1, 0.5]), _pose(0.5, [0.5, -0.1, 0.45])]
    X = _pose(np.pi / 4, [0.035, -0.035, 0.07])
    (run / "scan").mkdir()
    (run / "scan" / "views.json").write_text(json.dumps(
        {"T_flange_camera": np.eye(4).tolist(),  # the nominal one: calibration.json wins
         "views": [{"index": k, "T_base_flange": T.tolist()} for k, T in enumerate(flanges)]}))
    (run / "calibrate").mkdir()
    (run / "calibrate" / "calibration.json").write_text(json.dumps({"T_flange_camera": X.tolist()}))
    ref, art = load_run(run_dir), load_run(run)
    for k in (0, 1):
        np.testing.assert_allclose(art.clouds[k].points_base,
                                   _moved(ref.clouds[k].points_base, flanges[k] @ X))
    np.testing.assert_allclose(art.merged.points_base,
                               _moved(ref.merged.points_base, flanges[0] @ X))


def test_insert_joint_log_gives_the_tip_path_through_fk(run_dir, tmp_path):
    import shutil

    from peghole_cli.control.model import PandaModel

    run = Path(shutil.copytree(run_dir, tmp_path / "run"))
    (run / "insert").mkdir()
    q = np.linspace([0.0, -0.5, 0.0, -2.0, 0.0, 1.6, 0.8], [0.1, -0.4, 0.0, -2.1, 0.0, 1.7, 0.8],
                    5000)
    np.savez(run / "insert" / "log.npz", t_s=np.arange(5000) * 1e-3, q_rad=q)
    art = load_run(run)
    path = art.tip_paths["insert"]
    assert len(path) == 2000  # decimated before FK
    model = PandaModel.from_config(art.config)
    for i, k in ((0, 0), (-1, -1)):
        np.testing.assert_allclose(path[i], model.fk(q[k], art.truth.T_flange_pegtip)[:3, 3])


def test_partial_and_broken_run_dirs_load_with_notes_never_raise(run_dir, tmp_path):
    import shutil

    from peghole_cli.viz.scene import build_scene

    empty = tmp_path / "empty"
    empty.mkdir()
    art = load_run(empty)
    assert len(art.q) == 0 and art.truth is None and not art.clouds
    assert any("recording" in n for n in art.notes) and any("config.yaml" in n for n in art.notes)
    buf, _, shown = build_scene(art, robot=_robot())
    assert shown[0].startswith("robot (home pose") and len(buf) > 10

    run = Path(shutil.copytree(run_dir, tmp_path / "broken"))
    data = (run / "recording.mcap").read_bytes()
    (run / "recording.mcap").unlink()
    (run / "recording.mcap.partial").write_bytes(data[: len(data) // 2])  # cut mid-run
    (run / "reconstruct" / "view_01.ply").write_bytes(b"ply\nformat ascii 1.0\nend_header\n")
    (run / "reconstruct" / "mesh.ply").write_bytes(b"garbage")
    (run / "localize" / "holes.json").write_text('{"holes": [{"p_base_m": [0.5, 0, 0.05], '
                                                 '"a_base": [0, 0, 1]}, {"junk": 1}, 3]}')
    art = load_run(run)
    assert 0 < len(art.q) < 70  # the readable prefix of the cut recording
    assert art.notes and any("view_01.ply" in n for n in art.notes)
    assert [c.name for c in art.clouds] == ["view_00"] and art.mesh is None
    assert len(art.holes) == 1 and np.allclose(art.holes[0].T_base_hole[:3, 2], [0, 0, 1])
    build_scene(art, robot=_robot())


def test_missing_run_dir_is_a_user_error(tmp_path):
    with pytest.raises(InputError, match="not a run directory"):
        load_run(tmp_path / "nope")


def _robot():
    from peghole_cli.viz.robot import robot_visual

    return robot_visual(Config())


def test_without_a_recording_the_joint_logs_are_the_motion(tmp_path):
    run = tmp_path / "run"
    for stage, n in (("approach", 3000), ("insert", 2001)):
        (run / stage).mkdir(parents=True)
        q = np.linspace(np.zeros(7), np.full(7, 0.1), n)
        np.savez(run / stage / "log.npz", t_s=np.arange(n) * 1e-3, q_rad=q)
    art = load_run(run, fps=20)
    assert art.motion_source == "the approach/insert joint logs"
    # 3 s + 2 s of 1 kHz logs at 20 fps, each log ending on its last sample.
    assert len(art.q) == 61 + 41
    np.testing.assert_array_equal(art.q[-1], np.full(7, 0.1))
    assert np.all(np.diff(art.t_s) > 0) and abs(art.t_s[-1] - (3.0 + 2.0)) < 0.1
    assert set(art.tip_paths) == {"approach", "insert"}
