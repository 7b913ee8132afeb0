"""Render the hole-detector dataset: labelled grey IR images of the simulated workpiece.

    .venv/bin/python tools/make_detection_dataset.py --out datasets/holes --train 3000 --test 400

Each world (a `scene.seed`, with randomised sheet shape and speckle) is built by the MuJoCo
backend's own model builder; the backend's left IR camera is then moved anywhere (its mount is
re-posed relative to the flange, the arm is swung out of view) and rendered through the backend's
camera code (same luminance conversion, exposure and noise model).  Per image: a random scan-like
viewpoint (stand-off, tilt up to grazing, roll, look-at point on or beside the sheet, partial
views), exposure, noise, optical blur; the calibration target is present in some worlds as a
distractor.  Labels come from ground truth: the projected rim of each hole (`hole_labels`), a
depth render decides occlusion.  640 x 480 images (the paper's size, principal point at the
centre) and, for a share of the views, full 1280 x 720 frames.

Layout:  OUT/{train,test}/images/NNNNNN.png, OUT/{train,test}/labels/NNNNNN.txt (YOLO: class cx cy
w h, normalised, holes whose rim is at least half in view), OUT/{train,test}/index.json (per image:
size, world seed, view, every hole's box, true centre, status), OUT/dataset.json (hash, seeds).
Train and test worlds come from disjoint seed ranges.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

os.environ.setdefault("MUJOCO_GL", "egl")

import cv2  # noqa: E402
import numpy as np  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from peghole_cli.geometry import rot_z  # noqa: E402

TRAIN_SEED0 = 10_000
TEST_SEED0 = 900_000
VAL_SEED0 = 800_000
"""Validation worlds (for choosing the operating threshold; never trained on, never the test)."""
SIZES = {"vga": (640, 480), "hd": (1280, 720)}
ARM_AWAY_Q = (2.6, -1.2, 0.0, -2.6, 0.0, 1.6, 0.8)
"""Arm swung round behind its base, out of the free camera's views."""


def world_config(seed: int, rng: np.random.Generator, randomize_appearance: bool = False):
    """A `Config` for one world: the default task with a randomised sheet and speckle (and, with
    ``randomize_appearance``, ``scene.appearance.randomize``: interior, rim, optics ...)."""
    from peghole_cli.config import Config

    cfg = Config()
    cfg.scene.seed = int(seed)
    cfg.scene.appearance.randomize = bool(randomize_appearance)
    wp = cfg.scene.workpiece
    for _ in range(20):
        try:
            wp.bend_angle_deg = float(rng.uniform(10.0, 45.0))
            wp.bend_radius_m = float(rng.uniform(0.06, 0.16))
            wp.flat_length_m = float(rng.uniform(0.08, 0.12))
            wp.speckle_radius_px = float(rng.uniform(1.6, 2.8))
            wp.speckle_coverage = float(rng.uniform(0.35, 0.6))
            from peghole_cli.scene.workpiece import hole_positions, make_profile

            hole_positions(wp, make_profile(wp))
            return cfg
        except ValueError:
            continue
    return Config(scene={"seed": int(seed),
                         "appearance": {"randomize": bool(randomize_appearance)}})


