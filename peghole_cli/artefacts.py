"""Artefact types and their readers/writers: what one stage leaves in its folder for the next.

One module for every stage's hand-over, so that stages never import one another:

- calibrate: ``calibration.json`` -> `Calibration` (the calibrated `StereoRig` and the hand-eye
  mount ``T_flange_camera`` = A_c^p of eq. (4));
- scan: ``views.json`` -> `ScanView` per view, in capture order (the first view's flange pose
  is A_p* of eq. (4));
- detect: ``detections.json`` -> detections per image file;
- reconstruct: ``view_XX.ply`` (`PointCloud`, view XX's left optical frame), ``merged.ply``,
  ``transforms.json`` -> `Reconstruction`;
- localize: ``holes.json`` -> `read_holes`.

Pixels are x right / y down with pixel centres at integer coordinates; lengths in metres.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from peghole_cli.camera import StereoRig
from peghole_cli.errors import StageInputMissing
from peghole_cli.geometry import pose
from peghole_cli.ply import read_ply, write_ply

# ----------------------------------------------------------------------------- calibrate


def calibration_arrays(data: dict) -> dict[str, Any]:
    """``calibration.json`` (as parsed) -> numpy arrays (K_left, dist_left, K_right,
    dist_right, T_right_left, T_flange_camera, image_size)."""
    T_rl = pose(np.array(data["R_right_left"]), np.ravel(np.array(data["T_right_left_m"])))
    return {
        "K_left": np.array(data["left"]["K"]), "dist_left": np.array(data["left"]["dist"]),
        "K_right": np.array(data["right"]["K"]), "dist_right": np.array(data["right"]["dist"]),
        "T_right_left": T_rl, "T_flange_camera": np.array(data["T_flange_camera"]),
        "image_size": tuple(data["image_size_px"]),
    }  # fmt: skip


def load_rig(calibrate_dir: Path) -> tuple[StereoRig, np.ndarray]:
    """The calibrated stereo rig and ``T_flange_camera`` (A_c^p) of ``calibration.json``."""
    p = Path(calibrate_dir) / "calibration.json"
    if not p.is_file():
        raise StageInputMissing(f"{p}: no calibration (run the calibrate stage)")
    c = calibration_arrays(json.loads(p.read_text()))
    T = c["T_right_left"]
    rig = StereoRig(c["K_left"], c["dist_left"].ravel(), c["K_right"], c["dist_right"].ravel(),
                    T[:3, :3], T[:3, 3].copy(), (int(c["image_size"][0]), int(c["image_size"][1])))
    return rig, c["T_flange_camera"]


# ---------------------------------------------------------------------------------- scan


@dataclass(frozen=True)
class ScanView:
    """One scan view: its stereo pair's files and the flange pose it was captured at."""

    index: int
    left: Path
    right: Path
    T_base_flange: np.ndarray


def load_views(scan_dir: Path) -> list[ScanView]:
    """The scan views of ``views.json`` in capture order."""
    p = Path(scan_dir) / "views.json"
    if not p.is_file():
        raise StageInputMissing(f"{p}: no scan views (run the scan stage)")
    data = json.loads(p.read_text())
    out = []
    for i, v in enumerate(data["views"] if isinstance(data, dict) else data):
        out.append(ScanView(int(v.get("index", i)), Path(scan_dir) / v["left"],
                            Path(scan_dir) / v["right"], np.asarray(v["T_base_flange"], float)))
    if not out:
        raise StageInputMissing(f"{p}: lists no views")
    return out


def read_gray(path: Path) -> np.ndarray:
    """The image at its own depth (8/16-bit, float): IMREAD_GRAYSCALE would cut a 16-bit
    TIFF to 8 bits (grey levels 2..13 of a 12-bit camera, and 0 % valid)."""
    img = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)  # single channel, depth kept
    if img is None:
        raise StageInputMissing(f"{path}: missing or not an image")
    return img


def scan_images(scan_dir: Path) -> list[tuple[str, str, Path]]:
    """(view name, 'left'|'right', path) of every scan image, in view order."""
    out: list[tuple[str, str, Path]] = []
    views_file = scan_dir / "views.json"
    if views_file.is_file():
        views = json.loads(views_file.read_text())
        if isinstance(views, dict):
            views = views.get("views", [])
        for i, v in enumerate(views):
            name = str(v.get("name", v.get("index", i))) if isinstance(v, dict) else str(i)
            for side in ("left", "right"):
                f = v.get(side) if isinstance(v, dict) else None
                if f and (scan_dir / f).is_file():
                    out.append((name, side, scan_dir / f))
    if not out:
        for side in ("left", "right"):
            for p in sorted(scan_dir.glob(f"**/*_{side}.png")):
                out.append((p.name[: -len(f"_{side}.png")], side, p))
        out.sort(key=lambda t: (t[0], t[1]))
    return out


# -------------------------------------------------------------------------------- detect

Detections = dict[str, list[dict]]
"""Detections (``detections.json`` entries) per image file (its resolved path as a string)."""


