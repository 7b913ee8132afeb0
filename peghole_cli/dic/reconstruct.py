"""3D-DIC of a whole scan (paper §III-B): every view reconstructed, the views merged into view
0's frame, the merged cloud meshed.

Per view: a ``grid_step_px`` grid on the left image, each point matched in the right image by
subset DIC (`reconstruct_pair`) and triangulated with the calibrated stereo rig; the subsets
that would cover a detected hole (the ellipse in each detection box, grown by
``hole_mask_margin_px``) are masked out, as a hole has no surface to correlate.  Contiguous
views are registered by DIC between their left images (`register_views`, a robust rigid fit;
the DIC search is seeded by where the flange poses and the calibrated mount predict view k's
points in view k+1, SIFT only if that fails) and chained into view 0's left camera frame; a
pair that cannot be registered (no overlap) falls back to the robot kinematics (flange poses and
the calibrated hand-eye mount) and says so.  The mesh is a Delaunay triangulation of the merged
points (duplicates of the overlaps removed) over their projection into view 0's image.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from scipy.spatial import cKDTree

from peghole_cli.artefacts import (
    Detections,
    PointCloud,
    ScanView,
    detections_of,
    read_gray,
)
from peghole_cli.camera import Camera, StereoRig
from peghole_cli.config import ReconstructConfig
from peghole_cli.dic.bspline import normalise_image
from peghole_cli.dic.merge import PairRegistration, predict_pixels, register_views
from peghole_cli.dic.mesh import Mesh, build_mesh
from peghole_cli.dic.stereo import reconstruct_pair
from peghole_cli.errors import TaskFailed
from peghole_cli.vision import calibration as cal

Log = Callable[[str], None]
Progress = Callable[[Iterable[int], str], Iterable[int]]


def hole_mask(shape_hw: tuple[int, int], detections: list[dict], margin_px: float) -> np.ndarray:
    """Bool (H, W), False on the ellipse inscribed in each detection box grown by ``margin_px``."""
    mask = np.full(shape_hw, 255, np.uint8)
    for d in detections:
        x0, y0, x1, y1 = (float(v) for v in d["box_xyxy"])
        c = (int(round((x0 + x1) * 8)), int(round((y0 + y1) * 8)))  # 4 fractional bits
        ax = (int(round((0.5 * (x1 - x0) + margin_px) * 16)),
              int(round((0.5 * (y1 - y0) + margin_px) * 16)))
        cv2.ellipse(mask, c, ax, 0.0, 0.0, 360.0, 0, -1, cv2.LINE_8, 4)
    return mask > 0


def texture_mask(img: np.ndarray, min_std_gl: float, window_px: int = 7) -> np.ndarray:
    """Bool (H, W), True on the speckled surface: grey-level std over ``window_px`` above
    ``min_std_gl``, closed over the white gaps between speckles.

    A subset that straddles the sheet's edge matches well on its speckled half, and its centre
    -- off the sheet -- is then triangulated onto the sheet's plane extended; a subset wholly on
    the plain table or on a hole's uniform dark disc has no texture.  Both are masked.
    ``min_std_gl`` is in grey levels of the DIC's common scale (`dic.bspline.normalise_image`:
    255 over the image's robust range), whatever the image's depth."""
    f = normalise_image(img).image
    m = cv2.blur(f, (window_px, window_px))
    var = cv2.blur(f * f, (window_px, window_px)) - m * m
    tex = (var > min_std_gl**2).astype(np.uint8)
    k = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (window_px, window_px))
    return cv2.morphologyEx(tex, cv2.MORPH_CLOSE, k).astype(bool)


def mask_roi(mask: np.ndarray, margin_px: int) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) bounding box of the True pixels, grown by ``margin_px``."""
    ys, xs = np.nonzero(mask)
    if len(xs) == 0:
        return None
    h, w = mask.shape
    return (max(int(xs.min()) - margin_px, 0), max(int(ys.min()) - margin_px, 0),
            min(int(xs.max()) + margin_px, w - 1), min(int(ys.max()) + margin_px, h - 1))


