"""Plan the scan for a config and check the plan on random placements inside its uncertainty.

    python tools/plan_coverage.py [-c configs/default.yaml] [--set KEY=VALUE ...] [--n 500]

Prints the plan the planner chose (rings, views, planning time) and, over ``--n`` placements
drawn like the simulator draws them (`scene.world.sample_T_base_workpiece`), the least number
of views in which a hole centre is seen (both imagers, image margin; no incidence limit) and the
share of the part's CAD surface seen by >= 1 view.  Uses the nominal camera mount (the scan stage
uses the calibrated one).  A refusal prints its line and exits 2.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from peghole_cli.config import load_config  # noqa: E402
from peghole_cli.control.model import PandaModel  # noqa: E402
from peghole_cli.planning.views import ScanPlanError, nominal_surface_workpiece, plan_scan  # noqa: E402
from peghole_cli.scene.tool import T_left_right, nominal_T_flange_camera  # noqa: E402
from peghole_cli.scene.workpiece import hole_positions, make_profile  # noqa: E402
from peghole_cli.scene.world import sample_T_base_workpiece  # noqa: E402
from peghole_cli.vision import calibration as cal  # noqa: E402
from peghole_cli.vision.viewpoints import PinholeView, visibility  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("-c", "--config", default="configs/default.yaml")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--n", type=int, default=500, help="random placements to check")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    cfg = load_config(a.config, a.set)
    c = cfg.camera
    K = np.array([[c.fx_px, 0.0, (c.width_px - 1) / 2], [0.0, c.fy_px, (c.height_px - 1) / 2],
                  [0.0, 0.0, 1.0]])
    view = PinholeView(K, c.width_px, c.height_px, T_left_right(c))
    model = PandaModel.from_config(cfg)
    t0 = time.perf_counter()
    try:
        plan = plan_scan(cfg, model, view, nominal_T_flange_camera(c),
                         np.array(cfg.robot.q_home_rad))
    except ScanPlanError as exc:
        print(exc)
        return 2
    wall = time.perf_counter() - t0
    print(f"plan: {' + '.join(r.describe() for r in plan.rings)}; adapted {plan.adapted}, "
          f"{len(plan.q)} views, {plan.candidates} candidates in {wall:.2f} s; planner's own "
          f"check: surface >= {plan.worst_case_min_views} view(s), holes >= "
          f"{plan.hole_min_views} views")
    prof = make_profile(cfg.scene.workpiece)
    T_w_h = [prof.T_workpiece_surface(s, y) for s, y in hole_positions(cfg.scene.workpiece, prof)]
    p_w = nominal_surface_workpiece(cfg, n_s=41, n_y=17)
    rng = np.random.default_rng(a.seed)
    hole_min, surf_seen = [], []
    margin = cfg.scan.image_margin_px
    for _ in range(a.n):
        T_bw = sample_T_base_workpiece(cfg.scene.placement, cfg.scene.table_height_m, rng)
        holes = np.array([(T_bw @ T)[:3, 3] for T in T_w_h])
        hole_min.append(int(visibility(view, plan.T_base_cams, holes, margin).sum(axis=0).min()))
        seen = visibility(view, plan.T_base_cams, cal.transform(T_bw, p_w), margin).any(axis=0)
        surf_seen.append(float(seen.mean()))
    h = np.array(hole_min)
    print(f"{a.n} random placements: holes seen in >= 2 views in {np.mean(h >= 2):.1%} "
          f"(least {h.min()}, median {np.median(h):g}); surface seen: least {min(surf_seen):.1%}, "
          f"all of it in {np.mean(np.array(surf_seen) == 1.0):.1%} of the placements")
    return 0


if __name__ == "__main__":
    sys.exit(main())
