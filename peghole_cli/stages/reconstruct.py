"""Stage reconstruct (paper §III-B): 3D-DIC of every scan view, merged into view 0's frame, meshed.

Per view: a ``grid_step_px`` grid on the left image, each point matched in the right image by
subset DIC (`peghole_cli.dic.reconstruct_pair`) and triangulated with the CALIBRATED stereo rig of
``calibrate/calibration.json``; the subsets that would cover a detected hole (the ellipse in each
detection box of ``detect/detections.json``, grown by ``hole_mask_margin_px``) are masked out, as
a hole has no surface to correlate.  Contiguous views are registered by DIC between their left
images (`peghole_cli.dic.register_views`, a robust rigid fit; the DIC search is seeded by where
the flange poses and the calibrated mount predict view k's points in view k+1, SIFT only if that
fails) and chained into view 0's left camera frame; a pair that cannot be registered (no
overlap) falls back to the robot kinematics (flange poses and the calibrated hand-eye mount) and
says so.  The mesh is a Delaunay
triangulation of the merged points (duplicates of the overlaps removed) over their projection
into view 0's image.

Artefacts: ``view_XX.ply`` (view XX's left camera frame), ``merged.ply`` (view 0's left camera
frame, with the view of each point), ``mesh.ply`` (same frame, per-vertex normals) and
``mesh_face_normals.npy``, ``transforms.json`` (``T_cam0_camk`` per view, per-pair merge errors,
and ``T_base_camera0`` = eq. (4) for tools that show the clouds in the base frame).
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial import cKDTree

from peghole_cli.dic import (
    PointCloud,
    StereoRig,
    build_mesh,
    reconstruct_pair,
    register_views,
    write_cloud_ply,
    write_mesh_ply,
    write_ply,
)
from peghole_cli.dic.bspline import normalise_image
from peghole_cli.dic.merge import predict_pixels
from peghole_cli.errors import StageInputMissing, UserError
from peghole_cli.vision import calibration as cal
from peghole_cli.vision.localize import T_base_camera0

VERSION = "2"  # 2: reliability-guided DIC with feature seeds and an epipolar check


# ------------------------------------------------------------------------------- inputs


@dataclass(frozen=True)
class ScanView:
    index: int
    left: Path
    right: Path
    T_base_flange: np.ndarray


def load_rig(calibrate_dir: Path) -> tuple[StereoRig, np.ndarray]:
    """The calibrated stereo rig and ``T_flange_camera`` (A_c^p) of ``calibration.json``."""
    p = Path(calibrate_dir) / "calibration.json"
    if not p.is_file():
        raise StageInputMissing(f"{p}: no calibration (run the calibrate stage)")
    c = cal.load_calibration(json.loads(p.read_text()))
    T = c["T_right_left"]
    rig = StereoRig(c["K_left"], c["dist_left"].ravel(), c["K_right"], c["dist_right"].ravel(),
                    T[:3, :3], T[:3, 3].copy(), tuple(int(v) for v in c["image_size"]))
    return rig, c["T_flange_camera"]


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


def load_detections(detect_dir: Path, scan_dir: Path) -> dict[str, list[dict]]:
    """Detections per image file (resolved path string); an image without any has none."""
    p = Path(detect_dir) / "detections.json"
    if not p.is_file():
        raise StageInputMissing(f"{p}: no detections (run the detect stage)")
    out: dict[str, list[dict]] = {}
    for rec in json.loads(p.read_text()).get("images", []):
        out[str((Path(scan_dir) / rec["image"]).resolve())] = list(rec.get("detections", []))
    return out


def detections_of(dets: dict[str, list[dict]], image: Path) -> list[dict]:
    return dets.get(str(Path(image).resolve()), [])


def read_gray(path: Path) -> np.ndarray:
    """The image at its own depth (8/16-bit, float): IMREAD_GRAYSCALE would cut a 16-bit
    TIFF to 8 bits (grey levels 2..13 of a 12-bit camera, and 0 % valid)."""
    img = cv2.imread(str(path), cv2.IMREAD_ANYDEPTH)  # single channel, depth kept
    if img is None:
        raise StageInputMissing(f"{path}: missing or not an image")
    return img


# ----------------------------------------------------------------------------- per view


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


def reconstruct_view(left, right, rig, detections, sec) -> PointCloud:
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


def register_pair(lefts, clouds, views, X, rig, k, sec, log):
    """Views k and k+1 by DIC, seeded by where view k's points should fall in view k+1 given
    the flange poses and the calibrated mount (`dic.merge.predict_pixels`); SIFT if that fails.
    The transform is the DIC's robust rigid fit either way: the robot only seeds the search."""
    kw = dict(subset=sec.subset_px, zncc_min=sec.min_zncc)
    if rig is None:  # no camera model to predict with
        return register_views(lefts[k], clouds[k], lefts[k + 1], clouds[k + 1], **kw)
    pred = predict_pixels(clouds[k], cal.inv(kinematic_T_a_b(views[k], views[k + 1], X)),
                          rig.K_left, rig.dist_left)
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