def reconstruct_view(left: np.ndarray, right: np.ndarray, rig: StereoRig, detections: list[dict],
                     sec: ReconstructConfig) -> PointCloud:
    """One view's cloud: the DIC grid over the textured region, holes masked."""
    mask = hole_mask(left.shape, detections, sec.hole_mask_margin_px)
    roi = None
    if sec.texture_min_std_gl > 0:
        mask &= texture_mask(left, sec.texture_min_std_gl)
        roi = mask_roi(mask, sec.subset_px)
    return reconstruct_pair(left, right, rig, step=sec.grid_step_px, subset=sec.subset_px,
                            shape=sec.shape, mask=mask, zncc_min=sec.min_zncc, roi=roi)


# -------------------------------------------------------------------------------- merge


def kinematic_T_a_b(view_a: ScanView, view_b: ScanView, X: np.ndarray) -> np.ndarray:
    """``T_cam_a_cam_b`` from the flange poses and the hand-eye mount (the fallback)."""
    return cal.inv(view_a.T_base_flange @ X) @ (view_b.T_base_flange @ X)


MIN_PREDICTED_MATCH_FRACTION = 0.3
"""A registration seeded by the robot's predicted motion that matches fewer of the points
predicted inside the next view than this is redone from a SIFT homography (the kinematics or the
hand-eye mount are off by more than the DIC's search around its initial guess)."""


def register_pair(lefts: list[np.ndarray], clouds: list[PointCloud], views: list[ScanView],
                  X: np.ndarray, rig: StereoRig | None, k: int, sec: ReconstructConfig,
                  log: Log) -> PairRegistration:
    """Views k and k+1 by DIC, seeded by where view k's points should fall in view k+1 given
    the flange poses and the calibrated mount (`dic.merge.predict_pixels`); SIFT if that fails.
    The transform is the DIC's robust rigid fit either way: the robot only seeds the search."""
    kw: dict[str, Any] = dict(subset=sec.subset_px, zncc_min=sec.min_zncc)
    if rig is None:  # no camera model to predict with
        return register_views(lefts[k], clouds[k], lefts[k + 1], clouds[k + 1], **kw)
    pred = predict_pixels(clouds[k], cal.inv(kinematic_T_a_b(views[k], views[k + 1], X)),
                          rig.left)
    try:
        reg = register_views(lefts[k], clouds[k], lefts[k + 1], clouds[k + 1],
                             predicted_uv=pred, **kw)
        if reg.n_matches >= MIN_PREDICTED_MATCH_FRACTION * reg.n_tried:
            return reg
        why = f"{reg.n_matches} of {reg.n_tried} predicted points matched"
    except ValueError as exc:
        why = str(exc)
    log(f"views {k} and {k + 1}: the kinematic initial guess failed ({why}); using SIFT")
    return register_views(lefts[k], clouds[k], lefts[k + 1], clouds[k + 1], **kw)


