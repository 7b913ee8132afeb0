"""Hole localisation geometry (paper §III-B and eqs. 4-5): stereo matching of the detected hole
centroids, their triangulation, the local surface around a hole, viewing rays cut with that
surface, clustering over views and the move into the robot base frame.

Frames: ``cam`` is a left (master) IR optical frame (OpenCV: x right, y down, z forward), ``cam0``
the one of the first scan view, ``base`` the robot base.  Pixels are x right / y down with pixel
centres at integer coordinates.  Lengths in metres.

Why rays and a surface rather than triangulation alone: at 300 mm with a 50 mm baseline one pixel
of disparity is 2.8 mm of depth, while one pixel across the image is 0.47 mm; cutting each viewing
ray with the DIC surface (a dense, sub-pixel fit of many points) puts the centre on the top surface
with the lateral accuracy of the centroid and the depth accuracy of the surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole_cli.camera import Camera, StereoRig
from peghole_cli.dic.stereo import epipolar_distance_px, triangulate
from peghole_cli.geometry import perpendicular
from peghole_cli.vision.rim_edges import first_rise


def match_stereo(uv_left: np.ndarray, uv_right: np.ndarray, rig: StereoRig, *,
                 max_epipolar_px: float, depth_range_m: tuple[float, float],
                 expected_depth_m: np.ndarray | None = None,
                 max_depth_error_m: float = np.inf) -> list[tuple[int, int]]:
    """Pairs (i_left, j_right) of the same hole: on the epipolar line, in front of the rig within
    ``depth_range_m``, and (where ``expected_depth_m[i]`` is finite, e.g. the DIC surface behind
    left centroid i) at that depth; greedy one-to-one by ascending epipolar distance."""
    nl, nr = len(uv_left), len(uv_right)
    if nl == 0 or nr == 0:
        return []
    # every left/right combination: (Nl, Nr)
    epi = epipolar_distance_px(np.repeat(uv_left, nr, axis=0), np.tile(uv_right, (nl, 1)),
                               rig).reshape(nl, nr)
    cand = []
    for i in range(nl):
        for j in range(nr):
            if epi[i, j] > max_epipolar_px:
                continue
            z = triangulate(uv_left[i : i + 1], uv_right[j : j + 1], rig)[0, 2]
            if not (np.isfinite(z) and depth_range_m[0] <= z <= depth_range_m[1]):
                continue
            dz = 0.0
            if expected_depth_m is not None and np.isfinite(expected_depth_m[i]):
                dz = abs(z - expected_depth_m[i])
                if dz > max_depth_error_m:
                    continue
            cand.append((epi[i, j] + dz * 1e3, i, j))  # px + mm: both small for a true pair
    cand.sort()
    used_l, used_r, pairs = set(), set(), []
    for _, i, j in cand:
        if i not in used_l and j not in used_r:
            used_l.add(i)
            used_r.add(j)
            pairs.append((i, j))
    return sorted(pairs)


# ------------------------------------------------------------------ perspective of a circle


def conic_centre(pts: np.ndarray) -> np.ndarray:
    """Centre of the conic through (N >= 5, 2) points (algebraic fit, normalised)."""
    m = pts.mean(0)
    s = np.sqrt(((pts - m) ** 2).sum(1).mean())
    x, y = ((pts - m) / s).T
    A = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
    a, b, c, d, e, _ = np.linalg.svd(A)[2][-1]
    xc = np.linalg.solve([[2 * a, b], [b, 2 * c]], [-d, -e])
    return xc * s + m


def circle_centre_shift_px(c_cam: np.ndarray, n_cam: np.ndarray, radius_m: float,
                           camera: Camera, R_cam: np.ndarray | None = None,
                           o_cam: np.ndarray | None = None) -> np.ndarray:
    """Image of the centre of a circle MINUS the centre of its image ellipse [px, undistorted].

    A circle seen in perspective images to an ellipse whose centre is not the image of the
    circle's centre: the nearer half looks bigger.  At 300 mm a 12.4 mm hole tilted by 30° is
    shifted by about 0.15 px (0.07 mm).  The camera is at ``o_cam`` with orientation ``R_cam``
    (columns = its axes) in the frame of ``c_cam``/``n_cam``.
    """
    R_cam = np.eye(3) if R_cam is None else R_cam
    o_cam = np.zeros(3) if o_cam is None else o_cam
    n = np.asarray(n_cam, float) / np.linalg.norm(n_cam)
    u = np.cross(n, [1.0, 0.0, 0.0] if abs(n[0]) < 0.9 else [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    v = np.cross(n, u)
    th = np.linspace(0, 2 * np.pi, 72, endpoint=False)
    P = c_cam + radius_m * (np.cos(th)[:, None] * u + np.sin(th)[:, None] * v)
    P = np.vstack([P, c_cam]) - o_cam
    uv = camera.project_pinhole(P @ R_cam)  # in the camera's own frame, undistorted
    return uv[-1] - conic_centre(uv[:-1])


# ------------------------------------------------------------------------ the local surface


def tangent_frame(n: np.ndarray) -> np.ndarray:
    """3x3 rotation with columns (e1, e2, n), e1 the most x-like direction across n."""
    n = np.asarray(n, float) / np.linalg.norm(n)
    e1 = perpendicular(n)
    return np.column_stack([e1, np.cross(n, e1), n])


@dataclass(frozen=True)
class LocalSurface:
    """Height field ``h(x, y) = c0 + c1 x + c2 y + c3 x² + c4 xy + c5 y²`` in the frame
    (``origin``, columns of ``R`` = e1, e2, n) fitted to the surface around a hole.

    Attributes:
      coeffs: (6,); rms_m: rms of the inlier residuals; n_points / n_inliers: points in the
      annulus and those the robust fit kept.
    """

    origin: np.ndarray
    R: np.ndarray
    coeffs: np.ndarray
    rms_m: float
    n_points: int
    n_inliers: int

    def to_local(self, p: np.ndarray) -> np.ndarray:
        return (np.asarray(p, float) - self.origin) @ self.R

    def to_frame(self, q: np.ndarray) -> np.ndarray:
        return np.asarray(q, float) @ self.R.T + self.origin

    def height(self, x, y):
        c = self.coeffs
        return c[0] + c[1] * x + c[2] * y + c[3] * x * x + c[4] * x * y + c[5] * y * y

    def normal_at(self, p: np.ndarray) -> np.ndarray:
        """Unit normal (on the side of +n) at the surface point under ``p``."""
        x, y, _ = self.to_local(p)
        c = self.coeffs
        g = np.array([-(c[1] + 2 * c[3] * x + c[4] * y), -(c[2] + c[4] * x + 2 * c[5] * y), 1.0])
        return self.R @ (g / np.linalg.norm(g))

    def project(self, p: np.ndarray) -> np.ndarray:
        """The surface point under ``p`` along n (the height field's vertical)."""
        x, y, _ = self.to_local(p)
        return self.to_frame(np.array([x, y, self.height(x, y)]))

    def intersect(self, o: np.ndarray, d: np.ndarray, iterations: int = 8) -> np.ndarray:
        """Where the ray ``o + t d`` meets the surface (Newton from the tangent plane)."""
        ol, dl = self.to_local(o), np.asarray(d, float) @ self.R
        c = self.coeffs

        def f(t):
            x, y, z = ol + t * dl
            fx = c[1] + 2 * c[3] * x + c[4] * y
            fy = c[2] + c[4] * x + 2 * c[5] * y
            return self.height(x, y) - z, fx * dl[0] + fy * dl[1] - dl[2]

        den = dl[2] - c[1] * dl[0] - c[2] * dl[1]
        t = (c[0] + c[1] * ol[0] + c[2] * ol[1] - ol[2]) / den
        for _ in range(iterations):
            r, dr = f(t)
            if dr == 0:
                break
            t -= r / dr
        return self.to_frame(ol + t * dl)


def _tukey_weights(r: np.ndarray, c: float = 4.685) -> np.ndarray:
    s = 1.4826 * np.median(np.abs(r)) + 1e-9
    u = r / (c * s)
    return np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)


