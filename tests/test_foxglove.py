"""Foxglove's view of a recording (issue 23), checked by independent readers.

A fresh recording is made cheaply: the MuJoCo backend with small images, wrapped by the real
recorder and the session's Foxglove scene, runs the real approach and insert stages (hole frames
from the ground truth) after a localize and a reconstruct stage end whose artefacts are made here
on the true workpiece surface.  It is then read back with the `mcap` package and Foxglove's
published protobuf classes (``foxglove-schemas-protobuf``, not the SDK that wrote it, not
peghole's code), and, where node is installed, with the TypeScript reference reader
(``@mcap/core``) with protobufjs decoding each message by the schema the file carries.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import tempfile
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("mujoco")
pytest.importorskip("foxglove")
pb = pytest.importorskip("foxglove_schemas_protobuf")

from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms  # noqa: E402
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud  # noqa: E402
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate  # noqa: E402
from mcap.reader import make_reader  # noqa: E402

HERE = Path(__file__).parent


def _surface_artefacts(root: Path, gt, cfg) -> None:
    """reconstruct/ artefacts on the true top surface, in the base frame (identity transforms)."""
    from peghole_cli.dic.ply import write_ply
    from peghole_cli.scene.workpiece import hole_positions, make_profile, top_mesh

    wc = cfg.scene.workpiece
    prof = make_profile(wc)
    V, F, _ = top_mesh(prof, hole_positions(wc, prof), wc.width_m)
    n = len(V) // 2
    u = np.linspace(0.0, 1.0, 40)
    rows = [V[:n] * (1 - a) + V[n:] * a for a in u]  # strips across the width
    P = np.concatenate(rows) @ gt.T_base_workpiece[:3, :3].T + gt.T_base_workpiece[:3, 3]
    i = np.arange(n - 1)
    faces = np.concatenate([np.column_stack([r * n + i, r * n + i + 1, (r + 1) * n + i])
                            for r in range(len(u) - 1)])
    rec = root / "reconstruct"
    rec.mkdir(parents=True)
    zn = np.full(len(P), 0.99, dtype=np.float32)
    cols = {"x": P[:, 0], "y": P[:, 1], "z": P[:, 2], "zncc": zn}
    write_ply(rec / "view_00.ply", cols)
    write_ply(rec / "merged.ply", cols)
    write_ply(rec / "mesh.ply", {"x": P[:, 0], "y": P[:, 1], "z": P[:, 2]}, faces)
    (rec / "transforms.json").write_text(json.dumps({"T_base_camera0": np.eye(4).tolist(),
                                                     "T_cam0_camk": [np.eye(4).tolist()]}))


def make_recording(root: Path) -> Path:
    from backends.mujoco.backend import MujocoBackend
    from peghole_cli.recording.mcap_io import RecordingWriter
    from peghole_cli.recording.recorder import RecordingBackend
    from peghole_cli.stages import approach, insert
    from peghole_cli.stages.context import Progress, StageContext
    from peghole_cli.viz.foxglove_scene import FoxgloveScene
    from tests.backend_contract import contract_config
    from tests.test_stage_approach_insert import holes_doc

    cfg = contract_config(3)
    root.mkdir(parents=True, exist_ok=True)
    path = root / "recording.mcap"
    inner = MujocoBackend(cfg)
    try:
        with RecordingWriter(path) as w:
            b = RecordingBackend(inner, w)
            scene = FoxgloveScene(w, cfg, root)
            scene.attach(b)
            gt = b.ground_truth()
            _surface_artefacts(root, gt, cfg)
            scene.stage_end("reconstruct", b.clock.time_ns)
            (root / "localize").mkdir()
            (root / "localize" / "holes.json").write_text(json.dumps(holes_doc(gt, 0)))
            scene.stage_end("localize", b.clock.time_ns)
            dirs = {"localize": root / "localize", "approach": root / "approach"}
            for mod in (approach, insert):
                name = mod.__name__.rsplit(".", 1)[1]
                (root / name).mkdir()
                mod.run(StageContext(name, cfg, root / name, dirs, lambda: b,
                                     Progress(quiet=True)))
    finally:
        inner.close()
    return path


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    return make_recording(tmp_path_factory.mktemp("fox") / "run")


def read_all(path: Path):
    """(schemas by channel topic, messages by topic) with the `mcap` reader alone."""
    with open(path, "rb") as fh:
        r = make_reader(fh)
        by_topic = defaultdict(list)
        info = {}
        for schema, channel, msg in r.iter_messages(log_time_order=True):
            assert schema is not None, channel.topic
            info[channel.topic] = (channel.message_encoding, schema.name, schema.encoding)
            by_topic[channel.topic].append((msg.log_time, msg.data))
    return info, by_topic


def motion_windows(by_topic) -> list[tuple[int, int]]:
    ev = [(t, json.loads(d)["event"]) for t, d in by_topic["/robot/event"]]
    starts = [t for t, e in ev if e == "motion_start"]
    ends = [t for t, e in ev if e in ("motion_end", "control_exception")]
    return list(zip(starts, ends))


@pytest.mark.slow
def test_foxglove_topics_have_foxglove_schemas(recording):
    info, by_topic = read_all(recording)
    kinds = defaultdict(set)
    for topic, (menc, sname, senc) in info.items():
        kinds[sname].add(topic)
        if menc == "protobuf":
            assert senc == "protobuf", topic
    assert kinds["foxglove.FrameTransforms"] == {"/tf"}
    assert "/reconstruct/merged/cloud" in kinds["foxglove.PointCloud"]
    assert "/reconstruct/view_00/cloud" in kinds["foxglove.PointCloud"]
    assert {"/reconstruct/mesh", "/localize/holes", "/truth/scene", "/robot/model"} <= \
        kinds["foxglove.SceneUpdate"]
    assert info["/robot/signals"][0] == "json" and info["/robot/signals"][2] == "jsonschema"
    assert info["/robot/control"][0] == "peghole.control-block/1"  # the bit-exact channel stays


@pytest.mark.slow
def test_robot_state_is_decodable_at_100_hz_while_moving(recording):
    _, by_topic = read_all(recording)
    windows = motion_windows(by_topic)
    assert len(windows) == 2  # approach, insert
    for topic in ("/robot/signals", "/tf"):
        times = np.array([t for t, _ in by_topic[topic]])
        for t0, t1 in windows:
            inside = times[(times >= t0) & (times <= t1)]
            rate = (len(inside) - 1) / ((inside[-1] - inside[0]) * 1e-9)
            assert rate >= 100.0 - 1e-6, (topic, rate)
            assert np.diff(inside).max() <= 10_000_000  # never a gap longer than 10 periods
    m = json.loads(by_topic["/robot/signals"][5][1])
    for key in ("q", "dq", "tau_J", "dq_d"):
        assert len(m[key]) == 7 and all(np.isfinite(m[key])), key
    stamp_ns = m["timestamp"]["sec"] * 10**9 + m["timestamp"]["nsec"]
    assert stamp_ns == by_topic["/robot/signals"][5][0]


@pytest.mark.slow
def test_signals_match_the_bit_exact_blocks(recording):
    """The decimated channels carry the recorded states (to their 7 significant digits)."""
    from peghole_cli.recording.mcap_io import iter_control_periods

    exact = {int(s.time_ns): (s, c) for s, c in iter_control_periods(recording)}
    _, by_topic = read_all(recording)
    for t, data in by_topic["/robot/signals"][::37]:
        s, c = exact[t]
        m = json.loads(data)
        np.testing.assert_allclose(m["q"], s.q, rtol=0, atol=5.1e-6)
        np.testing.assert_allclose(m["tau_J"], s.tau_J, rtol=0, atol=5.1e-4)
        np.testing.assert_allclose(m["dq_d"], s.dq_d, rtol=0, atol=5.1e-6)
    # /tf's base -> flange is the recorded O_T_EE (on its 2^-20 grid)
    from scipy.spatial.transform import Rotation

    motion = [(t, FrameTransforms.FromString(d)) for t, d in by_topic["/tf"]]
    motion = [(t, m) for t, m in motion if any(x.child_frame_id == "flange" for x in m.transforms)]
    assert len(motion) > 1000
    with_links = [m for _, m in motion if any(x.child_frame_id == "panda_link7_0"
                                              for x in m.transforms)]
    assert len(motion) / 5 <= len(with_links) <= len(motion) / 5 + 4  # 20 Hz, + each motion's end
    for t, msg in motion[::53]:
        tf = {(x.parent_frame_id, x.child_frame_id): x for x in msg.transforms}
        f = tf[("base", "flange")]
        T = exact[t][0].O_T_EE
        np.testing.assert_allclose([f.translation.x, f.translation.y, f.translation.z],
                                   T[:3, 3], atol=1e-6)
        q = [f.rotation.x, f.rotation.y, f.rotation.z, f.rotation.w]
        np.testing.assert_allclose(Rotation.from_quat(q).as_matrix(), T[:3, :3], atol=1e-5)
        assert f.timestamp.seconds * 10**9 + f.timestamp.nanos == t
        for pair in (("flange", "camera_left"), ("camera_left", "camera_right"),
                     ("flange", "peg_tip"), ("flange", "true/camera_left"),
                     ("flange", "true/peg_tip")):
            assert pair in tf, pair


@pytest.mark.slow
def test_controller_channels_give_the_papers_figures(recording):
    _, by_topic = read_all(recording)
    ins = [json.loads(d) for _, d in by_topic["/control/insert"]]
    app = [json.loads(d) for _, d in by_topic["/control/approach"]]
    assert len(ins) > 100 and len(app) > 100
    for m in ins[::50]:
        for key in ("h_hat", "h_filtered", "h_dead_zone", "x", "x_d", "x_r", "e_d_r"):
            assert len(m[key]) == 6, key
        np.testing.assert_allclose(m["e_d_r"], np.subtract(m["x_d"], m["x_r"]), atol=2e-6)
        assert 0.0 <= m["sigma1"] < 1e-3
    # the approach moves the tip by centimetres and ends aligned (Fig. 9) on its path
    assert app[-1]["sigma1"] < 1e-5
    assert np.linalg.norm(np.subtract(app[-1]["p_tip_m"], app[0]["p_tip_m"])) > 0.01
    assert np.linalg.norm(app[-1]["position_error_m"]) < 1e-4
    np.testing.assert_allclose(app[-1]["position_error_m"],
                               np.subtract(app[-1]["p_d_m"], app[-1]["p_tip_m"]), atol=2e-6)
    # the insertion's contact shows in the filtered wrench: Fig. 7
    fz = np.array([m["h_filtered"][2] for m in ins])
    assert np.abs(fz).max() > 0.5


@pytest.mark.slow
def test_scene_messages_decode_with_foxglove_published_schemas(recording):
    _, by_topic = read_all(recording)
    cloud = PointCloud.FromString(by_topic["/reconstruct/merged/cloud"][0][1])
    names = [f.name for f in cloud.fields]
    assert names[:3] == ["x", "y", "z"] and cloud.frame_id == "base"
    pts = np.frombuffer(cloud.data, dtype="<f4").reshape(-1, cloud.point_stride // 4)[:, :3]
    assert len(pts) > 500
    # on the true workpiece: within the sheet's extent around its true origin
    from backends.mujoco.backend import MujocoBackend  # noqa: F401 (the world of the fixture)

    gt_msgs = [json.loads(d) for _, d in by_topic["/ground_truth"]]
    T_w = np.array(gt_msgs[0]["T_base_workpiece"]).reshape(4, 4)
    assert np.linalg.norm(pts - T_w[:3, 3], axis=1).max() < 0.2
    holes = SceneUpdate.FromString(by_topic["/localize/holes"][0][1])
    assert len(holes.entities) == 4
    assert all(len(e.arrows) == 3 for e in holes.entities)
    truth = SceneUpdate.FromString(by_topic["/truth/scene"][0][1])
    assert any(e.frame_id == "true/workpiece" and e.triangles for e in truth.entities)
    robot = SceneUpdate.FromString(by_topic["/robot/model"][0][1])
    assert len(robot.entities) == 11 and all(e.frame_locked for e in robot.entities)
    tri = robot.entities[1].triangles[0]
    assert len(tri.indices) % 3 == 0 and max(tri.indices) < len(tri.points)
    mesh = SceneUpdate.FromString(by_topic["/reconstruct/mesh"][0][1])
    assert mesh.entities[0].triangles[0].indices


@pytest.mark.slow
def test_same_world_gives_a_byte_identical_recording(recording, tmp_path):
    again = make_recording(tmp_path / "run")
    assert again.read_bytes() == recording.read_bytes()


@pytest.mark.slow
def test_first_difference_finds_a_changed_sample(recording):
    from peghole_cli.recording.foxglove import first_difference
    from peghole_cli.recording.mcap_io import RecordedMessage, iter_messages

    msgs = list(iter_messages(recording))
    assert first_difference(msgs, msgs) is None
    i = next(k for k, m in enumerate(msgs) if m.topic == "/tf") + 40
    while msgs[i].topic != "/tf":
        i += 1
    tampered = list(msgs)
    d = FrameTransforms.FromString(msgs[i].data)
    d.transforms[0].translation.x += 1e-3
    tampered[i] = RecordedMessage(msgs[i].topic, msgs[i].schema, msgs[i].log_time_ns,
                                  msgs[i].sequence, d.SerializeToString())
    diff = first_difference(msgs, tampered)
    assert diff is not None and diff.topic == "/tf" and diff.time_ns == msgs[i].log_time_ns
    a = diff.recorded["transforms"][0]["translation"]["x"]
    b = diff.replayed["transforms"][0]["translation"]["x"]
    assert b == pytest.approx(a + 1e-3)
    # a message missing on one side
    diff = first_difference(msgs, [m for m in msgs if m.topic != "/control/insert"])
    assert diff.topic == "/control/insert" and diff.replayed is None


NODE_READER = HERE / "foxglove_reader.mjs"
NODE_PACKAGES = ("@mcap/core@2.2.2", "protobufjs@8.8.1", "fzstd@0.1.1")
"""Installed by the test into a temporary folder (never into the repository)."""


@pytest.mark.slow
def test_typescript_reference_reader(recording, tmp_path_factory):
    """@mcap/core (the TypeScript reference reader) and protobufjs with the schema in the file."""
    node, npm = shutil.which("node"), shutil.which("npm")
    if node is None or npm is None:
        pytest.skip("node/npm not installed: the TypeScript reader check needs them")
    cache = Path(os.environ.get("PEGHOLE_NODE_CACHE",
                                Path(tempfile.gettempdir()) / "peghole-foxglove-node"))
    pkgs = list(NODE_PACKAGES)
    stamp = cache / ("installed-" + "-".join(p.replace("/", "_") for p in pkgs))
    if not stamp.exists():
        cache.mkdir(parents=True, exist_ok=True)
        r = subprocess.run([npm, "install", "--no-save", "--no-audit", "--no-fund",
                            "--prefix", str(cache), *pkgs], capture_output=True, text=True,
                           timeout=300)
        if r.returncode != 0:
            pytest.skip(f"npm install failed (offline?): {r.stderr.strip().splitlines()[-1:]}")
        stamp.touch()
    shutil.copy(NODE_READER, cache / NODE_READER.name)
    r = subprocess.run([node, str(cache / NODE_READER.name), str(recording)], capture_output=True,
                       text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    out = json.loads(r.stdout)
    assert out["schemas"]["/tf"] == "foxglove.FrameTransforms"
    assert out["schemas"]["/reconstruct/merged/cloud"] == "foxglove.PointCloud"
    assert out["schemas"]["/localize/holes"] == "foxglove.SceneUpdate"
    assert out["counts"]["/robot/signals"] > 500
    assert out["tf_pairs"] >= 6 and out["cloud_points"] > 500 and out["hole_entities"] == 4
    assert out["tf_flange"] == out["counts"]["/robot/signals"]  # one per sampled period
    assert out["signals_q_len"] == 7