def load_detections(detect_dir: Path, scan_dir: Path) -> Detections:
    """Detections per image file (resolved path string); an image without any has none."""
    p = Path(detect_dir) / "detections.json"
    if not p.is_file():
        raise StageInputMissing(f"{p}: no detections (run the detect stage)")
    out: Detections = {}
    for rec in json.loads(p.read_text()).get("images", []):
        out[str((Path(scan_dir) / rec["image"]).resolve())] = list(rec.get("detections", []))
    return out


def detections_of(dets: Detections, image: Path) -> list[dict]:
    return dets.get(str(Path(image).resolve()), [])


# --------------------------------------------------------------------------- reconstruct


@dataclass(frozen=True)
class PointCloud:
    """One view's DIC points (all grid points; invalid ones have NaN xyz).

    Attributes:
      xyz: (N, 3) points in the left camera frame [m].
      grid_ij: (N, 2) int (row, column) index of each point in the grid.
      uv_left, uv_right: (N, 2) x/y pixel positions in the left and right images.
      zncc: (N,) ZNCC of the left-right match.
      valid: (N,) bool.
      step: grid pitch in pixels.
      reason: (N,) uint8 `dic.correlate.Reason` of each point (None when read from a PLY).
      stats: what the reconstruction measured (guess, timings), or None.
    """

    xyz: np.ndarray
    grid_ij: np.ndarray
    uv_left: np.ndarray
    uv_right: np.ndarray
    zncc: np.ndarray
    valid: np.ndarray
    step: int = 5
    reason: np.ndarray | None = None
    stats: dict | None = None

    def __len__(self) -> int:
        return len(self.valid)

    def transformed(self, T: np.ndarray) -> PointCloud:
        """The cloud with xyz mapped by the 4x4 ``T`` (e.g. into view 0's frame)."""
        xyz = self.xyz @ T[:3, :3].T + T[:3, 3]
        return PointCloud(xyz, self.grid_ij, self.uv_left, self.uv_right, self.zncc,
                          self.valid, self.step, self.reason, self.stats)  # fmt: skip


def write_cloud_ply(path, cloud: PointCloud, *, valid_only: bool = True, binary=True):
    """PLY with x y z [m], grid i j, zncc and the left pixel u v of each point."""
    k = cloud.valid if valid_only else np.ones(len(cloud), bool)
    return write_ply(
        path,
        {
            "x": cloud.xyz[k, 0].astype(np.float64),
            "y": cloud.xyz[k, 1].astype(np.float64),
            "z": cloud.xyz[k, 2].astype(np.float64),
            "grid_i": cloud.grid_ij[k, 0].astype(np.int32),
            "grid_j": cloud.grid_ij[k, 1].astype(np.int32),
            "zncc": cloud.zncc[k].astype(np.float32),
            "u": cloud.uv_left[k, 0].astype(np.float32),
            "v": cloud.uv_left[k, 1].astype(np.float32),
        },
        binary=binary,
    )


def read_cloud_ply(path, step: int = 5) -> PointCloud:
    v, _ = read_ply(path)
    xyz = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    n = len(xyz)
    uv = np.column_stack([v["u"], v["v"]]).astype(np.float64)
    return PointCloud(
        xyz, np.column_stack([v["grid_i"], v["grid_j"]]).astype(np.int64), uv,
        np.full((n, 2), np.nan), v["zncc"].astype(np.float64), np.asarray(np.isfinite(xyz).all(1)),
        step,
    )  # fmt: skip


@dataclass(frozen=True)
class Reconstruction:
    """The reconstruct stage's artefacts as the localize stage reads them.

    Attributes:
      T_cam0_camk: per view, view k's left optical frame in view 0's.
      clouds: per view, its cloud (its own frame).
      xyz0: (N, 3) the merged points in view 0's frame.
      merge_error_mm_mean: the mean DIC merge distance [mm], None without a DIC merge.
      transforms: ``transforms.json`` as written.
    """

    T_cam0_camk: list[np.ndarray]
    clouds: list[PointCloud]
    xyz0: np.ndarray
    merge_error_mm_mean: float | None
    transforms: dict


def load_reconstruction(rec_dir: Path) -> Reconstruction:
    """``transforms.json``, the per-view clouds and the merged cloud of a reconstruct folder."""
    p = Path(rec_dir) / "transforms.json"
    if not p.is_file():
        raise StageInputMissing(f"{p}: no reconstruction (run the reconstruct stage)")
    tr = json.loads(p.read_text())
    T_0k = [np.asarray(T, float) for T in tr["T_cam0_camk"]]
    clouds = [read_cloud_ply(Path(rec_dir) / f"view_{k:02d}.ply") for k in range(len(T_0k))]
    v, _ = read_ply(Path(rec_dir) / "merged.ply")
    xyz0 = np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)
    return Reconstruction(T_0k, clouds, xyz0, tr.get("merge_error_mm_mean"), tr)


# ------------------------------------------------------------------------------ localize

HOLES_FILE = "holes.json"


def read_holes(localize_dir: Path) -> dict:
    """``holes.json`` of a localize folder, parsed (its format: `stages.localize`)."""
    p = Path(localize_dir) / HOLES_FILE
    if not p.is_file():
        raise StageInputMissing(f"{p}: no holes (run the localize stage)")
    return json.loads(p.read_text())
