"""A synthetic run folder for the reconstruct and localize stages: a speckled plane with two
through-holes rendered by the nominal pinhole rig from two views (`peghole_cli.dic.synth`),
written as the calibrate, scan and detect stages write theirs.  The detections are the true
hole circles' boxes with the detector's own sub-pixel centroid (`vision.hole_centre`), i.e. the
detect stage with a perfect CNN.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from peghole_cli.config import Config
from peghole_cli.dic import synth
from peghole_cli.recording.codec import to_jsonable
from peghole_cli.stages.context import Progress, StageContext
from peghole_cli.vision.hole_centre import hole_centre

W, H, F_PX, BASELINE_M = 640, 480, 640.0, 0.05
HOLE_RADIUS_M = 0.0062
STAGE_INPUTS = {"reconstruct": ("calibrate", "scan", "detect"),
                "localize": ("calibrate", "scan", "detect", "reconstruct")}


def rot(axis, deg):
    a = np.radians(deg)
    return cv2.Rodrigues(np.asarray(axis, float) * a)[0]


def pose(R, p):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = p
    return T


@dataclass(frozen=True)
class HoledPlane:
    """A `synth.Plane` with circular through-holes (rays through them hit nothing: black)."""

    plane: synth.Plane
    holes_s: np.ndarray  # (n, 2) texture coordinates (metres) of the hole centres
    radius_m: float

    def intersect(self, o, d):
        t, s1, s2 = self.plane.intersect(o, d)
        inside = np.zeros(np.shape(t), bool)
        for h in self.holes_s:
            inside |= (s1 - h[0]) ** 2 + (s2 - h[1]) ** 2 < self.radius_m**2
        return np.where(inside, np.nan, t), s1, s2

    def centre(self, k: int) -> np.ndarray:
        e2 = np.cross(self.plane.normal, self.plane.e1)
        return self.plane.point + self.holes_s[k, 0] * self.plane.e1 + self.holes_s[k, 1] * e2


@dataclass(frozen=True)
class SynthRun:
    root: Path
    surface: HoledPlane
    T_base_cams: list
    T_flange_camera: np.ndarray

    def hole_centres_base(self) -> np.ndarray:
        return np.array([self.surface.centre(k) for k in range(len(self.surface.holes_s))])


def scene():
    n = rot([1, 0, 0], 12.0) @ [0.0, 0.0, 1.0]  # outward (up), tilted 12° about base x
    e1 = np.array([1.0, 0.0, 0.0])
    plane = synth.Plane(np.array([0.55, 0.0, 0.05]), n, e1, (0.12, 0.09))
    surf = HoledPlane(plane, np.array([[-0.035, -0.01], [0.04, 0.02]]), HOLE_RADIUS_M)
    down = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])  # optical frame looking down
    T0 = pose(down, plane.point + [-0.025, 0.0, 0.30])
    T1 = pose(rot([0, 1, 0], -6.0) @ rot([1, 0, 0], 4.0) @ down, plane.point + [0.02, 0.01, 0.295])
    X = pose(rot([0, 0, 1], 45.0), np.array([0.035, -0.035, 0.07]))
    return surf, [T0, T1], X


def project(T_base_cam, K, p_base):
    pc = (p_base - T_base_cam[:3, 3]) @ T_base_cam[:3, :3]
    return pc[:, :2] / pc[:, 2:3] @ K[:2, :2].T + K[:2, 2]


def build(root: Path) -> SynthRun:
    surf, T_cams, X = scene()
    rig = synth.d435_like_rig(W, H, F_PX, BASELINE_M)
    K = rig.left.K
    pat = synth.make_pattern((-150, -120, 150, 120), radius=1.0, edge_sigma=0.3, black=20,
                             white=230, seed=7)
    for d in ("calibrate", "scan", "detect"):
        (root / d).mkdir(parents=True, exist_ok=True)
    calib = {"image_size_px": [W, H], "left": {"K": K, "dist": np.zeros(5)},
             "right": {"K": K, "dist": np.zeros(5)}, "R_right_left": np.eye(3),
             "T_right_left_m": [-BASELINE_M, 0.0, 0.0], "T_flange_camera": X}
    write_json(root / "calibrate" / "calibration.json", calib)
    views, records = [], []
    th = np.linspace(0, 2 * np.pi, 90, endpoint=False)
    for k, T in enumerate(T_cams):
        T_right = T @ pose(np.eye(3), [BASELINE_M, 0.0, 0.0])
        names = {}
        for side, Tc, seed in (("left", T, 10 * k), ("right", T_right, 10 * k + 1)):
            img = synth.render_view(surf, pat, rig.left, Tc, seed=seed, noise_sigma=2.0)
            names[side] = f"view_{k:02d}_{side}.png"
            cv2.imwrite(str(root / "scan" / names[side]), img)
            dets = []
            for h in range(len(surf.holes_s)):
                c = surf.centre(h)
                e2 = np.cross(surf.plane.normal, surf.plane.e1)
                rim = c + HOLE_RADIUS_M * (np.cos(th)[:, None] * surf.plane.e1
                                           + np.sin(th)[:, None] * e2)
                uv = project(Tc, K, rim)
                box = np.concatenate([uv.min(0) - 2.5, uv.max(0) + 2.5])
                hc = hole_centre(img, box)
                dets.append({"box_xyxy": box, "score": 0.99, "class": "hole",
                             "centroid_xy": None if hc is None else hc.centre_xy,
                             "centroid_sigma_px": None if hc is None else hc.sigma_px})
            records.append({"view": str(k), "side": side, "image": names[side], "width": W,
                            "height": H, "detections": dets})
        views.append({"index": k, "left": names["left"], "right": names["right"],
                      "q": np.zeros(7), "T_base_flange": T @ np.linalg.inv(X)})
    write_json(root / "scan" / "views.json", {"views": views, "T_flange_camera": X})
    write_json(root / "detect" / "detections.json", {"images": records})
    return SynthRun(root, surf, T_cams, X)


def write_json(path: Path, obj) -> None:
    path.write_text(json.dumps(to_jsonable(obj), indent=1))


def no_backend():
    from peghole_cli.errors import UserError

    raise UserError("this run has no backend")


def run_stage(name: str, root: Path, config: Config | None = None, backend=no_backend) -> dict:
    """Run one stage into ``root/name`` as the runner does (fresh folder, inputs beside it)."""
    import importlib
    import shutil

    config = config or Config()
    out = root / name
    shutil.rmtree(out, ignore_errors=True)
    out.mkdir(parents=True)
    ctx = StageContext(name, config, out, {i: root / i for i in STAGE_INPUTS[name]},
                       backend, Progress(quiet=True))
    return importlib.import_module(f"peghole_cli.stages.{name}").run(ctx)


_CACHE: dict[str, SynthRun] = {}


def reconstructed(tmp_path_factory) -> SynthRun:
    """The synthetic run with its reconstruct stage done, built once per test session."""
    if "run" not in _CACHE:
        run = build(tmp_path_factory.mktemp("synth_run"))
        run_stage("reconstruct", run.root)
        _CACHE["run"] = run
    return _CACHE["run"]