def fit_local_surface(points: np.ndarray, centre: np.ndarray, r_in_m: float, r_out_m: float,
                      *, normal_hint: np.ndarray | None = None, quadratic: bool = True,
                      iterations: int = 12, min_points: int = 12) -> LocalSurface:
    """Robust (Tukey IRLS) height-field fit to the points of an annulus around ``centre``.

    The ring is selected by the distance ACROSS the first plane's normal (not the 3-D
    distance), so a centre estimate off the surface by a millimetre still picks the ring.
    A quadric because a plane fitted to a ring on an 80-120 mm bend sits ~0.4 mm below the
    tangent plane at the centre; its value and slope at the centre are unbiased.

    Raises:
      ValueError: fewer than ``min_points`` points in the annulus.
    """
    P = np.asarray(points, float).reshape(-1, 3)
    P = P[np.isfinite(P).all(1)]
    centre = np.asarray(centre, float)
    near = P[np.linalg.norm(P - centre, axis=1) <= r_out_m * 1.5]
    if len(near) < min_points:
        raise ValueError(f"only {len(near)} surface points within {r_out_m * 1.5 * 1e3:.0f} mm")
    n = _initial_normal(near, centre, r_in_m, r_out_m, normal_hint)
    for _ in range(2):  # the ring across the normal; the normal from the ring
        R = tangent_frame(n)
        q = (near - centre) @ R
        rho = np.hypot(q[:, 0], q[:, 1])
        ring = (rho >= r_in_m) & (rho <= r_out_m)
        if ring.sum() < min_points:
            raise ValueError(f"only {int(ring.sum())} surface points in the annulus "
                             f"{r_in_m * 1e3:.1f}-{r_out_m * 1e3:.1f} mm around the hole")
        surf = _fit_height(q[ring], R, centre, quadratic, iterations)
        n = surf.normal_at(surf.project(centre))
    return surf