def merge(lefts: list[np.ndarray], clouds: list[PointCloud], views: list[ScanView],
          X: np.ndarray, sec: ReconstructConfig, log: Log, rig: StereoRig | None = None,
          ) -> tuple[list[np.ndarray], list[dict], np.ndarray]:
    """Chain the pairwise registrations into view 0's frame.

    ``rig``: the calibrated rig, to seed each pair's DIC with the robot's motion (None: SIFT).
    Returns (T_cam0_camk per view, per-pair records, all DIC merge distances [m])."""
    T = [np.eye(4)]
    pairs, dists = [], []
    for k in range(len(clouds) - 1):
        rec: dict[str, Any] = {"pair": [k, k + 1]}
        try:
            reg = register_pair(lefts, clouds, views, X, rig, k, sec, log)
            T_ab = reg.T_a_b
            rec.update(method="dic", initial_guess=reg.initial_guess, n_matches=reg.n_matches,
                       error_mm_mean=reg.error_mean_mm, error_mm_std=reg.error_std_mm)
            dists.append(reg.distances_m)
        except ValueError as exc:
            log(f"views {k} and {k + 1} could not be registered by DIC ({exc}); "
                f"using the robot kinematics")
            T_ab = kinematic_T_a_b(views[k], views[k + 1], X)
            rec.update(method="kinematic", initial_guess=None, n_matches=0, error_mm_mean=None,
                       error_mm_std=None)
        T_kin = kinematic_T_a_b(views[k], views[k + 1], X)
        d = cal.inv(T_kin) @ T_ab  # how far DIC and kinematics disagree (a check, not used)
        rec["kinematic_disagreement_mm"] = float(np.linalg.norm(d[:3, 3]) * 1e3)
        rec["kinematic_disagreement_deg"] = float(np.degrees(cal.rotation_angle_rad(d[:3, :3])))
        rec["T_camk_camk1"] = T_ab
        pairs.append(rec)
        T.append(T[-1] @ T_ab)
    d_all = np.concatenate(dists) if dists else np.zeros(0)
    return T, pairs, d_all


