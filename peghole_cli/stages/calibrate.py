"""Stage calibrate (paper §III-B): stereo calibration by Zhang's method and the hand-eye mount.

The robot shows the eye-in-hand camera the planar target from ``calibrate.n_views`` poses planned
around the NOMINAL target place with the nominal camera mount; at each it settles, captures a
stereo pair and finds the checkerboard corners.  From the views where both imagers see the whole
board: intrinsics per imager, left→right extrinsics, and ``A_c^p`` of eq. (4) (the left optical
frame in the flange frame).

Artefacts: ``calibration.json`` and ``calibration.yml`` (OpenCV FileStorage), ``views.json``
(per view: q, O_T_EE, whether the board was found), ``corners.npz`` (the detected corners).
"""

from __future__ import annotations

import time

import numpy as np

from peghole_cli.control.model import PandaModel
from peghole_cli.errors import cleanup
from peghole_cli.planning.capture import capture_at
from peghole_cli.planning.views import plan_calibration_views
from peghole_cli.scene.target import make_target
from peghole_cli.stages.context import StageContext
from peghole_cli.vision import calibration as cal
from peghole_cli.vision.viewpoints import PinholeView

VERSION = "1"


def key_extra(config) -> str:
    """The cell's seed (the graph leaves ``scene.seed`` out of this stage's key).  Faults are
    not part of any stage key (README, Faults): a run a fault stopped resumes without them."""
    return f"cell={config.scene.cell}"


