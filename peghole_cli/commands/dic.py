"""``peghole dic LEFT RIGHT --calibration CAL.yml --out DIR``: stereo (or 2-D) DIC on your own
pair of images, any bit depth, with the engine of the reconstruct stage.

Writes ``DIR/points.ply`` (stereo: the valid 3-D points in the left camera frame, in the units
of the calibration's T), ``DIR/dic.npz`` (``left_xy``, ``right_xy``, ``zncc``, ``valid``,
``xyz``, ``reason`` and ``reason_names``, ``params``), ``DIR/summary.json`` (``n_points``,
``valid_fraction``, ``points_per_second`` end to end, the failure reasons counted, the guess
used) and ``DIR/overview.png`` (valid mask and ZNCC over the left image).
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import click

CAL_KEYS = ("image_width", "image_height", "K_left", "dist_left", "K_right", "dist_right", "R", "T")


def read_image(path: Path, what: str):
    """A single-channel image of any depth (8/16-bit PNG/TIFF, 32-bit float TIFF/EXR...)."""
    import cv2
    import numpy as np

    from peghole_cli.errors import InputError

    if not path.is_file():
        raise InputError(f"{what} image {path}: no such file")
    img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(f"{what} image {path}: not an image OpenCV can read")
    if img.ndim == 3:
        if img.shape[2] == 4:
            img = img[:, :, :3]
        if img.shape[2] == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
        else:
            img = img[:, :, 0]
    if img.dtype == np.bool_ or img.size == 0:
        raise InputError(f"{what} image {path}: empty or binary")
    return img


def read_calibration(path: Path):
    """`StereoRig` from an OpenCV FileStorage file (the calibrate stage's calibration.yml)."""
    import cv2
    import numpy as np

    from peghole_cli.dic import StereoRig
    from peghole_cli.errors import InputError

    if not path.is_file():
        raise InputError(f"calibration {path}: no such file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        ok = fs.isOpened()
    except (cv2.error, SystemError):  # a file cv2 cannot parse raises from the constructor
        ok = False
    if not ok:
        raise InputError(f"calibration {path}: not an OpenCV FileStorage file (YAML/XML/JSON)")
    try:
        vals = {}
        for k in CAL_KEYS:
            node = fs.getNode(k)
            if node.empty():
                raise InputError(f"calibration {path}: missing {k} (needs {', '.join(CAL_KEYS)})")
            vals[k] = node.real() if k.startswith("image_") else node.mat()
            if vals[k] is None:
                raise InputError(f"calibration {path}: {k} is not a matrix")
    finally:
        fs.release()
    size = (int(vals["image_width"]), int(vals["image_height"]))
    K_l, K_r = np.asarray(vals["K_left"], float), np.asarray(vals["K_right"], float)
    R, T = np.asarray(vals["R"], float), np.asarray(vals["T"], float).reshape(-1)
    for name, K_ in (("K_left", K_l), ("K_right", K_r)):
        if K_.shape != (3, 3) or not (K_[0, 0] > 0 and K_[1, 1] > 0):
            raise InputError(f"calibration {path}: {name} must be a 3x3 camera matrix")
    if (R.shape != (3, 3) or abs(np.linalg.det(R) - 1) > 1e-3
            or np.abs(R @ R.T - np.eye(3)).max() > 1e-3):
        raise InputError(f"calibration {path}: R must be a 3x3 rotation matrix")
    if T.shape != (3,) or not np.linalg.norm(T) > 0:
        raise InputError(f"calibration {path}: T must be a non-zero 3-vector")
    if min(size) <= 0:
        raise InputError(f"calibration {path}: image_width / image_height must be positive")
    dist = [np.asarray(vals[k], float).ravel() for k in ("dist_left", "dist_right")]
    return StereoRig(K_l, dist[0], K_r, dist[1], R, T, size)


def overview_png(path: Path, image, pts, valid, zncc, step: int, zncc_min: float) -> None:
    """Two panels over the (greyed) left image: valid (green) / invalid (red) points, and the
    ZNCC of the valid ones (colour map from ``zncc_min`` to 1)."""
    import cv2
    import numpy as np

    from peghole_cli.dic.bspline import normalise_image

    g = normalise_image(image).image.clip(0, 255).astype(np.uint8)
    base = cv2.cvtColor((g * 0.6).astype(np.uint8), cv2.COLOR_GRAY2BGR)
    a, b = base.copy(), base.copy()
    h = max(1, step // 2)
    t = np.clip((zncc - zncc_min) / max(1e-6, 1.0 - zncc_min), 0, 1)
    cols = cv2.applyColorMap((t * 255).astype(np.uint8).reshape(-1, 1), cv2.COLORMAP_VIRIDIS)
    for (x, y), ok, c in zip(np.rint(pts).astype(int), valid, cols[:, 0]):
        p0, p1 = (x - h, y - h), (x + h - (step % 2 == 0), y + h - (step % 2 == 0))
        cv2.rectangle(a, p0, p1, (60, 200, 60) if ok else (40, 40, 220), -1)
        if ok:
            cv2.rectangle(b, p0, p1, tuple(int(v) for v in c), -1)
    for img, text in ((a, "valid (green) / invalid (red)"), (b, f"ZNCC {zncc_min:g}..1")):
        cv2.putText(img, text, (8, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (255, 255, 255), 1)
    cv2.imwrite(str(path), np.hstack([a, b]))


@click.command("dic")
@click.argument("left", type=click.Path(path_type=Path))
@click.argument("right", type=click.Path(path_type=Path))
@click.option("--calibration", "cal_path", type=click.Path(path_type=Path), default=None,
              help="Stereo calibration, OpenCV FileStorage (image_width, image_height, K_left, "
                   "dist_left, K_right, dist_right, R, T), e.g. calibrate/calibration.yml.")
@click.option("--out", "out_dir", type=click.Path(path_type=Path), required=True,
              help="Output folder.")
@click.option("--roi", "roi_path", type=click.Path(path_type=Path), default=None,
              help="Mask image of the left (reference) image: non-zero where the surface is.")
@click.option("--step", type=int, default=5, show_default=True, help="Grid pitch, pixels.")
@click.option("--subset", type=int, default=21, show_default=True,
              help="Subset side, pixels (odd).")
@click.option("--shape", type=click.Choice(["quadratic", "affine"]), default=None,
              help="Shape function (default: quadratic for stereo, affine for --2d).")
@click.option("--zncc-min", type=float, default=0.9, show_default=True)
@click.option("--epipolar-tol", type=float, default=1.0, show_default=True,
              help="Stereo: largest distance of a match from its epipolar line, pixels.")
@click.option("--2d", "two_d", is_flag=True,
              help="2-D DIC: RIGHT is the deformed image of LEFT (no calibration, no 3-D).")
@click.option("--threads", type=int, default=None, help="Threads (default: all cores).")
def dic_cmd(left, right, cal_path, out_dir, roi_path, step, subset, shape, zncc_min,
            epipolar_tol, two_d, threads):  # fmt: skip
    """Stereo DIC of your own image pair (or 2-D DIC with --2d): 8/12/16-bit or float images.

    Exit codes: 0 done, 1 no point matched, 2 bad input.
    """
    import numpy as np

    from peghole_cli.dic import Reason, correlate, grid_points, reconstruct_pair, write_ply
    from peghole_cli.dic.stereo import epipolar_distance_px, feature_guess
    from peghole_cli.errors import InputError, TaskFailed

    if step < 1:
        raise InputError(f"--step must be >= 1 pixel, got {step}")
    if subset < 5 or subset % 2 == 0:
        raise InputError(f"--subset must be an odd number of pixels >= 5, got {subset}")
    if not 0.0 < zncc_min < 1.0:
        raise InputError(f"--zncc-min must lie in (0, 1), got {zncc_min}")
    if not epipolar_tol > 0:
        raise InputError(f"--epipolar-tol must be > 0 pixels, got {epipolar_tol}")
    if two_d and cal_path is not None:
        raise InputError("--2d takes no --calibration (a 2-D pair has no camera model)")
    if not two_d and cal_path is None:
        raise InputError("stereo DIC needs --calibration CAL.yml (or --2d for a 2-D pair)")
    L = read_image(left, "left")
    R = read_image(right, "right")
    if L.shape != R.shape:
        raise InputError(f"left {L.shape[1]}x{L.shape[0]} and right {R.shape[1]}x{R.shape[0]} "
                         "images differ in size")  # fmt: skip
    rig = None if two_d else read_calibration(cal_path)
    if rig is not None and tuple(rig.size) != (L.shape[1], L.shape[0]):
        raise InputError(f"the images are {L.shape[1]}x{L.shape[0]} but {cal_path} is for "
                         f"{rig.size[0]}x{rig.size[1]}")  # fmt: skip
    mask = None
    if roi_path is not None:
        m = read_image(roi_path, "ROI")
        if m.shape != L.shape:
            raise InputError(f"ROI {roi_path} is {m.shape[1]}x{m.shape[0]}, the left image "
                             f"{L.shape[1]}x{L.shape[0]}")  # fmt: skip
        mask = m > 0
        if not mask.any():
            raise InputError(f"ROI {roi_path} is empty (no non-zero pixel)")
    shape = shape or ("affine" if two_d else "quadratic")
    out_dir.mkdir(parents=True, exist_ok=True)

    steps = ["guess + correlate", "triangulate", "write"]
    t0 = time.perf_counter()
    summary: dict = {"mode": "2d" if two_d else "stereo", "left": str(left), "right": str(right),
                     "image_size": [L.shape[1], L.shape[0]], "dtype": str(L.dtype),
                     "step_px": step, "subset_px": subset, "shape": shape,
                     "zncc_min": zncc_min}  # fmt: skip
    with click.progressbar(length=len(steps), label="dic", file=sys.stderr,
                           item_show_func=lambda s: s) as bar:  # fmt: skip
        bar.update(0, steps[0])
        params: np.ndarray | None = None
        try:
            if two_d:
                pts = grid_points(L.shape, step=step, subset=subset, roi=_roi_box(mask, 0))
                try:
                    fg = feature_guess(L, R, pts, None, mask=mask)
                    init, prio, how = fg.params, fg.priority, "features"
                except ValueError:
                    init, prio, how = None, None, "search"
                res = correlate(L, R, pts, subset=subset, shape=shape, initial=init, mask=mask,
                                zncc_min=zncc_min, seed_priority=prio,
                                num_threads=threads)  # fmt: skip
                left_xy, right_xy, zncc, valid = pts, res.points, res.zncc, res.valid
                reason, params = res.reason, res.params
                xyz = np.full((len(pts), 3), np.nan)
                summary["guess"] = how
                counts = res.reason_counts()
            else:
                pc = reconstruct_pair(L, R, rig, step=step, subset=subset, shape=shape,
                                      roi=_roi_box(mask, 0), mask=mask, zncc_min=zncc_min,
                                      epipolar_tol_px=epipolar_tol,
                                      num_threads=threads)  # fmt: skip
                left_xy, right_xy, zncc, valid = pc.uv_left, pc.uv_right, pc.zncc, pc.valid
                pc_reason, stats = pc.reason, pc.stats
                # reconstruct_pair always reports why each point failed and what it measured
                assert pc_reason is not None and stats is not None
                reason, xyz = pc_reason, pc.xyz
                counts = dict(stats["reasons"])
                summary.update({k: v for k, v in stats.items() if k != "reasons"})
        except ValueError as exc:
            raise InputError(str(exc)) from None
        t_dic = time.perf_counter() - t0
        bar.update(1, steps[1])
        if not two_d:
            epi = epipolar_distance_px(left_xy[valid], right_xy[valid], rig)
            summary["epipolar_distance_px_median"] = float(np.median(epi)) if len(epi) else None
            summary["epipolar_distance_px_p99"] = (float(np.percentile(epi, 99)) if len(epi)
                                                   else None)
            bad_z = int(np.sum((reason == Reason.OK) & ~valid))
            if bad_z:
                counts["BEHIND_CAMERA"] = bad_z
                counts["OK"] = counts.get("OK", 0) - bad_z
        bar.update(1, steps[2])
        n = len(left_xy)
        summary.update({
            "n_points": int(n), "n_valid": int(valid.sum()),
            "valid_fraction": float(valid.mean()), "points_per_second": n / max(t_dic, 1e-9),
            "time_s": t_dic, "failure_reasons": {k: v for k, v in counts.items() if k != "OK"},
        })  # fmt: skip
        names = np.array([r.name for r in Reason])
        arrays = {"left_xy": left_xy, "right_xy": right_xy, "zncc": zncc, "valid": valid,
                  "xyz": xyz, "reason": reason, "reason_names": names}
        if params is not None:
            arrays["params"] = params
        # numpy's stub lets a ** mapping reach its allow_pickle keyword; these are arrays
        np.savez_compressed(out_dir / "dic.npz", **arrays)  # type: ignore[arg-type]
        if not two_d:
            k = valid
            write_ply(out_dir / "points.ply", {
                "x": xyz[k, 0], "y": xyz[k, 1], "z": xyz[k, 2],
                "zncc": zncc[k].astype(np.float32),
                "u": left_xy[k, 0].astype(np.float32), "v": left_xy[k, 1].astype(np.float32),
                "u_right": right_xy[k, 0].astype(np.float32),
                "v_right": right_xy[k, 1].astype(np.float32),
            })  # fmt: skip
        overview_png(out_dir / "overview.png", L, left_xy, valid, zncc, step, zncc_min)
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        bar.update(1, "done")
    click.echo(f"{int(valid.sum())} of {n} points valid ({100 * valid.mean():.1f} %), "
               f"{summary['points_per_second']:,.0f} points/s; "
               + (", ".join(f"{k} {v}" for k, v in summary["failure_reasons"].items())
                  or "no failures")
               + f" -> {out_dir}")  # fmt: skip
    if not valid.any():
        raise TaskFailed("no point matched (see summary.json's failure_reasons)")
    return 0


def _roi_box(mask, margin):
    """(x0, y0, x1, y1) box of the mask's True pixels grown by ``margin``; None: no mask."""
    import numpy as np

    if mask is None:
        return None
    ys, xs = np.nonzero(mask)
    h, w = mask.shape
    return (max(int(xs.min()) - margin, 0), max(int(ys.min()) - margin, 0),
            min(int(xs.max()) + margin, w - 1), min(int(ys.max()) + margin, h - 1))  # fmt: skip
