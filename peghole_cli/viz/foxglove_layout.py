"""The Foxglove layout shipped with peghole, built with the SDK's layout types.

``peghole_cli/assets/foxglove/peghole.layout.json`` is `layout_json()` (the form Foxglove's
*Import from file* reads), ``peghole.sdk-layout.json`` the SDK's own form; regenerate them with

    cd peghole_cli/assets/foxglove
    ../../../.venv/bin/python -m peghole_cli.viz.foxglove_layout > peghole.layout.json
    ../../../.venv/bin/python -m peghole_cli.viz.foxglove_layout sdk > peghole.sdk-layout.json

(tests/test_foxglove_layout.py checks the shipped file is current).  Left: the 3D scene (robot,
clouds, mesh, estimated and true holes, frames) over the two IR images with the detections.
Right, one tab each: the paper's Fig. 7 (filtered wrench of the observer), Fig. 8 (x_d - x_r),
Fig. 9 (sigma1 through the approach and the insertion), and the joints.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

AXES = ("x", "y", "z")
CLASSIC_TYPES = {"ThreeDee": "3D"}
"""Panel types whose id in the classic layout form differs from the SDK's name."""
COLORS = ("#e6194b", "#3cb44b", "#4363d8")


def _series(topic: str, field: str, index: int | None, label: str, color: str | None = None):
    import foxglove.layouts as fl

    path = f"{topic}.{field}" + ("" if index is None else f"[{index}]")
    return fl.PlotSeries(value=path, label=label, color=color, timestamp_method="receiveTime")


def _plot(title: str, series, y_label: str):
    import foxglove.layouts as fl

    return fl.PlotPanel(title=title, config=fl.PlotConfig(paths=list(series), show_legend=True,
                                                         legend_display="top",
                                                         y_axis_label=y_label))


def _column(*panels):
    import foxglove.layouts as fl

    return fl.SplitContainer(direction="column",
                             items=[fl.SplitItem(proportion=1, content=p) for p in panels])


def _six(topic: str, field: str, title: str, units: tuple[str, str], names=("f", "m")):
    lin = [_series(topic, field, i, f"{names[0]}{a}", c) for i, (a, c) in
           enumerate(zip(AXES, COLORS))]
    ang = [_series(topic, field, 3 + i, f"{names[1]}{a}", c) for i, (a, c) in
           enumerate(zip(AXES, COLORS))]
    return _column(_plot(f"{title} (a)", lin, units[0]), _plot(f"{title} (b)", ang, units[1]))


def three_d():
    import foxglove.layouts as fl

    cloud = fl.BaseRendererPointCloudTopicSettings
    scene = fl.BaseRendererSceneUpdateTopicSettings
    topics: dict[str, fl.BaseRendererTopicSettings] = {
        "/reconstruct/merged/cloud": cloud(visible=True, point_size=3.0, color_mode="colormap",
                                           color_field="z", color_map="turbo"),
        **{f"/reconstruct/view_{k:02d}/cloud": cloud(visible=False, point_size=2.0)
           for k in range(4)},
        "/reconstruct/mesh": scene(visible=False),
        "/localize/holes": scene(visible=True),
        "/truth/scene": scene(visible=True),
        "/robot/model": scene(visible=True),
    }
    return fl.ThreeDeePanel(title="3D: robot, clouds, holes", config=fl.ThreeDeeConfig(
        follow_tf="base", topics=topics,
        camera_state=fl.ThreeDeeCameraState(distance=1.6, perspective=True, phi=55.0,
                                            theta_offset=135.0, target=(0.45, 0.0, 0.1)),
        scene=fl.BaseRendererSceneSettings(transforms=fl.BaseRendererTransforms(
            show_label=False, axis_size=0.03))))


def image(side: str):
    import foxglove.layouts as fl

    return fl.ImagePanel(title=f"IR {side} + detections", config=fl.ImageConfig(
        image_mode=fl.ImageModeConfig(
            image_topic=f"/camera/{side}/image", calibration_topic=f"/camera/{side}/calibration",
            annotations={f"/camera/{side}/detections": fl.ImageAnnotationSettings(visible=True)},
            synchronize=False)))