def _initial_normal(near, centre, r_in, r_out, hint):
    sel = near[(np.linalg.norm(near - centre, axis=1) >= 0.5 * r_in)]
    if len(sel) < 3:
        sel = near
    X = sel - sel.mean(0)
    n = np.linalg.svd(X, full_matrices=False)[2][2]
    if hint is not None and n @ hint < 0:
        n = -n
    elif hint is None and n @ (-centre) < 0:  # towards the camera at the frame origin
        n = -n
    return n


def _fit_height(q, R, centre, quadratic, iterations) -> LocalSurface:
    x, y, z = q.T
    cols = [np.ones_like(x), x, y] + ([x * x, x * y, y * y] if quadratic else [])
    A = np.column_stack(cols)
    w = np.ones(len(z))
    coef = np.zeros(A.shape[1])
    for _ in range(iterations):
        sw = np.sqrt(w)
        coef = np.linalg.lstsq(A * sw[:, None], z * sw, rcond=None)[0]
        w_new = _tukey_weights(z - A @ coef)
        if w_new.sum() < A.shape[1] + 3:
            break
        w = w_new
    full = np.zeros(6)
    full[: len(coef)] = coef
    r = z - A @ coef
    inl = w > 0
    return LocalSurface(np.asarray(centre, float).copy(), R, full,
                        float(np.sqrt(np.mean(r[inl] ** 2))), len(z), int(inl.sum()))


# ------------------------------------------------------------------- fusion over the views


def cluster_points(points: np.ndarray, radius_m: float) -> np.ndarray:
    """Labels 0..K-1 of a greedy, order-deterministic clustering: a point joins the nearest
    cluster whose (running median) centre is within ``radius_m``, else starts a new one."""
    labels = np.full(len(points), -1, int)
    members: list[list[int]] = []
    centres: list[np.ndarray] = []
    for i, p in enumerate(points):
        if not np.isfinite(p).all():
            continue
        best, dbest = -1, radius_m
        for k, c in enumerate(centres):
            d = float(np.linalg.norm(p - c))
            if d <= dbest:
                best, dbest = k, d
        if best < 0:
            members.append([i])
            centres.append(p.copy())
            labels[i] = len(centres) - 1
        else:
            members[best].append(i)
            centres[best] = np.median(points[members[best]], axis=0)
            labels[i] = best
    return labels