def merge(lefts, clouds, views, X, sec, log, rig=None) -> tuple[list[np.ndarray], list[dict], np.ndarray]:
    """Chain the pairwise registrations into view 0's frame.

    ``rig``: the calibrated rig, to seed each pair's DIC with the robot's motion (None: SIFT).
    Returns (T_cam0_camk per view, per-pair records, all DIC merge distances [m])."""
    T = [np.eye(4)]
    pairs, dists = [], []
    for k in range(len(clouds) - 1):
        rec = {"pair": [k, k + 1]}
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
    for k, (c, T) in enumerate(zip(clouds, T_0k)):
        p = c.xyz[c.valid]
        xyz.append(p @ T[:3, :3].T + T[:3, 3])
        zn.append(c.zncc[c.valid])
        vid.append(np.full(len(p), k, np.int32))
    return np.concatenate(xyz), np.concatenate(zn), np.concatenate(vid)


def merged_mesh(xyz: np.ndarray, vid: np.ndarray, K0: np.ndarray, spacing_m: float):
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
    uv = V[:, :2] / V[:, 2:3] @ K0[:2, :2].T + K0[:2, 2]
    return build_mesh(V, uv)


def grid_spacing_m(cloud: PointCloud) -> float:
    p = cloud.xyz[cloud.valid]
    if len(p) < 2:
        return 0.0
    d, _ = cKDTree(p).query(p, k=2)
    return float(np.median(d[:, 1]))


# ---------------------------------------------------------------------------------- run


def run(ctx) -> dict:
    sec = ctx.section
    t_start = time.perf_counter()
    scan_dir = ctx.input_dir("scan")
    rig, X = load_rig(ctx.input_dir("calibrate"))
    views = load_views(scan_dir)
    dets = load_detections(ctx.input_dir("detect"), scan_dir)

    lefts, clouds = [], []
    t_dic = 0.0
    for k in ctx.progress(range(len(views)), "views"):
        v = views[k]
        L, R = read_gray(v.left), read_gray(v.right)
        t0 = time.perf_counter()
        cloud = reconstruct_view(L, R, rig, detections_of(dets, v.left), sec)
        t_dic += time.perf_counter() - t0
        write_cloud_ply(ctx.out_dir / f"view_{k:02d}.ply", cloud)
        lefts.append(L)
        clouds.append(cloud)

    t0 = time.perf_counter()
    T_0k, pairs, d_merge = merge(lefts, clouds, views, X, sec, ctx.log, rig)
    t_merge = time.perf_counter() - t0
    xyz, zn, vid = merged_points(clouds, T_0k)
    write_ply(ctx.out_dir / "merged.ply", {"x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2],
                                           "zncc": zn.astype(np.float32), "view": vid})
    t0 = time.perf_counter()
    spacing = grid_spacing_m(clouds[0])
    mesh = merged_mesh(xyz, vid, rig.K_left, spacing)
    write_mesh_ply(ctx.out_dir / "mesh.ply", mesh)
    np.save(ctx.out_dir / "mesh_face_normals.npy", mesh.face_normals.astype(np.float32))
    t_mesh = time.perf_counter() - t0

    merge_mean = float(d_merge.mean() * 1e3) if d_merge.size else None
    merge_std = float(d_merge.std() * 1e3) if d_merge.size else None
    ctx.write_json("transforms.json", {
        "frame": "left (master) IR optical frame of view 0 (x right, y down, z forward) [m]",
        "T_cam0_camk": T_0k,
        "T_base_camera0": T_base_camera0(views[0].T_base_flange, X),
        "pairs": pairs,
        "merge_error_mm_mean": merge_mean,
        "merge_error_mm_std": merge_std,
        "grid_spacing_m": spacing,
    })

    n_grid = sum(len(c) for c in clouds)
    n_valid = sum(int(c.valid.sum()) for c in clouds)
    metrics = {
        "n_points": n_valid,
        "n_grid_points": n_grid,
        "valid_fraction": n_valid / max(n_grid, 1),
        "points_per_second": n_grid / max(t_dic, 1e-9),
        "merge_error_mm_mean": merge_mean,
        "merge_error_mm_std": merge_std,
        "n_points_per_view": [int(c.valid.sum()) for c in clouds],
        "n_mesh_faces": int(len(mesh.faces)),
        "grid_spacing_mm": spacing * 1e3,
        "merge_methods": [p["method"] for p in pairs],
        "time_dic_s": t_dic, "time_merge_s": t_merge, "time_mesh_s": t_mesh,
        "time_total_s": time.perf_counter() - t_start,
    }
    try:
        gt = ctx.ground_truth()
    except UserError:  # run from artefacts alone: no backend, no ground truth
        gt = None
    if gt is not None:
        metrics.update(ground_truth_metrics(ctx.config, gt, views, clouds, xyz))
    return metrics