def layout():
    import foxglove.layouts as fl

    ins, app = "/control/insert", "/control/approach"
    fig9 = _plot("Fig. 9: peg alignment error sigma1 (eq. 6)",
                 [_series(app, "sigma1", None, "approach", COLORS[0]),
                  _series(ins, "sigma1", None, "insertion", COLORS[2])], "sigma1")
    joints = _column(
        _plot("joint positions q", [_series("/robot/signals", "q", i, f"q{i + 1}")
                                    for i in range(7)], "rad"),
        _plot("measured torques tau_J", [_series("/robot/signals", "tau_J", i, f"tau{i + 1}")
                                        for i in range(7)], "N m"),
        _plot("commanded velocities dq_d", [_series("/robot/signals", "dq_d", i, f"dq{i + 1}")
                                           for i in range(7)], "rad/s"))
    tabs = fl.TabContainer(selected_tab_index=0, tabs=[
        fl.TabItem(title="Fig. 7 wrench", content=_six(
            ins, "h_filtered", "Fig. 7: filtered estimated wrench", ("N", "N m"))),
        fl.TabItem(title="Fig. 8 x_d - x_r", content=_six(
            ins, "e_d_r", "Fig. 8: desired - reference pose", ("m", "rad"), ("p", "phi"))),
        fl.TabItem(title="Fig. 9 sigma1", content=fig9),
        fl.TabItem(title="raw wrench", content=_six(
            ins, "h_hat", "observer wrench h_hat (eq. 12)", ("N", "N m"))),
        fl.TabItem(title="joints", content=joints),
    ])
    left = fl.SplitContainer(direction="column", items=[
        fl.SplitItem(proportion=2, content=three_d()),
        fl.SplitItem(proportion=1, content=fl.SplitContainer(direction="row", items=[
            fl.SplitItem(proportion=1, content=image("left")),
            fl.SplitItem(proportion=1, content=image("right"))]))])
    return fl.Layout(content=fl.SplitContainer(direction="row", items=[
        fl.SplitItem(proportion=3, content=left), fl.SplitItem(proportion=2, content=tabs)]))


def sdk_layout() -> dict:
    """The layout in the SDK's own (``version: 1``) form."""
    import json

    return json.loads(layout().to_json())


def classic_layout(sdk: dict) -> dict:
    """The same layout in the form Foxglove's *Import from file* has always read: panels by id
    (``Type!n``) in ``configById`` and a binary split tree (``first``/``second``/``direction``/
    ``splitPercentage``); a tab container is a ``Tab`` panel whose tabs hold their own trees."""
    config_by_id: dict = {}
    counter = [0]

    def panel_id(kind: str) -> str:
        counter[0] += 1
        return f"{kind}!peghole{counter[0]}"

    def tree(node: dict):
        kind = node.get("type")
        if kind == "panel":
            pid = panel_id(CLASSIC_TYPES.get(node["panelType"], node["panelType"]))
            cfg = dict(node.get("config", {}))
            if node.get("title"):
                cfg["foxglovePanelTitle"] = node["title"]
            config_by_id[pid] = cfg
            return pid
        if kind == "split":
            return split(node["direction"], node["items"])
        if kind == "tabs":
            pid = panel_id("Tab")
            config_by_id[pid] = {
                "activeTabIdx": node.get("selectedTabIndex", 0),
                "tabs": [{"title": t["title"], "layout": tree(t["content"])}
                         for t in node["tabs"]]}
            return pid
        raise ValueError(f"unknown layout node {kind!r}")

    def split(direction: str, items: list):
        if len(items) == 1:
            return tree(items[0]["content"])
        first, rest = items[0], items[1:]
        total = sum(float(i.get("proportion", 1)) for i in items)
        return {"direction": direction, "first": tree(first["content"]),
                "second": split(direction, rest),
                "splitPercentage": round(100.0 * float(first.get("proportion", 1)) / total, 3)}

    return {"configById": config_by_id, "globalVariables": sdk.get("variables") or {},
            "userNodes": {}, "playbackConfig": {"speed": 1.0}, "layout": tree(sdk["content"])}


def layout_json(kind: str = "classic") -> str:
    """``classic``: for *Import from file*; ``sdk``: the SDK's form."""
    import json

    sdk = sdk_layout()
    doc = classic_layout(sdk) if kind == "classic" else sdk
    return json.dumps(doc, indent=2, sort_keys=True) + "\n"


def shipped_layout_path(kind: str = "classic") -> Path:
    name = "peghole.layout.json" if kind == "classic" else "peghole.sdk-layout.json"
    return Path(str(resources.files("peghole_cli") / "assets" / "foxglove" / name))


if __name__ == "__main__":
    import sys

    print(layout_json(sys.argv[1] if len(sys.argv) > 1 else "classic"), end="")