class World:
    """One compiled MuJoCo world with a free-posed left IR camera."""

    def __init__(self, cfg, target_present: bool):
        import mujoco

        from backends.mujoco.backend import MujocoBackend
        from backends.mujoco.world import LEFT_CAM, R_CV_MJ, quat

        self.mujoco = mujoco
        self.cfg = cfg
        self.be = MujocoBackend(cfg)
        self.be.place_calibration_target(target_present)
        # The backend stows the workpiece while the target is on the table (a cell is calibrated
        # before a workpiece comes); here the target is a distractor beside the sheet.
        from backends.mujoco.world import WORKPIECE_BODY

        wp_body = self.be.model.body(WORKPIECE_BODY).id
        self.be.model.body_pos[wp_body] = self.be.scene.T_base_workpiece[:3, 3]
        self.be.data.qpos[:7] = ARM_AWAY_Q
        mujoco.mj_kinematics(self.be.model, self.be.data)
        self.cam_id = self.be.model.cam(LEFT_CAM).id
        self.body = self.be.model.cam_bodyid[self.cam_id]
        self.R_cv_mj = R_CV_MJ
        self.quat = quat
        gt = self.be.ground_truth()
        self.T_base_holes = np.array([h.T_base_hole for h in gt.holes])
        self.radius_m = 0.5 * gt.holes[0].diameter_m
        self.T_base_workpiece = gt.T_base_workpiece
        self._cams: dict = {}
        self._depth: dict = {}

    def appearance_summary(self) -> dict:
        from peghole_cli.scene.appearance import resolve_appearance

        return resolve_appearance(self.cfg).summary()

    def _camera(self, size):
        from backends.mujoco.camera import MujocoStereoCamera

        if size not in self._cams:
            cc = self.cfg.camera.model_copy()
            cc.width_px, cc.height_px = size
            self._cams[size] = MujocoStereoCamera(self.be.model, self.be.data, cc,
                                                  np.random.default_rng(0), clock=lambda: 0)
            r = self.mujoco.Renderer(self.be.model, size[1], size[0])
            r.enable_depth_rendering()
            self._depth[size] = r
        return self._cams[size], self._depth[size]

    def pose_camera(self, T_base_cam: np.ndarray, size) -> None:
        m, d = self.be.model, self.be.data
        T_base_body = np.eye(4)
        T_base_body[:3, :3] = d.xmat[self.body].reshape(3, 3)
        T_base_body[:3, 3] = d.xpos[self.body]
        T_body_cam = np.linalg.inv(T_base_body) @ T_base_cam
        m.cam_pos[self.cam_id] = T_body_cam[:3, 3]
        m.cam_quat[self.cam_id] = self.quat(T_body_cam[:3, :3] @ self.R_cv_mj)
        m.cam_fovy[self.cam_id] = np.rad2deg(2 * np.arctan(0.5 * size[1] / self.cfg.camera.fy_px))
        self.mujoco.mj_kinematics(m, d)
        self.mujoco.mj_camlight(m, d)

    def render(self, T_base_cam, size, exposure, noise_gl, blur_px, rng):
        cam, dr = self._camera(size)
        self.pose_camera(T_base_cam, size)
        radiance = cam.render_radiance(self.cam_id)
        if blur_px > 0:
            radiance = cv2.GaussianBlur(radiance, (0, 0), blur_px)
        cam.cfg.exposure = exposure
        cam.cfg.noise_sigma_gl = noise_gl
        cam.rng = rng
        img = cam._to_y8(radiance)
        dr.update_scene(self.be.data, camera=self.cam_id, scene_option=cam.option)
        depth = dr.render()
        return img, depth

    def close(self):
        for r in self._depth.values():
            r.close()
        self.be.close()


def look_at(p_eye: np.ndarray, p_target: np.ndarray, roll_rad: float) -> np.ndarray:
    """OpenCV camera pose at p_eye looking at p_target (z forward), rolled about z."""
    z = p_target - p_eye
    z /= np.linalg.norm(z)
    up = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.99 else np.array([1.0, 0.0, 0.0])
    x = np.cross(z, up)
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.column_stack([x, y, z])
    R = R @ rot_z(roll_rad)
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, p_eye
    return T


