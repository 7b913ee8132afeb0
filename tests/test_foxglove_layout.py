"""The shipped Foxglove layout: current with its generator, and every topic it names is one the
recording writes (so that no panel of it stays empty)."""

from __future__ import annotations

import json
import re

import pytest

pytest.importorskip("foxglove")

from peghole_cli.recording import foxglove as fx  # noqa: E402
from peghole_cli.recording.schemas import TOPICS  # noqa: E402
from peghole_cli.viz.foxglove_layout import layout_json, shipped_layout_path  # noqa: E402


@pytest.mark.parametrize("kind", ["classic", "sdk"])
def test_shipped_layout_is_the_generated_one(kind):
    assert shipped_layout_path(kind).read_text() == layout_json(kind), (
        "regenerate them: see peghole_cli/viz/foxglove_layout.py")


def test_classic_form_holds_every_panel_of_the_sdk_form_once():
    classic = json.loads(shipped_layout_path("classic").read_text())
    sdk = json.loads(shipped_layout_path("sdk").read_text())
    ids = set(classic["configById"])
    placed = []

    def walk(node):
        if isinstance(node, str):
            placed.append(node)
            if node.startswith("Tab!"):
                for tab in classic["configById"][node]["tabs"]:
                    walk(tab["layout"])
        else:
            assert 0 < node["splitPercentage"] < 100
            walk(node["first"])
            walk(node["second"])

    walk(classic["layout"])
    assert sorted(placed) == sorted(ids)
    n_sdk = json.dumps(sdk).count('"type": "panel"')
    assert len([i for i in ids if not i.startswith("Tab!")]) == n_sdk
    assert sum(i.startswith("3D!") for i in ids) == 1
    titles = {c.get("foxglovePanelTitle") for c in classic["configById"].values()}
    assert "Fig. 9: peg alignment error sigma1 (eq. 6)" in titles


def _strings(obj):
    if isinstance(obj, dict):
        for k, v in obj.items():
            yield k
            yield from _strings(v)
    elif isinstance(obj, list):
        for v in obj:
            yield from _strings(v)
    elif isinstance(obj, str):
        yield obj


def test_layout_has_the_papers_plots_the_images_and_the_3d_panel():
    doc = json.loads(shipped_layout_path("sdk").read_text())
    panels = []

    def walk(node):
        if isinstance(node, dict):
            if node.get("type") == "panel":
                panels.append(node)
            for v in node.values():
                walk(v)
        elif isinstance(node, list):
            for v in node:
                walk(v)

    walk(doc)
    kinds = [p["panelType"] for p in panels]
    assert kinds.count("ThreeDee") == 1 and kinds.count("Image") == 2 and kinds.count("Plot") >= 8
    images = {p["config"]["imageMode"]["imageTopic"] for p in panels if p["panelType"] == "Image"}
    assert images == {"/camera/left/image", "/camera/right/image"}
    three_d = next(p for p in panels if p["panelType"] == "ThreeDee")["config"]["topics"]
    assert {"/reconstruct/merged/cloud", "/localize/holes", "/robot/model"} <= set(three_d)
    paths = [s for s in _strings(doc) if s.startswith("/") and "." in s]
    fields = {p.split(".")[0]: set() for p in paths}
    for p in paths:
        fields[p.split(".")[0]].add(re.sub(r"\[\d+\]$", "", p.split(".", 1)[1]))
    assert {"h_filtered", "e_d_r", "sigma1"} <= fields["/control/insert"]  # Fig. 7, 8, 9
    assert "sigma1" in fields["/control/approach"]
    assert {"q", "tau_J", "dq_d"} <= fields["/robot/signals"]
    for topic, names in fields.items():
        schema = fx.json_schema_for(topic)
        assert schema is not None, topic
        assert names <= set(schema["properties"]), (topic, names - set(schema["properties"]))


@pytest.mark.parametrize("kind", ["classic", "sdk"])
def test_every_topic_the_layout_names_is_recorded(kind):
    doc = json.loads(shipped_layout_path(kind).read_text())
    named = {s.split(".")[0] for s in _strings(doc) if s.startswith("/") and " " not in s}
    for topic in named:
        known = (topic in TOPICS or fx.json_schema_for(topic) is not None
                 or fx.protobuf_type_for(topic) is not None)
        assert known, topic


@pytest.mark.slow
def test_shipped_robot_display_meshes_are_current():
    """The coarse Panda meshes shipped for /robot/model are what the URDF's visual meshes give
    now (regenerate: .venv/bin/python -m peghole_cli.viz.foxglove_scene)."""
    import numpy as np

    from peghole_cli.config import Config
    from peghole_cli.viz.foxglove_scene import _robot_display, robot_display_meshes
    from peghole_cli.viz.robot import robot_visual

    rv = robot_visual(Config())
    fresh = robot_display_meshes(rv.names, rv.meshes())
    shipped = _robot_display(Config())
    assert list(shipped) == list(fresh) == rv.names
    for name in rv.names:
        for a, b in zip(shipped[name], fresh[name]):
            assert np.array_equal(a, b), name
        V, F, _ = shipped[name]
        assert len(F) and F.max() < len(V)
    from peghole_cli.viz.foxglove_scene import robot_asset_path, visual_mounts

    joints, placements = visual_mounts(rv)
    with np.load(robot_asset_path()) as z:
        assert list(z["joints"]) == joints and np.array_equal(z["placements"], placements)


@pytest.mark.slow
def test_shipped_mounts_place_the_visuals_where_pinocchio_does():
    import numpy as np

    from peghole_cli.config import Config
    from peghole_cli.viz.foxglove_scene import VisualPlacer, robot_links
    from peghole_cli.viz.robot import robot_visual

    cfg = Config()
    links = robot_links(cfg)
    assert isinstance(links, VisualPlacer)  # the shipped mounts describe the configured robot
    rv = robot_visual(cfg)
    rng = np.random.default_rng(3)
    for _ in range(5):
        q = np.asarray(cfg.robot.q_home_rad) + rng.normal(0.0, 0.5, 7)
        ours, theirs = links(q), list(zip(rv.names, rv.placements(q)))
        assert [n for n, _ in ours] == [n for n, _ in theirs]
        for (_, a), (_, b) in zip(ours, theirs):
            np.testing.assert_allclose(a, b, atol=1e-12)
