"""Why a hole is localized badly: per image of each hole, against the simulator's truth.

    .venv/bin/python tools/diag_holes.py RUN_DIR [RUN_DIR ...] [--holes 0,1] [--min-lat 0]

For each hole (true index) of each run (a simulated run with calibrate/ scan/ detect/ and
localize/): per image it was detected in, the obliquity (angle between the viewing ray and the
true axis), the distance, the detection centroid's error against the true image-ellipse centre
[px] and its lateral equivalent [mm], and a rim fit of that one image on the TRUE surface with
the TRUE camera pose [mm across the axis]; then the rim fit of all its images on the true
surface and cameras (what the image measurements alone give).  Metrics only: ground truth.

"True" camera: the views' measured flange poses, the simulator's camera mount and the CALIBRATED
intrinsics and stereo extrinsics, so its rim fits carry the calibration's and the kinematics'
errors (a few hundredths of a mm on some placements): compare images and variants within one
run, and judge the pipeline itself with tools/eval_localize.py.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from peghole_cli.artefacts import load_rig, load_views, read_gray
from peghole_cli.config import load_config
from peghole_cli.scene.world import build_scene
from peghole_cli.vision import calibration as cal
from peghole_cli.vision import localize as loc


def true_surface(T_base_hole: np.ndarray, curvature_x: float) -> loc.LocalSurface:
    """The true top surface around a hole: the hole frame's tangent plane bent along its x
    (the profile tangent) with ``curvature_x`` [1/m] (0: flat)."""
    c = np.zeros(6)
    c[3] = 0.5 * curvature_x
    return loc.LocalSurface(T_base_hole[:3, 3].copy(), T_base_hole[:3, :3].copy(), c, 0.0, 0, 0)


def lateral_mm(p, T_base_hole) -> float:
    e = np.asarray(p) - T_base_hole[:3, 3]
    a = T_base_hole[:3, 2]
    return float(np.linalg.norm(e - a * (e @ a)) * 1e3)


def lateral_vec_mm(p, T_base_hole) -> np.ndarray:
    e = (np.asarray(p) - T_base_hole[:3, 3]) @ T_base_hole[:3, :3]
    return e[:2] * 1e3


def main(argv: list[str]) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("runs", nargs="+", type=Path)
    ap.add_argument("--holes", default="")
    ap.add_argument("--min-lat", type=float, default=0.0)
    args = ap.parse_args(argv)
    want = {int(h) for h in args.holes.split(",") if h}
    for run in args.runs:
        config = load_config(run / "config.yaml", [])
        rig, _ = load_rig(run / "calibrate")
        views = load_views(run / "scan")
        holes = json.loads((run / "localize" / "holes.json").read_text())["holes"]
        gt = build_scene(config).ground_truth(True)
        wcfg = config.scene.workpiece
        r = 0.5 * wcfg.hole_diameter_m
        T_true = np.array([h.T_base_hole for h in gt.holes])
        for h in holes:
            p = np.asarray(h["p_base_m"])
            j = int(np.argmin(np.linalg.norm(T_true[:, :3, 3] - p, axis=1)))
            if want and j not in want:
                continue
            Th = T_true[j]
            lat = lateral_mm(p, Th)
            if lat < args.min_lat:
                continue
            spot = j  # HOLE_SPOTS order = true index
            curv = 1.0 / wcfg.bend_radius_m if spot == 2 and wcfg.bend_angle_deg > 0 else 0.0
            surf = true_surface(Th, curv)
            rim_l = lateral_vec_mm(h["p_base_m_rim"], Th) if h.get("p_base_m_rim") else None
            rays_l = lateral_vec_mm(h["p_base_m_rays"], Th)
            print(f"{run.name} hole id {h['id']} true {j}: lat {lat:.3f} mm sigma "
                  f"{h['sigma_lateral_mm']:.3f}  rays {np.round(rays_l, 3)}  rim "
                  f"{None if rim_l is None else np.round(rim_l, 3)}  (x = along profile)")
            ims = []
            for ob in h["observations"]:
                v = views[ob["view"]]
                T_bc = v.T_base_flange @ gt.T_flange_camera
                T_cb = cal.inv(T_bc)
                if ob["side"] == "right":
                    T_cb = rig.T_right_left @ T_cb
                cam = rig.camera(ob["side"])
                o = cal.inv(T_cb)[:3, 3]
                ray = o - Th[:3, 3]
                dist = np.linalg.norm(ray)
                obl = np.degrees(np.arccos(ray @ Th[:3, 2] / dist))
                rim3 = loc.hole_rim(surf, Th[:3, 3], r)
                q = rim3 @ T_cb[:3, :3].T + T_cb[:3, 3]
                uv_rim = cam.project(q)
                ell = loc.conic_centre(uv_rim)
                uv_c = cam.project((Th[:3, 3] @ T_cb[:3, :3].T + T_cb[:3, 3])[None])[0]
                d_px = np.asarray(ob["centroid_xy"]) - ell
                mm_per_px = dist / cam.K[0, 0] * 1e3
                gray = read_gray(v.left if ob["side"] == "left" else v.right).astype(float)
                im = loc.RimImage(gray, T_cb, cam)
                ims.append(im)
                try:
                    f1 = loc.fit_hole_rim([im], surf, Th[:3, 3], r, min_edges=12)
                    e1 = lateral_vec_mm(f1.centre, Th)
                    s1 = f"rim1 {np.round(e1, 3)} ({np.linalg.norm(e1):.3f}) n {f1.n_edges}"
                except (ValueError, np.linalg.LinAlgError) as exc:
                    s1 = f"rim1 failed {exc}"
                d_mm = np.linalg.norm(d_px) * mm_per_px
                print(f"   v{ob['view']} {ob['side']:5s} obl {obl:5.1f} dist {dist * 1e3:5.0f}"
                      f"  centroid-ellipse {np.round(d_px, 2)} px ({d_mm:.3f} mm)"
                      f"  ell-centre {np.round(ell - uv_c, 2)} px  {s1}")
            try:
                fa = loc.fit_hole_rim(ims, surf, Th[:3, 3], r)
                ea = lateral_vec_mm(fa.centre, Th)
                print(f"   all images, true surface + cameras: rim {np.round(ea, 3)} "
                      f"({np.linalg.norm(ea):.3f} mm) n_edges {fa.n_edges}/{fa.n_profiles}")
            except (ValueError, np.linalg.LinAlgError) as exc:
                print(f"   all images: failed {exc}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
