"""Hole localisation from the detections and the reconstruction (paper §III-B, eqs. 4-5).

1. Per view, the left and right sub-pixel centroids of the detections are paired by the
   epipolar constraint and by the depth of the reconstructed surface behind the left one, and
   triangulated (view k's left camera frame); a left centroid without a partner is cut with that
   surface instead.  All are moved into view 0's frame by the merge transforms and clustered by
   distance: one cluster per hole (`merge_duplicates` joins clusters that end on one hole).
2. Around each hole a robust quadric height field is fitted to the merged surface in the annulus
   ``annulus_m`` (the hole itself has no surface); its normal at the centre is the hole axis,
   signed towards the cameras that saw it (outward).
3. Each view's left and right viewing rays through the centroid (corrected for the perspective
   shift of a circle's image centre) are cut with that view's own fitted surface and the points
   fused by a robust mean over views and imagers (``centre_method="ray_surface"``; the
   triangulated centroids are kept for comparison).
4. From there, the model-based multi-view rim fit (`vision.localize.fit_hole_rim`): the circle
   of the nominal ``hole_diameter_m`` on the fitted surface, projected into every image the hole
   was detected in, fitted to the hole -> paper transitions along its normals, one-sided (a
   speckle touching the rim only moves a transition outward), each transition taken at the foot
   of its edge (``rim_edge_level``: ink near the rim, within the blur, moves the half-level
   crossing outward, the foot hardly).  The centroids are biased by such speckles alike in every
   view; the rim fit far less.  Not used where it fails or moves the centre more than
   `RIM_MAX_MOVE_M`.
5. Where the rim fit's and the rays' centres agree within ``rim_fusion_gate_m`` (0.05 mm) the
   centre is their weighted mean (``rim_weight``) on the fitted surface; farther apart, one of
   them is off (ink on the rim biases the centroids alike in every view, up to 0.25 mm, and the
   rim fit where it leaves few clean edges) and they are weighted by inverse variances from
   the rays' scatter over the views and the rim fit's uncertainty and coverage (`far_weight`).
   The lateral sigma (`sigma_lateral`) grows with their disagreement and as the rim fit's share
   of clean edges drops.
6. Eq. (4): ``p_base = A_p* A_c^p p_cam0`` with the first view's flange pose and the calibrated
   hand-eye mount; eq. (5) for the axis.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from peghole_cli.artefacts import PointCloud, Reconstruction, ScanView, read_gray
from peghole_cli.camera import StereoRig
from peghole_cli.config import LocalizeConfig
from peghole_cli.dic.stereo import triangulate
from peghole_cli.errors import StageInputMissing, UserError
from peghole_cli.vision import calibration as cal
from peghole_cli.vision import localize as loc
from peghole_cli.vision.hole_ids import HoleModel, register

DEPTH_RANGE_M = (0.1, 2.0)
SURFACE_WINDOW_PX = 60.0
"""Pixel radius around a centroid whose DIC points give the surface depth behind it."""
RIM_MAX_MOVE_M = 1.5e-3
"""A rim fit that moves the centre farther than this from the centroid rays' estimate (about
3 px; the centroids are biased by at most ~1 px) has locked onto something else: not used."""

SIGMA_GAP_FACTOR = 0.2
"""Share of the rim/rays disagreement in a hole's lateral sigma (`sigma_lateral`), set so that
the lateral errors fall within 2 sigma about 95 % of the time (measured over simulated
placements: README, localize)."""

RIM_COVERAGE_CLEAN = 0.45
SIGMA_COVERAGE_M = 2e-5
"""The rim fit's share of usable edge profiles (`RimFit.n_edges` / ``n_profiles``) is about
RIM_COVERAGE_CLEAN or more around a hole with little ink on its rim and drops to 0.15 where ink
lines much of it; the fit then rests on a few clean stretches and the same painted ink biases it
in every view alike, which its residual sigma cannot see.  So `sigma_lateral` adds
SIGMA_COVERAGE_M per unit of ``RIM_COVERAGE_CLEAN / coverage - 1`` (0.04 mm at coverage 0.15;
fitted with `SIGMA_GAP_FACTOR` for ~95 % of the lateral errors within 2 sigma: README,
localize)."""

Log = Callable[[str], None]
Images = Callable[[int, str], np.ndarray]


@dataclass
class Observation:
    """One centroid of one hole in one image."""

    view: int
    side: str
    uv: np.ndarray
    sigma_px: float
    detection: int


@dataclass
class Group:
    """The observations of one hole in one view (a stereo pair or a lone centroid)."""

    view: int
    obs: list[Observation]
    p_cam: np.ndarray  # its point in view k's frame (triangulated or ray x surface)
    triangulated: bool
    p0: np.ndarray = field(default_factory=lambda: np.full(3, np.nan))  # in view 0's frame


@dataclass
class Hole:
    groups: list[Group]
    p0: np.ndarray
    a0: np.ndarray
    p0_triangulated: np.ndarray
    uncertainty_m: float
    axis_uncertainty_deg: float
    surface_rms_m: float
    ray_points0: np.ndarray
    n_views: int
    p0_rays: np.ndarray  # the centroid rays' centre (the rim fit's start)
    rim: loc.RimFit | None  # None: the rim fit failed or is off; p0 is then p0_rays
    sigma_lateral_m: float = float("nan")  # 1-sigma of the centre across the axis


@dataclass(frozen=True)
class Localization:
    """What `localize_holes` found.

    Attributes:
      target: index of the hole to insert into; T_base_camera0: eq. (4);
      records: ``holes.json``'s hole entries (base frame, sorted by model id);
      holes: the estimates behind them (view 0's frame); groups: every view's observations;
      n_merged: clusters joined because they ended on one hole.
    """

    target: int
    T_base_camera0: np.ndarray
    records: list[dict]
    holes: list[Hole]
    groups: list[Group]
    n_merged: int

    def document(self) -> dict:
        """The ``holes.json`` document."""
        return {"target": self.target, "target_hole": self.target,
                "target_id": self.records[self.target]["id"], "frame": "base",
                "T_base_camera0": self.T_base_camera0, "holes": self.records}

    def metrics(self) -> dict:
        return {"n_holes": len(self.records), "target_hole": self.target,
                "hole_id": [h["id"] for h in self.records],
                "hole_uncertainty_mm": [h["uncertainty_mm"] for h in self.records],
                "hole_sigma_lateral_mm": [h["sigma_lateral_mm"] for h in self.records],
                "hole_n_views": [h["n_views"] for h in self.records],
                "n_stereo_pairs": sum(g.triangulated for g in self.groups),
                "n_lone_centroids": sum(not g.triangulated for g in self.groups),
                "n_rim_fits": sum(h.rim is not None for h in self.holes),
                "n_merged_duplicates": self.n_merged}


def localize_holes(rig: StereoRig, T_flange_camera: np.ndarray, views: list[ScanView],
                   detections: list[tuple[list[dict], list[dict]]], rec: Reconstruction,
                   sec: LocalizeConfig, log: Log = print, model: HoleModel | None = None
                   ) -> Localization:
    """Every detected hole's centre and axis in the base frame, and the target hole.

    ``detections``: per view, the (left, right) image's detections; ``rec``: the views'
    clouds and merge transforms; ``model``: the workpiece's holes, which number the localized
    ones (`vision.hole_ids`; without it every ``id`` is None).  Raises `UserError` when no hole
    is found."""
    if len(rec.T_cam0_camk) != len(views):
        raise StageInputMissing(f"reconstruct has {len(rec.T_cam0_camk)} views but scan has "
                        f"{len(views)}")
    T_0k, clouds = rec.T_cam0_camk, rec.clouds
    groups: list[Group] = []
    for k, (dl, dr) in enumerate(detections):
        for g in view_groups(k, clouds[k], dl, dr, rig, sec):
            g.p0 = cal.transform(T_0k[k], g.p_cam[None])[0]
            groups.append(g)
    labels = loc.cluster_points(np.array([g.p0 for g in groups]).reshape(-1, 3),
                                sec.cluster_radius_m)
    cache: dict[tuple[int, str], np.ndarray] = {}

    def images(view: int, side: str) -> np.ndarray:
        if (view, side) not in cache:
            path = views[view].left if side == "left" else views[view].right
            cache[view, side] = read_gray(path).astype(np.float64)
        return cache[view, side]

    def locate(members: list[Group]) -> Hole | None:
        try:
            return localize_hole(members, clouds, T_0k, rec.xyz0, rig, sec,
                                 rec.merge_error_mm_mean, images, log)
        except ValueError as exc:
            log(f"a hole seen in views {sorted({g.view for g in members})} was dropped: {exc}")
            return None

    n_clusters = labels.max() + 1 if len(labels) else 0
    holes = [h for h in (locate([g for g, lb in zip(groups, labels, strict=False) if lb == lab])
                         for lab in range(n_clusters)) if h is not None]
    holes, n_merged = merge_duplicates(holes, duplicate_distance_m(sec), locate, log)
    T_b0 = loc.T_base_camera0(views[0].T_base_flange, T_flange_camera)
    records = hole_records(holes, T_b0, model, log)
    target = select_target(records, sec.target_hole)
    return Localization(target, T_b0, records, holes, groups, n_merged)


# ---------------------------------------------------------------------------- per view


def centroids(dets: list[dict]) -> tuple[np.ndarray, np.ndarray, list[int]]:
    """(N, 2) centroids, (N,) sigmas [px] and detection indices of the detections that have one."""
    uv, sig, idx = [], [], []
    for i, d in enumerate(dets):
        c = d.get("centroid_xy")
        if c is None:
            continue
        uv.append(c)
        s = d.get("centroid_sigma_px")
        sig.append(0.05 if s is None else float(s))
        idx.append(i)
    return np.asarray(uv, float).reshape(-1, 2), np.asarray(sig, float), idx


def surface_behind(cloud, uv: np.ndarray, o: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Where the ray (o, d) meets the plane of the view's DIC points around left pixel ``uv``
    (NaN if too few): the depth check of stereo matching, and a lone centroid's 3-D point."""
    sel = np.linalg.norm(cloud.uv_left - uv, axis=1) <= SURFACE_WINDOW_PX
    P = cloud.xyz[sel & cloud.valid]
    if len(P) < 10:
        return np.full(3, np.nan)
    c = np.median(P, axis=0)
    n = np.linalg.svd(P - P.mean(0), full_matrices=False)[2][2]
    den = d @ n
    if abs(den) < 1e-6:
        return np.full(3, np.nan)
    return o + ((c - o) @ n) / den * d


def view_groups(k: int, cloud: PointCloud, dets_l: list[dict], dets_r: list[dict],
                rig: StereoRig, sec: LocalizeConfig) -> list[Group]:
    """The stereo pairs and lone left centroids of view ``k`` with their 3-D points (frame k)."""
    uv_l, sig_l, idx_l = centroids(dets_l)
    uv_r, sig_r, idx_r = centroids(dets_r)
    o_l, d_l = rig.rays_in_left(uv_l, "left") if len(uv_l) else (np.zeros((0, 3)),) * 2
    behind = np.array([surface_behind(cloud, uv_l[i], o_l[i], d_l[i])
                       for i in range(len(uv_l))]).reshape(-1, 3)
    z_exp = behind[:, 2]
    pairs = loc.match_stereo(uv_l, uv_r, rig, max_epipolar_px=sec.max_epipolar_px,
                             depth_range_m=DEPTH_RANGE_M, expected_depth_m=z_exp,
                             max_depth_error_m=sec.max_depth_error_m)
    groups = []
    paired = {i for i, _ in pairs}
    for i, j in pairs:
        p = triangulate(uv_l[i : i + 1], uv_r[j : j + 1], rig)[0]
        groups.append(Group(k, [Observation(k, "left", uv_l[i], sig_l[i], idx_l[i]),
                                Observation(k, "right", uv_r[j], sig_r[j], idx_r[j])], p, True))
    for i in range(len(uv_l)):
        if i not in paired and np.isfinite(behind[i]).all():
            groups.append(Group(k, [Observation(k, "left", uv_l[i], sig_l[i], idx_l[i])],
                                behind[i], False))
    return groups


# ---------------------------------------------------------------------------- per hole


def fit_surface(points: np.ndarray, centre: np.ndarray, sec: LocalizeConfig,
                hint: np.ndarray) -> loc.LocalSurface:
    r_in, r_out = sec.annulus_m
    return loc.fit_local_surface(points, centre, r_in, r_out, normal_hint=hint,
                                 quadratic=sec.surface_model == "quadric")


def ray_points(hole_groups: list[Group], centre0: np.ndarray, clouds: list[PointCloud],
               T_0k: list[np.ndarray], surf0: loc.LocalSurface, rig: StereoRig,
               sec: LocalizeConfig) -> tuple[np.ndarray, np.ndarray]:
    """Each observation's corrected viewing ray cut with its own view's surface, frame 0.

    Returns (points (M, 3), per-point lateral sigma [m], per-view surfaces)."""
    out, sig = [], []
    for g in hole_groups:
        T_k0 = cal.inv(T_0k[g.view])
        c_k = cal.transform(T_k0, centre0[None])[0]
        try:
            surf = fit_surface(clouds[g.view].xyz[clouds[g.view].valid], c_k, sec,
                               T_k0[:3, :3] @ surf0.normal_at(surf0.project(centre0)))
        except ValueError:  # the view's own ring is too sparse: the merged one, moved
            surf = None
        for ob in g.obs:
            cam = rig.camera(ob.side)
            R, o = rig.pose_in_left(ob.side)
            uv_u = cam.undistort(ob.uv)[0]
            n_k = (surf.normal_at(surf.project(c_k)) if surf is not None
                   else T_k0[:3, :3] @ surf0.normal_at(surf0.project(centre0)))
            if sec.hole_diameter_m > 0:
                uv_u = uv_u + loc.circle_centre_shift_px(c_k, n_k, 0.5 * sec.hole_diameter_m,
                                                         cam, R, o)
            d = R @ cam.pinhole_rays(uv_u)[0]
            if surf is not None:
                p_k = surf.intersect(o, d)
                p0 = cal.transform(T_0k[g.view], p_k[None])[0]
            else:
                T = T_0k[g.view]
                p0 = surf0.intersect(T[:3, :3] @ o + T[:3, 3], T[:3, :3] @ d)
            out.append(p0)
            sig.append(ob.sigma_px * np.linalg.norm(p0 - cal.transform(T_0k[g.view], o[None])[0])
                       / cam.K[0, 0])
    return np.asarray(out), np.asarray(sig)


def corrected_triangulation(g: Group, T_0k: list[np.ndarray], rig: StereoRig,
                            surf0: loc.LocalSurface, sec: LocalizeConfig) -> np.ndarray:
    """A stereo pair's centroids with the perspective shift removed, triangulated, frame 0."""
    if not g.triangulated:
        return np.full(3, np.nan)
    T_k0 = cal.inv(T_0k[g.view])
    c_k = cal.transform(T_k0, g.p0[None])[0]
    n_k = T_k0[:3, :3] @ surf0.normal_at(surf0.project(g.p0))
    uvs = []
    for ob in g.obs:
        cam = rig.camera(ob.side)
        R, o = rig.pose_in_left(ob.side)
        uv_u = cam.undistort(ob.uv)[0]
        if sec.hole_diameter_m > 0:
            uv_u = uv_u + loc.circle_centre_shift_px(c_k, n_k, 0.5 * sec.hole_diameter_m, cam,
                                                     R, o)
        uvs.append(uv_u)
    p_k = triangulate(uvs[0][None], uvs[1][None], rig.without_distortion())[0]
    return cal.transform(T_0k[g.view], p_k[None])[0]


def localize_hole(hole_groups: list[Group], clouds: list[PointCloud], T_0k: list[np.ndarray],
                  xyz0: np.ndarray, rig: StereoRig, sec: LocalizeConfig, merge_mm: float | None,
                  images: Images | None = None, log: Log = print) -> Hole:
    """One hole from its observations (steps 2-5, view 0's frame).  Raises ValueError where the
    surface around it is too sparse to fit."""
    tri = [g.p0 for g in hole_groups if g.triangulated]
    centre, _ = loc.robust_mean(np.array(tri if tri else [g.p0 for g in hole_groups]))
    cam_centres = np.array([T_0k[g.view][:3, 3] for g in hole_groups])
    hint = (cam_centres - centre).mean(0)
    surf0 = rays = sig = None
    for _ in range(3):  # the ring follows the centre, the centre the surface
        surf0 = fit_surface(xyz0, centre, sec, hint)
        rays, sig = ray_points(hole_groups, centre, clouds, T_0k, surf0, rig, sec)
        new, w = loc.robust_mean(rays)
        if sec.centre_method == "triangulation" and tri:
            new, _ = loc.robust_mean(np.array(
                [corrected_triangulation(g, T_0k, rig, surf0, sec) for g in hole_groups
                 if g.triangulated]))
        moved = np.linalg.norm(new - centre)
        centre = new
        if moved < 1e-7:
            break
    assert surf0 is not None and rays is not None and sig is not None  # the loop ran
    p_rays = centre
    rim = None
    if images is not None and sec.hole_diameter_m > 0 and sec.centre_method == "ray_surface":
        rim = rim_fit(hole_groups, images, T_0k, rig, surf0, centre, sec, log)
        if rim is not None:  # again on the surface fitted about the rim's centre
            surf0 = fit_surface(xyz0, rim.centre, sec, hint)
            rim = rim_fit(hole_groups, images, T_0k, rig, surf0, rim.centre, sec, log) or rim
    unc, unc_deg = uncertainty(rays, sig, surf0, sec, hole_groups, merge_mm, rim)
    coverage = None if rim is None else rim.n_edges / max(rim.n_profiles, 1)
    if rim is not None and coverage is not None:
        # step 5: the two estimates fused (`LocalizeConfig.rim_weight`) on the fitted
        # surface; beyond `rim_fusion_gate_m` weighted by how disturbed each one looks
        axis = surf0.normal_at(surf0.project(rim.centre))
        w_far = far_weight(rays_scatter_m(rays, p_rays, axis), unc, coverage)
        centre, gap = fuse_centres(rim.centre, p_rays, surf0, sec.rim_weight,
                                   sec.rim_fusion_gate_m, w_far)
        if gap > sec.rim_fusion_gate_m:
            log(f"the centroid rays of the hole at {np.round(rim.centre * 1e3, 1)} mm (view 0) "
                f"are {gap * 1e3:.2f} mm from its rim fit; weighting the rim fit {w_far:.2f}")
    a0 = surf0.normal_at(surf0.project(centre))
    if a0 @ hint < 0:
        a0 = -a0
    tri_c = [corrected_triangulation(g, T_0k, rig, surf0, sec) for g in hole_groups
             if g.triangulated]
    p_tri = loc.robust_mean(np.array(tri_c))[0] if tri_c else np.full(3, np.nan)
    return Hole(hole_groups, centre, a0, p_tri, unc, unc_deg, surf0.rms_m, rays,
                len({g.view for g in hole_groups}), p_rays, rim,
                sigma_lateral(unc, a0, p_rays, None if rim is None else rim.centre, coverage))


def sigma_lateral(unc_m: float, axis: np.ndarray, p_rays: np.ndarray,
                  p_rim: np.ndarray | None, rim_coverage: float | None = None) -> float:
    """1-sigma of the centre across the axis [m]: the model's `uncertainty`,
    ``SIGMA_GAP_FACTOR`` times the rim fit's and the rays' disagreement across the axis and the
    rim fit's coverage term (`SIGMA_COVERAGE_M`), in quadrature.

    The model alone is too optimistic where an estimate is off: ink on the rim biases every
    centroid alike, and a rim fit left with few clean edges alike in every view.  Their
    disagreement and the rim fit's share of clean edges are the per-hole measures of that."""
    if p_rim is None:
        return float(unc_m)
    d = np.asarray(p_rim, float) - np.asarray(p_rays, float)
    gap = float(np.linalg.norm(d - axis * (d @ axis)))
    cover = 0.0 if rim_coverage is None else coverage_sigma_m(rim_coverage)
    return float(np.sqrt(unc_m**2 + (SIGMA_GAP_FACTOR * gap) ** 2 + cover**2))


def rays_scatter_m(points: np.ndarray, centre: np.ndarray, axis: np.ndarray) -> float:
    """Rms distance across ``axis`` of the views' ray points from their ``centre`` [m]."""
    d = np.asarray(points, float).reshape(-1, 3) - np.asarray(centre, float)
    if len(d) < 2:
        return 0.0
    lat = d - np.outer(d @ axis, axis)
    return float(np.sqrt(np.mean(np.sum(lat**2, axis=1))))


def coverage_sigma_m(rim_coverage: float) -> float:
    """The rim fit's bias term for its share of clean edges (`SIGMA_COVERAGE_M`) [m]."""
    return SIGMA_COVERAGE_M * max(RIM_COVERAGE_CLEAN / max(rim_coverage, 1e-3) - 1.0, 0.0)


def far_weight(rays_scatter: float, unc_m: float, rim_coverage: float) -> float:
    """The rim fit's weight where it and the rays disagree beyond the gate: inverse variances,
    the rays' the scatter of the views' ray points across the axis (ink pulling each view's
    centroid its own way; not over sqrt(n), the pull has a common part), the rim fit's its
    model uncertainty and coverage term.  Measured: rim fit alone where the rays scatter by
    0.1-0.2 mm, about half and half where they agree to 0.03 mm and the rim fit kept 0.17 of
    its edges (README, localize)."""
    v_rays = rays_scatter**2
    v_rim = unc_m**2 + coverage_sigma_m(rim_coverage) ** 2
    return float(v_rays / (v_rays + v_rim)) if v_rays + v_rim > 0 else 1.0


def fuse_centres(p_rim: np.ndarray, p_rays: np.ndarray, surf, weight: float, gate_m: float,
                 far_weight: float = 1.0) -> tuple[np.ndarray, float]:
    """Step 5: ``surf.project(w p_rim + (1 - w) p_rays)`` with w = ``weight`` where the two are
    within ``gate_m``, else ``far_weight``.  Returns (centre, their distance)."""
    gap = float(np.linalg.norm(p_rim - p_rays))
    w = far_weight if gap > gate_m else weight
    if w >= 1.0:
        return np.asarray(p_rim, dtype=float).copy(), gap
    return surf.project(w * p_rim + (1.0 - w) * p_rays), gap


def duplicate_distance_m(sec: LocalizeConfig) -> float:
    """Two estimated holes closer than this are one: distinct holes are at least a diameter apart
    (centre to centre) or they would overlap."""
    return max(sec.hole_diameter_m, sec.cluster_radius_m)


def merge_duplicates(holes: list[Hole], distance_m: float, locate, log=print
                     ) -> tuple[list[Hole], int]:
    """Step 1: one view's first estimate can fall outside the clustering radius of the others (a
    stereo pair matched to the wrong partner, triangulated centimetres off) and start a cluster
    of its own, which the surface and rim fits then pull onto the same hole.  Holes whose
    refined centres are within ``distance_m`` are localized again from their joined views
    (``locate(groups) -> Hole | None``), until none are.  Returns (holes, number of merges)."""
    holes = list(holes)
    n = 0
    while True:
        pairs = sorted((float(np.linalg.norm(a.p0 - b.p0)), i, j)
                       for i, a in enumerate(holes) for j, b in enumerate(holes) if i < j)
        close = [(d, i, j) for d, i, j in pairs if d < distance_m]
        if not close:
            return holes, n
        _, i, j = close[0]
        a, b = holes[i], holes[j]
        log(f"holes at {np.round(a.p0 * 1e3, 1)} and {np.round(b.p0 * 1e3, 1)} mm (view 0), "
            f"seen in views {sorted({g.view for g in a.groups})} and "
            f"{sorted({g.view for g in b.groups})}, are one hole: localized again together")
        joined = locate(a.groups + b.groups)
        holes = [h for k, h in enumerate(holes) if k not in (i, j)]
        if joined is not None:
            holes.append(joined)
        n += 1


def rim_images(hole_groups, images, T_0k, rig) -> list[loc.RimImage]:
    """The images the hole was detected in, each with its camera in view 0's frame."""
    T_r_l = rig.T_right_left
    out = []
    for view, side in sorted({(o.view, o.side) for g in hole_groups for o in g.obs}):
        T_k0 = cal.inv(T_0k[view])
        if side == "left":
            out.append(loc.RimImage(images(view, side), T_k0, rig.left))
        else:
            out.append(loc.RimImage(images(view, side), T_r_l @ T_k0, rig.right))
    return out


def rim_fit(hole_groups: list[Group], images: Images, T_0k: list[np.ndarray], rig: StereoRig,
            surf0: loc.LocalSurface, centre: np.ndarray, sec: LocalizeConfig,
            log: Log) -> loc.RimFit | None:
    """The model-based rim fit from the rays' centre (`vision.localize.fit_hole_rim`), or None
    (logged) where it fails or runs away."""
    try:
        fit = loc.fit_hole_rim(rim_images(hole_groups, images, T_0k, rig), surf0, centre,
                               0.5 * sec.hole_diameter_m, edge_level=sec.rim_edge_level)
    except (ValueError, np.linalg.LinAlgError) as exc:
        log(f"rim fit of the hole at {np.round(centre * 1e3, 1)} mm (view 0) failed ({exc}); "
            f"keeping the centroid rays' centre")
        return None
    if fit.moved_m > RIM_MAX_MOVE_M:
        log(f"rim fit of the hole at {np.round(centre * 1e3, 1)} mm (view 0) moved it by "
            f"{fit.moved_m * 1e3:.2f} mm; keeping the centroid rays' centre")
        return None
    return fit


def uncertainty(rays, sig, surf, sec, groups, merge_mm, rim=None) -> tuple[float, float]:
    """1-σ of the centre [m] and of the axis [deg].

    Centre: scatter of the ray points about their mean and the centroids' own σ, both over
    √n; the surface height's σ; the merge error of the views' chains (k pairs for view k).
    Axis: the slope σ of a plane through n points at rms radius ρ: rms / (ρ √n)."""
    n = max(len(rays), 1)
    scatter = float(np.sqrt(np.mean(np.sum((rays - rays.mean(0)) ** 2, axis=1)))) if n > 1 else 0.0
    s_cent = float(np.sqrt(np.mean(sig**2))) if len(sig) else 0.0
    s_surf = surf.rms_m / np.sqrt(max(surf.n_inliers, 1))
    chain = np.mean([np.sqrt(g.view) for g in groups])
    s_merge = chain * (merge_mm or 0.0) * 1e-3 / np.sqrt(2.0)
    s_cent_mean = (scatter**2 + s_cent**2) / n if rim is None else rim.sigma_m**2
    unc = float(np.sqrt(s_cent_mean + s_surf**2 + s_merge**2))
    r_in, r_out = sec.annulus_m
    rho = np.sqrt(0.5 * (r_in**2 + r_out**2))
    return unc, float(np.degrees(surf.rms_m / (rho * np.sqrt(max(surf.n_inliers, 1)))))


# -------------------------------------------------------------------------------- target


def select_target(holes: list[dict], choice) -> int:
    """The ``index`` of the hole to insert into (holes.json's ``target``): for ``choice`` N the
    hole whose ``id`` (model number) is N; for "best" and "all" (whose first hole is the best)
    the one with most views, then the lowest ``uncertainty_mm + 0.01 mm per degree of tilt`` (a
    steep hole is harder to approach and to see)."""
    if not holes:
        raise UserError("localize: no hole was found in the scan (see detect/overlays)")
    if choice not in ("best", "all"):
        ids = [h.get("id") for h in holes]
        if int(choice) not in ids:
            found = sorted(i for i in ids if i is not None)
            raise UserError(f"localize.target_hole={choice}: hole {choice} was not localized "
                            f"(holes found: {found}; see localize/overlays)")
        return int(holes[ids.index(int(choice))]["index"])
    best = min(holes, key=lambda h: (-h["n_views"], h["uncertainty_mm"] + 0.01 * h["tilt_deg"],
                                     h["index"]))
    return int(best["index"])


def hole_records(holes: list[Hole], T_b0: np.ndarray, model: HoleModel | None = None,
                 log: Log = print) -> list[dict]:
    """holes.json entries in the base frame (eqs. 4-5), each with its model number ``id``
    (None: no model, or no model hole there), sorted by id (holes without one last, along the
    base x axis)."""
    R = T_b0[:3, :3]
    p_all = np.array([cal.transform(T_b0, h.p0[None])[0] for h in holes]).reshape(-1, 3)
    a_all = np.array([R @ h.a0 for h in holes]).reshape(-1, 3)
    ids: list[int | None] = [None] * len(holes)
    if model is not None and holes:
        reg = register(model, p_all, a_all)
        ids = reg.ids
        if len(holes) == 1:
            log(f"one hole localized: numbered {ids[0]} from the nominal placement alone")
        for i in (i for i, m in enumerate(ids) if m is None):
            log(f"the hole at {np.round(p_all[i] * 1e3, 1)} mm (base) is no hole of the "
                f"workpiece model (placement fitted to {reg.n_matched} holes, rms "
                f"{reg.rms_m * 1e3:.2f} mm): no id")
    out = []
    for h, p, a, hid in zip(holes, p_all, a_all, ids, strict=True):
        out.append({
            "id": hid,
            "p_base_m": p, "a_base": a, "T_base_hole": loc.hole_frame(p, a),
            "uncertainty_mm": h.uncertainty_m * 1e3,
            "sigma_lateral_mm": h.sigma_lateral_m * 1e3,
            "axis_uncertainty_deg": h.axis_uncertainty_deg,
            "n_views": h.n_views,
            "tilt_deg": loc.angle_deg(a, np.array([0.0, 0.0, 1.0])),
            "surface_rms_mm": h.surface_rms_m * 1e3,
            "p_cam0_m": h.p0, "a_cam0": h.a0,
            "p_base_m_triangulated": cal.transform(T_b0, h.p0_triangulated[None])[0],
            "p_base_m_rays": cal.transform(T_b0, h.p0_rays[None])[0],
            "p_base_m_rim": None if h.rim is None else cal.transform(T_b0, h.rim.centre[None])[0],
            "rays_scatter_mm": rays_scatter_m(h.ray_points0, h.p0_rays, h.a0) * 1e3,
            "rim_fit": None if h.rim is None else {
                "rms_px": h.rim.rms_px, "sigma_mm": h.rim.sigma_m * 1e3,
                "n_edges": h.rim.n_edges, "n_profiles": h.rim.n_profiles,
                "n_images": h.rim.n_images, "moved_mm": h.rim.moved_m * 1e3},
            "observations": [{"view": o.view, "side": o.side, "detection": o.detection,
                              "centroid_xy": o.uv} for g in h.groups for o in g.obs],
        })
    out.sort(key=lambda r: (r["id"] is None, r["id"] or 0, float(r["p_base_m"][0]),
                            float(r["p_base_m"][1])))
    for i, r in enumerate(out):
        r["index"] = i
    return out