# ----------------------------------------------------------------- ground truth (metrics)


def true_profile_polyline(config) -> np.ndarray:
    """(M, 2) (x, z) vertices of the rendered top surface's profile in the workpiece frame."""
    from peghole_cli.scene.workpiece import hole_positions, make_profile, top_mesh

    wcfg = config.scene.workpiece
    prof = make_profile(wcfg)
    verts, _, _ = top_mesh(prof, hole_positions(wcfg, prof), wcfg.width_m)
    return verts[: len(verts) // 2][:, [0, 2]]


def distance_to_profile(p_w: np.ndarray, poly: np.ndarray) -> np.ndarray:
    """Signed distance (+ above) of workpiece-frame points to the extruded profile polyline."""
    a, b = poly[:-1], poly[1:]
    q = p_w[:, [0, 2]]
    out = np.full(len(q), np.inf)
    sign = np.ones(len(q))
    for i in range(0, len(q), 20000):
        qq = q[i : i + 20000, None, :]
        ab = b - a
        t = np.clip(((qq - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
        foot = a + t[..., None] * ab
        d = np.linalg.norm(qq - foot, axis=-1)
        j = np.argmin(d, axis=1)
        out[i : i + 20000] = d[np.arange(len(j)), j]
        nrm = np.column_stack([-ab[j, 1], ab[j, 0]])
        sign[i : i + 20000] = np.sign(((qq[:, 0] - foot[np.arange(len(j)), j]) * nrm).sum(-1))
    return out * sign


def ground_truth_metrics(config, gt, views, clouds, xyz0) -> dict:
    """Distance of the reconstruction to the true top surface (metrics only): each view's cloud
    through its TRUE camera pose (flange pose x true mount), and the merged cloud through view
    0's true camera pose."""
    poly = true_profile_polyline(config)
    half_w = 0.5 * config.scene.workpiece.width_m
    T_w_b = cal.inv(gt.T_base_workpiece)

    def errors(p_cam, T_base_cam):
        p_w = cal.transform(T_w_b @ T_base_cam, p_cam)
        on = np.abs(p_w[:, 1]) <= half_w
        return distance_to_profile(p_w[on], poly)

    per_view = [errors(c.xyz[c.valid], v.T_base_flange @ gt.T_flange_camera)
                for c, v in zip(clouds, views)]
    d = errors(xyz0, views[0].T_base_flange @ gt.T_flange_camera)
    ok = np.abs(d) < 2e-3  # beyond 2 mm it is a mismatch, counted apart
    return {
        "reconstruction_error_mm_rms": float(np.sqrt(np.mean(d[ok] ** 2)) * 1e3),
        "reconstruction_error_mm_mean": float(np.mean(d[ok]) * 1e3),
        "reconstruction_error_mm_p95": float(np.percentile(np.abs(d[ok]), 95) * 1e3),
        "reconstruction_outlier_fraction": float(1.0 - ok.mean()) if len(d) else 0.0,
        "reconstruction_error_mm_rms_per_view": [
            float(np.sqrt(np.mean(e[np.abs(e) < 2e-3] ** 2)) * 1e3) for e in per_view],
    }