def sample_view(world: World, rng: np.random.Generator) -> np.ndarray:
    """A scan-like camera pose: look at a hole, the sheet or its edge, from a hemisphere."""
    kind = rng.choice(["hole", "sheet", "edge"], p=[0.6, 0.25, 0.15])
    T_bw = world.T_base_workpiece
    if kind == "hole":
        T_h = world.T_base_holes[rng.integers(len(world.T_base_holes))]
        target = T_h[:3, 3] + np.r_[rng.normal(0.0, 0.04, 2), 0.0]
        normal = T_h[:3, 2]
    else:
        wp = world.cfg.scene.workpiece
        hx, hy = wp.length_m / 2, wp.width_m / 2
        if kind == "sheet":
            p = np.array([rng.uniform(-hx, hx), rng.uniform(-hy, hy), 0.05, 1.0])
        else:  # an edge or corner of the sheet in view: partial views, sheet edges, table
            p = np.array([rng.choice([-1, 1]) * hx * rng.uniform(0.8, 1.3),
                          rng.choice([-1, 1]) * hy * rng.uniform(0.6, 1.4), 0.03, 1.0])
        target = (T_bw @ p)[:3]
        normal = np.array([0.0, 0.0, 1.0])
    r = rng.uniform()
    tilt = np.deg2rad(rng.uniform(0, 45) if r < 0.7 else rng.uniform(45, 62) if r < 0.92
                      else rng.uniform(62, 75))
    az = rng.uniform(0, 2 * np.pi)
    # Direction from the target to the eye, tilted from the local normal.
    a = np.cross(normal, [1.0, 0.0, 0.0])
    if np.linalg.norm(a) < 1e-6:
        a = np.cross(normal, [0.0, 1.0, 0.0])
    a /= np.linalg.norm(a)
    b = np.cross(normal, a)
    d = np.cos(tilt) * normal + np.sin(tilt) * (np.cos(az) * a + np.sin(az) * b)
    if d[2] < 0.15:  # stay above the table
        d[2] = 0.15
        d /= np.linalg.norm(d)
    stand_off = rng.uniform(0.18, 0.50) if rng.uniform() < 0.85 else rng.uniform(0.5, 0.65)
    eye = target + stand_off * d
    aim = target + rng.normal(0.0, 0.01, 3)
    return look_at(eye, aim, rng.uniform(-np.pi, np.pi))


def yolo_lines(labels, size) -> list[str]:
    w, h = size
    out = []
    for lab in labels:
        if lab.status not in ("full", "truncated"):
            continue
        x0, y0, x1, y1 = np.asarray(lab.box_xyxy) + 0.5  # pixel-centre → continuous coordinates
        out.append(f"0 {(x0 + x1) / 2 / w:.6f} {(y0 + y1) / 2 / h:.6f} "
                   f"{(x1 - x0) / w:.6f} {(y1 - y0) / h:.6f}")
    return out


