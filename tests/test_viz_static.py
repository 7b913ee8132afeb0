"""`peghole viz --static`: a self-contained page that headless Chromium renders into a picture that
holds the robot and the point clouds (counted by their colours)."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from peghole_cli.cli import main
from peghole_cli.viz.elements import VIEW_COLORS
from peghole_cli.viz.screenshot import find_chromium, screenshot
from tests.test_viz_artefacts import make_run_dir


@pytest.fixture(scope="module")
def pages(tmp_path_factory):
    """The static page of the synthetic run, and of the same run without its reconstruct/."""
    root = tmp_path_factory.mktemp("vizstatic")
    run = make_run_dir(root)
    bare = Path(shutil.copytree(run, root / "bare"))
    shutil.rmtree(bare / "reconstruct")
    out = {}
    for name, d in (("full", run), ("bare", bare)):
        html = root / f"{name}.html"
        assert main(["viz", str(d), "--static", str(html)]) == 0
        out[name] = html
    return out


def test_static_page_is_self_contained(pages):
    text = pages["full"].read_text()
    assert not re.search(r"<script[^>]+src=|<link[^>]+href=", text), "the page must load nothing"
    assert "MeshCat.Viewer" in text and "viewer.controls.target.set(" in text
    n_full = len(re.findall(r'^"[A-Za-z0-9+/=]+"', text, flags=re.M))
    n_bare = len(re.findall(r'^"[A-Za-z0-9+/=]+"', pages["bare"].read_text(), flags=re.M))
    assert n_full == n_bare + 6  # two view clouds, the merged cloud, the mesh, their visibility


def _classes(png: Path) -> dict[str, int]:
    from PIL import Image

    a = np.asarray(Image.open(png).convert("RGB")).astype(int)
    r, g, b = a[..., 0], a[..., 1], a[..., 2]
    spread = a.max(axis=-1) - a.min(axis=-1)
    assert np.allclose(VIEW_COLORS[0], [1.0, 0.5, 0.0]) and np.allclose(VIEW_COLORS[1],
                                                                        [0.0, 0.85, 1.0])
    return {
        # view_00 orange (255, 128, 0): g/r near 1/2 keeps out the red and yellow lines' edges
        "orange": int(((r > 180) & (g > 0.5 * r) & (g < 0.75 * r) & (b < 0.35 * r)).sum()),
        "cyan": int(((r < 90) & (g > 150) & (b > 180) & (b - r > 100)).sum()),  # view_01
        "robot": int(((r > 185) & (g > 185) & (b > 185) & (spread < 25)).sum()),  # white links
        "colours": len(np.unique(a.reshape(-1, 3) // 8, axis=0)),
    }


def test_static_page_renders_robot_and_clouds(pages, tmp_path):
    if find_chromium() is None:
        pytest.skip("chromium is not installed (make test installs Debian's chromium)")
    full = _classes(screenshot(pages["full"], tmp_path / "full.png"))
    bare = _classes(screenshot(pages["bare"], tmp_path / "bare.png"))
    # Not blank: a 3-D scene has many shades; the robot's white links cover a good part of it.
    assert full["colours"] > 200, full
    assert full["robot"] > 5000 and bare["robot"] > 5000, (full, bare)
    # The cloud colours come from the clouds: present with them, (almost) absent without.
    assert full["orange"] > 300 and full["cyan"] > 300, full
    assert bare["orange"] < 30 and bare["cyan"] < 30, bare
