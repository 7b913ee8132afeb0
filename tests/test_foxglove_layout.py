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


def test_shipped_layout_is_the_generated_one():
    shipped = shipped_layout_path().read_text()
    assert shipped == layout_json(), (
        "regenerate: .venv/bin/python -m peghole_cli.viz.foxglove_layout > "
        "peghole_cli/assets/foxglove/peghole.layout.json")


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
    doc = json.loads(shipped_layout_path().read_text())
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


def test_every_topic_the_layout_names_is_recorded():
    doc = json.loads(shipped_layout_path().read_text())
    named = {s.split(".")[0] for s in _strings(doc) if s.startswith("/") and " " not in s}
    for topic in named:
        known = (topic in TOPICS or fx.json_schema_for(topic) is not None
                 or fx.protobuf_type_for(topic) is not None)
        assert known, topic