def render_split(out: Path, split: str, n_images: int, seed0: int, views_per_world: int,
                 hd_share: float, randomize_share: float = 0.0) -> dict:
    from peghole_cli.vision.hole_labels import Pinhole, hole_labels

    (out / split / "images").mkdir(parents=True, exist_ok=True)
    (out / split / "labels").mkdir(parents=True, exist_ok=True)
    records = []
    n_worlds = int(np.ceil(n_images / views_per_world))
    t0 = time.perf_counter()
    k = 0
    for wi in range(n_worlds):
        seed = seed0 + wi
        rng = np.random.default_rng([seed, 77])
        # Its own stream, so that --randomize-share 0 renders exactly the plain dataset.
        randomized = bool(np.random.default_rng([seed, 78]).uniform() < randomize_share)
        cfg = world_config(seed, rng, randomized)
        world = World(cfg, target_present=bool(rng.uniform() < 0.5))
        appearance = world.appearance_summary() if randomized else None
        for _ in range(min(views_per_world, n_images - k)):
            size = SIZES["hd"] if rng.uniform() < hd_share else SIZES["vga"]
            T_bc = sample_view(world, rng)
            exposure = float(np.exp(rng.uniform(np.log(0.55), np.log(1.8))))
            noise = float(rng.uniform(0.5, 4.0))
            blur = float(rng.uniform(0.0, 1.2)) if rng.uniform() < 0.6 else 0.0
            if randomized:  # the world's optics already blur and expose; keep the sum plausible
                exposure = float(np.sqrt(exposure))
                blur *= 0.5
            img, depth = world.render(T_bc, size, exposure, noise, blur, rng)
            cam = Pinhole.centred(size[0], size[1], cfg.camera.fx_px, cfg.camera.fy_px)
            labels = hole_labels(world.T_base_holes, world.radius_m, T_bc, cam, depth)
            name = f"{k:06d}"
            png = cv2.imencode(".png", img)[1].tobytes()
            (out / split / "images" / f"{name}.png").write_bytes(png)
            (out / split / "labels" / f"{name}.txt").write_text(
                "".join(line + "\n" for line in yolo_lines(labels, size)))
            records.append({
                "file": f"images/{name}.png", "sha256": hashlib.sha256(png).hexdigest(),
                "width": size[0], "height": size[1], "world_seed": seed,
                "fx_px": cfg.camera.fx_px, "fy_px": cfg.camera.fy_px,
                "exposure": round(exposure, 4), "noise_gl": round(noise, 3),
                "blur_px": round(blur, 3), "T_base_cam": np.round(T_bc, 6).tolist(),
                **({"appearance": appearance} if randomized else {}),
                "holes": [lab.to_json() for lab in labels]})
            k += 1
        world.close()
        print(f"  {split}: world {wi + 1}/{n_worlds}, {k} images, "
              f"{time.perf_counter() - t0:.0f} s", flush=True)
    index = {"split": split, "seeds": [seed0, seed0 + n_worlds - 1], "images": records}
    (out / split / "index.json").write_text(json.dumps(index) + "\n")
    return index


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", type=Path, default=ROOT / "datasets" / "holes")
    ap.add_argument("--train", type=int, default=3000)
    ap.add_argument("--test", type=int, default=400)
    ap.add_argument("--val", type=int, default=400,
                    help="Validation images (other worlds), to choose the operating threshold on.")
    ap.add_argument("--views-per-world", type=int, default=40)
    ap.add_argument("--hd-share", type=float, default=0.15,
                    help="Share of the views rendered as full 1280 x 720 frames.")
    ap.add_argument("--randomize-share", type=float, default=0.0,
                    help="Share of the worlds rendered with scene.appearance.randomize (0: the "
                         "plain dataset, bit for bit).")
    ap.add_argument("--train-seed0", type=int, default=TRAIN_SEED0)
    ap.add_argument("--test-seed0", type=int, default=TEST_SEED0)
    ap.add_argument("--val-seed0", type=int, default=VAL_SEED0)
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    meta_path = a.out / "dataset.json"
    meta: dict[str, Any] = {"generator": "tools/make_detection_dataset.py", "splits": {}}
    if meta_path.exists():  # rendering one split (e.g. --train 0 --test 0) keeps the others
        meta["splits"] = json.loads(meta_path.read_text()).get("splits", {})
    for split, n, s0 in (("train", a.train, a.train_seed0), ("test", a.test, a.test_seed0),
                         ("val", a.val, a.val_seed0)):
        if n <= 0:
            continue
        idx = render_split(a.out, split, n, s0, a.views_per_world, a.hd_share,
                           a.randomize_share)
        meta["splits"][split] = {"images": len(idx["images"]), "world_seeds": idx["seeds"],
                                 "randomize_share": a.randomize_share,
                                 "index_sha256": hashlib.sha256(
                                     json.dumps(idx, sort_keys=True).encode()).hexdigest()}
    h = hashlib.sha256()
    for split in sorted(meta["splits"]):
        h.update(meta["splits"][split].get("index_sha256", "").encode())
    meta["sha256"] = h.hexdigest()
    meta_path.write_text(json.dumps(meta, indent=2) + "\n")
    print(json.dumps(meta, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