def merged_points(clouds, T_0k) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(xyz in view 0's frame, zncc, view index) of every valid point of every view."""
    xyz, zn, vid = [], [], []
    for k, (c, T) in enumerate(zip(clouds, T_0k, strict=False)):
        p = c.xyz[c.valid]
        xyz.append(p @ T[:3, :3].T + T[:3, 3])
        zn.append(c.zncc[c.valid])
        vid.append(np.full(len(p), k, np.int32))
    return np.concatenate(xyz), np.concatenate(zn), np.concatenate(vid)


def merged_mesh(xyz: np.ndarray, vid: np.ndarray, camera0: Camera, spacing_m: float) -> Mesh:
    """Delaunay mesh of the merged points over their pinhole projection into view 0's image;
    a later view's point closer than half the grid spacing to a kept one is a duplicate of the
    overlap and is dropped (two interleaved layers would give slivers with garbage normals)."""
    keep = np.zeros(len(xyz), bool)
    keep[vid == 0] = True
    for k in np.unique(vid)[1:]:
        sel = np.flatnonzero(vid == k)
        tree = cKDTree(xyz[keep])
        d, _ = tree.query(xyz[sel], k=1)
        keep[sel[d > 0.5 * spacing_m]] = True
    keep &= xyz[:, 2] > 0
    V = xyz[keep]
    if len(V) < 3:
        raise TaskFailed(f"reconstruct: {len(V)} merged point(s) in front of the camera, at least "
                         "3 are needed for a surface")
    return build_mesh(V, camera0.project_pinhole(V))


def grid_spacing_m(cloud: PointCloud) -> float:
    p = cloud.xyz[cloud.valid]
    if len(p) < 2:
        return 0.0
    d, _ = cKDTree(p).query(p, k=2)
    return float(np.median(d[:, 1]))




@dataclass(frozen=True)
class ScanReconstruction:
    """What `reconstruct_scan` made.

    Attributes:
      clouds: per view, its cloud (its own left optical frame); T_cam0_camk: per view, its frame
      in view 0's; pairs: per contiguous pair, how it was registered; merge_distances_m: every
      DIC merge distance; xyz, zncc, view: the merged points (view 0's frame); mesh: their
      Delaunay mesh; spacing_m: view 0's grid spacing; timings: seconds per step.
    """

    clouds: list[PointCloud]
    T_cam0_camk: list[np.ndarray]
    pairs: list[dict]
    merge_distances_m: np.ndarray
    xyz: np.ndarray
    zncc: np.ndarray
    view: np.ndarray
    mesh: Mesh
    spacing_m: float
    timings: dict[str, float]

    @property
    def merge_error_mm(self) -> tuple[float | None, float | None]:
        """(mean, std) of the DIC merge distances [mm], None without any."""
        d = self.merge_distances_m
        if not d.size:
            return None, None
        return float(d.mean() * 1e3), float(d.std() * 1e3)

    def transforms(self, T_base_camera0: np.ndarray) -> dict:
        """The ``transforms.json`` document."""
        mean, std = self.merge_error_mm
        return {
            "frame": "left (master) IR optical frame of view 0 (x right, y down, z forward) [m]",
            "T_cam0_camk": self.T_cam0_camk,
            "T_base_camera0": T_base_camera0,
            "pairs": self.pairs,
            "merge_error_mm_mean": mean,
            "merge_error_mm_std": std,
            "grid_spacing_m": self.spacing_m,
        }

    def metrics(self) -> dict:
        mean, std = self.merge_error_mm
        n_grid = sum(len(c) for c in self.clouds)
        n_valid = sum(int(c.valid.sum()) for c in self.clouds)
        t = self.timings
        return {
            "n_points": n_valid,
            "n_grid_points": n_grid,
            "valid_fraction": n_valid / max(n_grid, 1),
            "points_per_second": n_grid / max(t["dic"], 1e-9),
            "merge_error_mm_mean": mean,
            "merge_error_mm_std": std,
            "n_points_per_view": [int(c.valid.sum()) for c in self.clouds],
            "n_mesh_faces": int(len(self.mesh.faces)),
            "grid_spacing_mm": self.spacing_m * 1e3,
            "merge_methods": [p["method"] for p in self.pairs],
            "time_dic_s": t["dic"], "time_merge_s": t["merge"], "time_mesh_s": t["mesh"],
        }  # fmt: skip


def reconstruct_scan(views: list[ScanView], detections: Detections, rig: StereoRig,
                     T_flange_camera: np.ndarray, sec: ReconstructConfig, log: Log = print,
                     progress: Progress = lambda items, desc: items) -> ScanReconstruction:
    """Every view's cloud, the views merged into view 0's frame, and the merged mesh."""
    lefts, clouds = [], []
    t_dic = 0.0
    for k in progress(range(len(views)), "views"):
        v = views[k]
        L, R = read_gray(v.left), read_gray(v.right)
        t0 = time.perf_counter()
        try:
            clouds.append(reconstruct_view(L, R, rig, detections_of(detections, v.left), sec))
        except ValueError as exc:  # an image the DIC cannot use (constant, no finite pixel)
            raise TaskFailed(f"reconstruct: view {k} ({v.left}, {v.right}): {exc}") from None
        t_dic += time.perf_counter() - t0
        lefts.append(L)
    n_valid = [int(c.valid.sum()) for c in clouds]
    if sum(n_valid) < 3:
        # Nothing to merge or mesh: say why in one line (a stage error, not a traceback).
        saturated = float(np.mean([np.mean(L >= 255) for L in lefts])) if lefts else 0.0
        raise TaskFailed(
            f"reconstruct: the stereo DIC matched {sum(n_valid)} point(s) in {len(views)} views "
            f"(per view {n_valid}; at least 3 are needed for a surface); {100 * saturated:.1f} % "
            "of the left images is saturated: check camera.exposure, the lighting and the focus")
    t0 = time.perf_counter()
    T_0k, pairs, d_merge = merge(lefts, clouds, views, T_flange_camera, sec, log, rig)
    t_merge = time.perf_counter() - t0
    xyz, zn, vid = merged_points(clouds, T_0k)
    t0 = time.perf_counter()
    spacing = grid_spacing_m(clouds[0])
    mesh = merged_mesh(xyz, vid, rig.left, spacing)
    t_mesh = time.perf_counter() - t0
    return ScanReconstruction(clouds, T_0k, pairs, d_merge, xyz, zn, vid, mesh, spacing,
                              {"dic": t_dic, "merge": t_merge, "mesh": t_mesh})