def robust_mean(points: np.ndarray, weights: np.ndarray | None = None,
                iterations: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean with Tukey reweighting on the distances to it (scale from the MAD, but not
    below 20 µm so that a tight cluster keeps all its members).  Returns (mean, final weights)."""
    P = np.asarray(points, float).reshape(-1, 3)
    w0 = np.ones(len(P)) if weights is None else np.asarray(weights, float)
    m = np.median(P, axis=0)
    w = w0.copy()
    for _ in range(iterations):
        d = np.linalg.norm(P - m, axis=1)
        s = max(1.4826 * np.median(d), 2e-5)
        u = d / (4.685 * s)
        w = w0 * np.where(u < 1, (1 - u * u) ** 2, 0.0)
        if w.sum() <= 0:
            w = w0.copy()
            break
        m_new = (w[:, None] * P).sum(0) / w.sum()
        if np.linalg.norm(m_new - m) < 1e-9:
            m = m_new
            break
        m = m_new
    return m, w


# ------------------------------------------------------------------------ into the base


def T_base_camera0(T_base_flange0: np.ndarray, T_flange_camera: np.ndarray) -> np.ndarray:
    """Eq. (4): the first view's master camera in the base frame, ``A_p* A_c^p``."""
    return np.asarray(T_base_flange0, float) @ np.asarray(T_flange_camera, float)


def hole_frame(p: np.ndarray, a: np.ndarray, x_hint=(1.0, 0.0, 0.0)) -> np.ndarray:
    """4x4 Σh at ``p`` with z = ``a`` and x the projection of ``x_hint`` (deterministic)."""
    z = np.asarray(a, float) / np.linalg.norm(a)
    ref = np.asarray(x_hint, float)
    if np.linalg.norm(ref - z * (ref @ z)) < 1e-3:
        ref = np.array([0.0, 1.0, 0.0])
    x = ref - z * (ref @ z)
    x /= np.linalg.norm(x)
    T = np.eye(4)
    T[:3, :3] = np.column_stack([x, np.cross(z, x), z])
    T[:3, 3] = p
    return T


def angle_deg(a: np.ndarray, b: np.ndarray) -> float:
    """Angle between two directions [deg] (robust near 0)."""
    a = np.asarray(a, float) / np.linalg.norm(a)
    b = np.asarray(b, float) / np.linalg.norm(b)
    return float(np.degrees(np.arctan2(np.linalg.norm(np.cross(a, b)), a @ b)))


# ------------------------------------------------------------- model-based multi-view rim fit
#
# The centroid of a hole's dark region is pulled outward by speckles that touch the rim, and the
# speckles are painted on the part: every view sees the same pull, so no fusion of centroids over
# views removes it.  A circle of the known (nominal) diameter lying in the fitted surface, projected
# into every image with the calibrated cameras and the merge transforms, and fitted to the
# surface-to-hole transitions along its normals with a redescending loss is not pulled: a
# touching speckle moves the transition of its few profiles outward by the speckle's size, far
# outside the scatter of the clean ones, and those profiles get no weight.

EDGE_WIDTH_RATIO = 1.5
"""With a foot-level edge (``level`` < 0.5), a profile whose foot-to-75 % rise is wider than this
times the steep profiles' median is dropped: ink within the blur's reach outside the rim widens
the edge (lower part from the rim, upper part only past the ink); chosen over 36 simulated
placements' holes (1.25: a little worse, 2: hardly drops any)."""

RIM_SAMPLES = 96
"""Edge profiles per image of a rim (about one per pixel of its circumference at 300 mm)."""
PROFILE_STEP_PX = 0.25


@dataclass(frozen=True)
class RimImage:
    """One image of a hole for `fit_hole_rim`: the grey levels and its camera.

    Attributes:
      gray: (H, W) float image; T_cam_frame: 4x4 from the fit's frame into this camera's optical
      frame; camera: its intrinsics.
    """

    gray: np.ndarray
    T_cam_frame: np.ndarray
    camera: Camera

    def project(self, p: np.ndarray) -> np.ndarray:
        """(N, 2) distorted pixels of (N, 3) points of the fit's frame."""
        q = np.asarray(p, float) @ self.T_cam_frame[:3, :3].T + self.T_cam_frame[:3, 3]
        return self.camera.project(q)


@dataclass(frozen=True)
class RimFit:
    """Result of `fit_hole_rim`.

    Attributes:
      centre: (3,) hole centre on the surface (the fit's frame); axis: (3,) surface normal there;
      sigma_m: 1-σ of the centre across the axis (from the fit's residuals); rms_px: rms of the
      inlier edge residuals; n_edges / n_profiles: edge samples with weight / profiles sampled;
      n_images: images used; moved_m: distance from the initial centre.
    """

    centre: np.ndarray
    axis: np.ndarray
    sigma_m: float
    rms_px: float
    n_edges: int
    n_profiles: int
    n_images: int
    moved_m: float


def hole_rim(surf: LocalSurface, p: np.ndarray, radius_m: float,
             n: int = RIM_SAMPLES) -> np.ndarray:
    """(n, 3) rim of a hole of ``radius_m`` drilled along the surface normal at ``p``: the
    cylinder's generators through the circle cut with the height field (on an 80 mm bend the rim
    of a 12.4 mm hole leaves its tangent plane by 0.24 mm)."""
    a = surf.normal_at(p)
    F = tangent_frame(a)
    th = np.arange(n) * (2 * np.pi / n)
    P = p + radius_m * (np.cos(th)[:, None] * F[:, 0] + np.sin(th)[:, None] * F[:, 1])
    q, d = surf.to_local(P), a @ surf.R
    c = surf.coeffs
    t = np.zeros(n)
    for _ in range(6):  # Newton on h(x + t dx, y + t dy) = z + t dz, all generators at once
        x, y = q[:, 0] + t * d[0], q[:, 1] + t * d[1]
        r = surf.height(x, y) - (q[:, 2] + t * d[2])
        dr = ((c[1] + 2 * c[3] * x + c[4] * y) * d[0] + (c[2] + c[4] * x + 2 * c[5] * y) * d[1]
              - d[2])
        t = t - r / dr
    return P + t[:, None] * a


def _outward_normals(uv: np.ndarray, centre_uv: np.ndarray) -> np.ndarray:
    """Unit normals of the closed polygon ``uv`` (its samples in order), pointing away from
    ``centre_uv``."""
    tang = np.roll(uv, -1, axis=0) - np.roll(uv, 1, axis=0)
    nrm = np.column_stack([tang[:, 1], -tang[:, 0]])
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    flip = ((uv - centre_uv) * nrm).sum(1) < 0
    nrm[flip] *= -1
    return nrm


def _profiles(gray: np.ndarray, uv: np.ndarray, nrm: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(N, len(s)) bilinear grey levels at ``uv + s n`` (exact weights, unlike cv2.remap's)."""
    from scipy.ndimage import map_coordinates

    xy = uv[:, None, :] + s[None, :, None] * nrm[:, None, :]
    return map_coordinates(gray, [xy[..., 1].ravel(), xy[..., 0].ravel()], order=1,
                           mode="nearest").reshape(len(uv), len(s))


def rim_edge_offsets(prof: np.ndarray, s: np.ndarray, dark: float, bright: float,
                     ink: float | None = None, *, plateau_px: float = 1.0,
                     max_ramp_px: float = 1.6, level: float = 0.5,
                     max_width_ratio: float | None = EDGE_WIDTH_RATIO) -> np.ndarray:
    """Per profile (samples at outward offsets ``s`` across a hole's rim), the offset of its
    first upward crossing of the level half way between the hole (``dark``) and the paper
    (``bright``), linearly interpolated; NaN where the profile does not look like hole → paper:
    not dark at its inner end, no crossing, or not bright for ``plateau_px`` after it.

    Where the speckle ink is measurably lighter than the hole (``ink``; the simulator paints it
    so), a profile that rises above the hole's level more than ``max_ramp_px`` before the
    half-level crossing goes hole → ink → paper: a speckle touches the rim there and moves the
    crossing outward, so it is dropped too (a clean, blurred edge takes 1.1-1.5 px).

    ``level`` < 0.5 takes each kept profile's crossing of the lower level ``dark + level *
    (bright - dark)`` instead (the foot of the edge), moved out by the median foot-to-half
    distance of the profiles with the steeper edges (the clean ones): the same place for a
    clean edge.  Why: the half-level crossing of an edge blurred over ~2 px moves outward
    wherever ink lies within the blur's reach OUTSIDE the rim (not touching it: the profile
    still looks hole -> paper and is kept), by up to a few tenths of a pixel, and a stretch of
    such profiles shifts the fitted centre by 0.05-0.15 mm; the foot is formed by the first
    fraction of a pixel beyond the rim and hardly moves.  Profiles whose edge is wider than
    ``max_width_ratio`` times the steep ones' are dropped (`EDGE_WIDTH_RATIO`)."""
    off = first_rise(prof, s, 0.5 * (dark + bright))
    i = np.clip(np.searchsorted(s, np.nan_to_num(off, nan=s[0])), 0, len(s) - 1)
    n_plat = int(round(plateau_px / (s[1] - s[0])))
    idx = np.minimum(i[:, None] + np.arange(n_plat)[None, :], prof.shape[1] - 1)
    bright_after = (prof[np.arange(len(prof))[:, None], idx] >= 0.5 * (dark + bright)).all(1)
    off = np.where(bright_after, off, np.nan)
    if ink is not None:
        rise = first_rise(prof, s, 0.5 * (dark + ink))
        off = np.where(np.isfinite(rise) & (off - rise < max_ramp_px), off, np.nan)
    if level >= 0.5:
        return off
    foot = first_rise(prof, s, dark + level * (bright - dark))
    top = first_rise(prof, s, dark + 0.75 * (bright - dark))
    ok = np.isfinite(off) & np.isfinite(foot)
    if ok.sum() < 3:
        return off
    width = np.where(np.isfinite(top), top - foot, np.inf)
    steep = ok & (width <= np.median(width[ok]))
    shift = float(np.median((off - foot)[steep] if steep.sum() >= 3 else (off - foot)[ok]))
    if max_width_ratio is not None and steep.sum() >= 3:
        ok &= width <= max_width_ratio * np.median(width[steep])
    return np.where(ok, foot + shift, np.nan)


def _profile_levels(prof: np.ndarray, s: np.ndarray) -> tuple[float, float, float | None]:
    """(hole, paper, ink or None) grey levels about a rim: the median at the profiles' inner
    ends, and the 90th / 10th percentiles of their outer parts (paper and speckle); the ink
    counts only when it is clearly lighter than the hole (8 x the hole's MAD, >= 4 levels)."""
    inner, outer = prof[:, 0], prof[:, s >= 2.0]
    dark = float(np.median(inner))
    noise = 1.4826 * float(np.median(np.abs(inner - dark)))
    ink = float(np.percentile(outer, 10))
    return dark, float(np.percentile(outer, 90)), ink if ink - dark > max(8 * noise, 4.0) else None


def fit_hole_rim(images: list[RimImage], surf: LocalSurface, p_init: np.ndarray,
                 radius_m: float, *, n_samples: int = RIM_SAMPLES, inner_px: float = 4.0,
                 outer_px: float = 4.0, passes: int = 3, scale_px: float = 0.06,
                 quantile: float = 0.2, min_edges: int = 24, edge_level: float = 0.5
                 ) -> RimFit:
    """Model-based multi-view rim fit: the hole centre as 2 coordinates on ``surf``.

    The rim (`hole_rim`, nominal radius) is projected into every image; along its outward
    normals the grey-level profiles give the sub-pixel hole → paper transitions
    (`rim_edge_offsets`, levels from the image's own rim neighbourhood).  A speckle touching
    the rim only ever moves a transition OUTWARD, so the fit is one-sided: a low ``quantile``
    regression (transitions ~ rim displacement + offset) first, insensitive to the start, then
    Gauss-Newton with Tukey weights whose scale shrinks to ``scale_px`` outward and is three
    times that inward, with the radius fixed (no offset): the circle of the known size that the
    clean transitions hug.  The profiles are resampled about the new rim ``passes`` times.
    ``edge_level``: where on each edge the transition is taken (`rim_edge_offsets`' ``level``).

    Raises:
      ValueError: fewer than ``min_edges`` edge samples keep a weight.
    """
    s = np.arange(-inner_px, outer_px + 1e-9, PROFILE_STEP_PX)
    x0 = surf.to_local(p_init)[:2]

    def centre_of(xy):
        return surf.to_frame(np.array([xy[0], xy[1], surf.height(xy[0], xy[1])]))

    def predicted(xy):
        return np.concatenate([im.project(hole_rim(surf, centre_of(xy), radius_m, n_samples))
                               for im in images])

    levels = None
    xy = x0.copy()
    for k in range(passes):
        c = centre_of(xy)
        uv0 = predicted(xy)
        nrm = np.concatenate([_outward_normals(uv, im.project(c[None])[0]) for im, uv in
                              zip(images, np.split(uv0, len(images)), strict=False)])
        prof = [_profiles(im.gray, uv, n, s) for im, uv, n in
                zip(images, np.split(uv0, len(images)), np.split(nrm, len(images)), strict=False)]
        if levels is None:  # about the first rim only: the same levels for every pass
            levels = [_profile_levels(p, s) for p in prof]
        off = np.concatenate([rim_edge_offsets(p, s, *lv, level=edge_level)
                              for p, lv in zip(prof, levels, strict=False)])
        ok = np.isfinite(off)
        if ok.sum() < min_edges:
            raise ValueError(f"only {int(ok.sum())} rim edge samples look like hole → paper")
        h = 1e-6  # the rim's displacement along its normals per metre of centre motion
        J = np.column_stack([(((predicted(xy + d) - predicted(xy - d)) * nrm).sum(1) / (2 * h))[ok]
                             for d in (np.array([h, 0.0]), np.array([0.0, h]))])
        b = off[ok]
        step = np.zeros(2)
        if k == 0:
            step = _quantile_fit(np.column_stack([J, np.ones(len(J))]), b, quantile)[:2]
        for sc in ([0.6, 0.4, 0.25] if k == 0 else []) + [scale_px] * 8:
            r = b - J @ step
            u = r / (4.685 * np.where(r < 0, 3 * sc, sc))
            w = np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)
            A = J.T @ (w[:, None] * J)
            step = np.linalg.solve(A, J.T @ (w * b))
        xy = xy + step
        if np.linalg.norm(step) < 1e-7:
            break
    r = b - J @ step
    inl = w > 0
    if inl.sum() < min_edges:
        raise ValueError(f"only {int(inl.sum())} rim edge samples keep a weight")
    rms = float(np.sqrt(np.sum(w * r * r) / w.sum()))
    cov = rms**2 * np.linalg.inv(A)
    c = centre_of(xy)
    return RimFit(c, surf.normal_at(c), float(np.sqrt(np.trace(cov))), rms, int(inl.sum()),
                  int(len(ok)), len(images), float(np.linalg.norm(c - centre_of(x0))))


def _quantile_fit(A: np.ndarray, b: np.ndarray, tau: float, iterations: int = 60) -> np.ndarray:
    """``x`` minimising the pinball loss of ``b - A x`` at quantile ``tau`` (IRLS)."""
    x = np.zeros(A.shape[1])
    for _ in range(iterations):
        r = b - A @ x
        w = np.where(r > 0, tau, 1 - tau) / np.maximum(np.abs(r), 1e-3)
        x = np.linalg.solve(A.T @ (w[:, None] * A), A.T @ (w * b))
    return x