def run(ctx: StageContext) -> dict:
    cfg = ctx.config
    sec = cfg.calibrate
    t_start = time.perf_counter()
    tcfg = cfg.scene.target
    if (tcfg.rows + tcfg.cols) % 2 == 0:
        raise cal.CalibrationError(
            f"scene.target: a {tcfg.cols} x {tcfg.rows} inner-corner board looks the same turned "
            f"by 180°, so its corners cannot be numbered consistently; use rows + cols odd")
    target = make_target(tcfg)
    obj = target.corners_target_m
    model = PandaModel.from_config(cfg)
    backend = ctx.backend
    robot, camera = backend.robot, backend.camera
    dev = camera.device_calibration()
    image_size = (dev.left.width, dev.left.height)
    view = PinholeView(dev.left.K, dev.left.width, dev.left.height,
                       cal.inv(dev.right_from_left.T))
    q_start = robot.read_once().q
    T_cams, reach, order = plan_calibration_views(cfg, model, view, q_start)
    if reach.skipped:
        ctx.log(f"{len(reach.skipped)} of {len(T_cams)} calibration views are out of reach; "
                f"skipped")

    records: list[dict] = []
    pts_l: list[np.ndarray] = []
    pts_r: list[np.ndarray] = []
    flanges: list[np.ndarray] = []
    gt = None
    t_motion = t_detect = 0.0
    backend.place_calibration_target(True)
    with cleanup(lambda: backend.place_calibration_target(False)):
        for k in ctx.progress(order, "views"):
            t0 = time.perf_counter()
            state, frame = capture_at(robot, camera, reach.q[k], speed_scale=sec.speed_scale,
                                      settle_s=sec.settle_s)
            t1 = time.perf_counter()
            if gt is None:
                gt = ctx.ground_truth()  # after a boundary call, so a replay has caught up
            cl = cal.detect_corners(frame.left, tcfg.cols, tcfg.rows)
            cr = cal.detect_corners(frame.right, tcfg.cols, tcfg.rows)
            t_motion += t1 - t0
            t_detect += time.perf_counter() - t1
            records.append({"plan_index": reach.index[k], "q": state.q, "O_T_EE": state.O_T_EE,
                            "time_ns": int(frame.time_ns), "found_left": cl is not None,
                            "found_right": cr is not None})
            if cl is not None and cr is not None:
                pts_l.append(cl)
                pts_r.append(cr)
                flanges.append(state.O_T_EE.copy())

    n_used = len(pts_l)
    if n_used < sec.min_views:
        raise cal.CalibrationError(
            f"calibration target found in both images of only {n_used} of {len(records)} views "
            f"(at least calibrate.min_views={sec.min_views} are needed); check that the target "
            f"is in place at scene.target.xyz_m and lit, or lower calibrate.min_views")

    t0 = time.perf_counter()
    fit = cal.calibrate_stereo(obj, pts_l, pts_r, image_size, sec.distortion_model)
    he = cal.calibrate_hand_eye(flanges, fit, obj, pts_l, pts_r, refine=sec.refine_hand_eye)
    # The target reconstructed by stereo triangulation in every view (paper: 0.24 ± 0.17 mm).
    tri = [cal.triangulate(fit, ul, ur) for ul, ur in zip(pts_l, pts_r, strict=False)]
    shape_err = np.concatenate([
        np.linalg.norm(cal.transform(cal.rigid_fit(obj, p), obj) - p, axis=1) for p in tri]) * 1e3
    t_solve = time.perf_counter() - t0

    errors = {
        "reprojection_error_px_left": fit.left.rms_px,
        "reprojection_error_px_right": fit.right.rms_px,
        "reprojection_error_px_left_mean": fit.left.mean_px,
        "reprojection_error_px_right_mean": fit.right.mean_px,
        "stereo_reprojection_error_px": fit.rms_px,
        "hand_eye_consistency_mm": he.consistency_mm,
        "hand_eye_reprojection_error_px": he.reprojection_px,
        "hand_eye_methods_consistency_mm": he.per_method_mm,
        "target_fit_error_mm_mean": float(shape_err.mean()),
        "target_fit_error_mm_std": float(shape_err.std()),
        "n_views_used": n_used,
        "n_views_captured": len(records),
    }
    ctx.write_json("calibration.json", cal.calibration_dict(fit, he, errors))
    cal.write_yaml(ctx.out_dir / "calibration.yml", fit, he)
    ctx.write_json("views.json", {"views": records, "skipped_unreachable": reach.skipped,
                                  "planned_T_base_camera": T_cams})
    np.savez(ctx.out_dir / "corners.npz", object_points_m=obj, left_px=np.array(pts_l),
             right_px=np.array(pts_r), O_T_EE=np.array(flanges))

    metrics = {
        **{k: v for k, v in errors.items() if not isinstance(v, dict)},
        "hand_eye_method": he.method,
        "baseline_m": float(np.linalg.norm(fit.T_right_left[:3, 3])),
        "fx_px_left": float(fit.left.K[0, 0]), "fy_px_left": float(fit.left.K[1, 1]),
        "cx_px_left": float(fit.left.K[0, 2]), "cy_px_left": float(fit.left.K[1, 2]),
        "hand_eye_error_mm": he.consistency_mm,
        "time_motion_capture_s": t_motion, "time_detect_s": t_detect, "time_solve_s": t_solve,
        "time_total_s": time.perf_counter() - t_start,
    }
    if gt is not None:
        metrics.update(ground_truth_metrics(gt, fit, he, flanges, tri, obj))
    return metrics


def ground_truth_metrics(gt, fit, he, flanges, tri, obj) -> dict:
    """Errors against the simulator's truth (metrics only; the calibration never sees it)."""
    X_true = gt.T_flange_camera
    dX = cal.inv(X_true) @ he.T_flange_cam
    out = {
        "hand_eye_error_mm": float(np.linalg.norm(dX[:3, 3]) * 1e3),
        "hand_eye_error_deg": float(np.rad2deg(cal.rotation_angle_rad(dX[:3, :3]))),
    }
    if gt.T_base_target is not None:
        err = []
        for F, p in zip(flanges, tri, strict=False):
            T_cam_board = cal.inv(F @ X_true) @ gt.T_base_target
            err.append(np.linalg.norm(p - cal.transform(T_cam_board, obj), axis=1))
        e = np.concatenate(err) * 1e3
        out["target_error_mm_mean"] = float(e.mean())
        out["target_error_mm_std"] = float(e.std())
    return out
