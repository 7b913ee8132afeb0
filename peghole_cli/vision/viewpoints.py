"""Camera viewpoints: the calibration views of the target and the scan over the workpiece.

Pure geometry on the NOMINAL world (nominal target place, nominal workpiece placement and its
uncertainty); no randomness -- the views are low-discrepancy sequences, so the same config gives
the same plan.  Poses are ``T_base_cam`` of the left (master) optical frame (OpenCV: x right,
y down, z forward); a flange pose is ``T_base_cam @ inv(T_flange_cam)``.  Which of them the
arm reaches, and in which order, is `peghole_cli.planning.views`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from peghole_cli.geometry import pose, rot_x, rot_y, rot_z

GOLDEN_ANGLE_RAD = np.pi * (3.0 - np.sqrt(5.0))


def van_der_corput(k: int, base: int) -> float:
    """k-th element (k >= 1) of the van der Corput sequence in ``base``, in (0, 1)."""
    q, denom = 0.0, 1.0
    while k:
        k, r = divmod(k, base)
        denom *= base
        q += r / denom
    return q


def look_at(p_eye: np.ndarray, p_target: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """Optical frame at ``p_eye`` with z towards ``p_target`` and x as close to ``x_hint`` as
    the view direction allows."""
    z = np.asarray(p_target, float) - np.asarray(p_eye, float)
    z /= np.linalg.norm(z)
    x = np.asarray(x_hint, float) - z * (z @ x_hint)
    if np.linalg.norm(x) < 1e-6:
        raise ValueError("look_at: x_hint is parallel to the view direction")
    x /= np.linalg.norm(x)
    return pose(np.column_stack([x, np.cross(z, x), z]), p_eye)


# ============================================================================ visibility


@dataclass(frozen=True)
class PinholeView:
    """What a planner needs of the camera: intrinsics, image size, stereo offset."""

    K: np.ndarray
    width_px: int
    height_px: int
    T_left_right: np.ndarray = field(default_factory=lambda: np.eye(4))
    """Right optical frame in the left one (identity: mono)."""

    def project(self, T_base_cam: np.ndarray, p_base: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Pixels (N, 2) and depths (N,) of base-frame points in the camera at ``T_base_cam``."""
        T_cam_base = np.linalg.inv(T_base_cam)
        p = p_base @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = (p @ self.K.T)[:, :2] / z[:, None]
        return uv, z

    def inside(self, T_base_cam: np.ndarray, p_base: np.ndarray,
               margin_px: float = 0.0) -> np.ndarray:
        uv, z = self.project(T_base_cam, p_base)
        m = margin_px
        return ((z > 1e-3) & (uv[:, 0] >= m - 0.5) & (uv[:, 0] <= self.width_px - 0.5 - m)
                & (uv[:, 1] >= m - 0.5) & (uv[:, 1] <= self.height_px - 0.5 - m))

    def stereo_inside(self, T_base_cam: np.ndarray, p_base: np.ndarray,
                      margin_px: float = 0.0) -> np.ndarray:
        """Seen by both imagers (needed to triangulate)."""
        return (self.inside(T_base_cam, p_base, margin_px)
                & self.inside(T_base_cam @ self.T_left_right, p_base, margin_px))


def visibility(view: PinholeView, T_base_cams: list[np.ndarray], p_base: np.ndarray,
               margin_px: float = 0.0, stereo: bool = True) -> np.ndarray:
    """(n_views, n_points) bool: point j is inside the image(s) of view i."""
    f = view.stereo_inside if stereo else view.inside
    return np.array([f(T, p_base, margin_px) for T in T_base_cams])


def footprint_overlap(view: PinholeView, T_a: np.ndarray, T_b: np.ndarray, plane_z_m: float,
                      n: int = 41) -> float:
    """Fraction of view a's footprint on the plane z = ``plane_z_m`` that view b sees too."""
    u = np.linspace(0.0, view.width_px - 1.0, n)
    v = np.linspace(0.0, view.height_px - 1.0, max(3, n * view.height_px // view.width_px))
    U, V = np.meshgrid(u, v)
    rays = np.linalg.solve(view.K, np.stack([U.ravel(), V.ravel(), np.ones(U.size)]))
    d = T_a[:3, :3] @ rays
    o = T_a[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (plane_z_m - o[2]) / d[2]
    ok = s > 0
    p = o[None] + (d * s).T[ok]
    if len(p) == 0:
        return 0.0
    return float(view.inside(T_b, p).mean())


# ============================================================================ calibration views


def calibration_viewpoints(T_base_board: np.ndarray, board_outline_board: np.ndarray,
                           view: PinholeView, n: int, stand_off_m: float, max_tilt_deg: float,
                           x_hint: np.ndarray, *, max_roll_deg: float = 35.0,
                           distance_spread: float = 0.15,
                           margin_px: float = 20.0) -> list[np.ndarray]:
    """``n`` views of a planar target from varied directions, distances, rolls and image places.

    Directions fill the cone of half-angle ``max_tilt_deg`` about the board normal (a Fibonacci
    spiral), the roll about the optical axis and the distance vary by van der Corput sequences,
    and each view is panned so that the board lands in a different part of the image (corners
    all over the image constrain the distortion and the principal point).  The whole board
    outline stays inside the image with ``margin_px`` to spare (also in the right imager).

    Args:
      T_base_board: nominal board frame (z out of the printed face).
      board_outline_board: (M, 3) outline points of the printed face in the board frame.
    """
    outline_base = board_outline_board @ T_base_board[:3, :3].T + T_base_board[:3, 3]
    centre = outline_base.mean(axis=0)
    normal = T_base_board[:3, 2]
    R_board = T_base_board[:3, :3]
    f = 0.5 * (view.K[0, 0] + view.K[1, 1])
    radius = float(np.max(np.linalg.norm(outline_base - centre, axis=1)))
    views = []
    for k in range(n):
        tilt = np.deg2rad(max_tilt_deg) * np.sqrt((k + 0.5) / n)
        az = k * GOLDEN_ANGLE_RAD
        d_board = np.array([np.sin(tilt) * np.cos(az), np.sin(tilt) * np.sin(az), np.cos(tilt)])
        d = R_board @ d_board
        dist = stand_off_m * (1.0 + distance_spread * (2.0 * van_der_corput(k + 1, 5) - 1.0))
        roll = np.deg2rad(max_roll_deg) * (2.0 * van_der_corput(k + 1, 3) - 1.0)
        T = look_at(centre + dist * d, centre, x_hint - normal * (normal @ x_hint))
        T[:3, :3] = T[:3, :3] @ rot_z(roll)
        # Pan so that the board centre lands off the image centre.
        r_px = f * radius / dist
        free_u = max(0.0, 0.5 * view.width_px - r_px - margin_px)
        free_v = max(0.0, 0.5 * view.height_px - r_px - margin_px)
        a = 2.0 * van_der_corput(k + 1, 2) - 1.0
        b = 2.0 * van_der_corput(k + 1, 7) - 1.0
        for scale in (1.0, 0.5, 0.25, 0.0):
            pan = np.arctan(scale * a * free_u / f)
            tlt = np.arctan(scale * b * free_v / f)
            Tp = T.copy()
            Tp[:3, :3] = T[:3, :3] @ rot_y(-pan) @ rot_x(tlt)
            if view.stereo_inside(Tp, outline_base, margin_px).all():
                break
        views.append(Tp)
    return views


# ============================================================================ scan views


def scan_viewpoints(p_base_aim: np.ndarray, x_axis_base: np.ndarray, n: int, stand_off_m: float,
                    tilt_deg: float, start_azimuth_deg: float = 0.0) -> list[np.ndarray]:
    """``n`` views on the semi-sphere of radius ``stand_off_m`` about ``p_base_aim`` (paper §III).

    The cameras sit at polar angle ``tilt_deg`` from the vertical, evenly spaced in azimuth (a
    contiguous ring, so consecutive views overlap), all looking at the aim point, with the image
    x axis along ``x_axis_base`` (the long side of the image along the long side of the part).
    """
    views = []
    for k in range(n):
        az = np.deg2rad(start_azimuth_deg) + 2.0 * np.pi * k / n
        t = np.deg2rad(tilt_deg)
        d = np.array([np.sin(t) * np.cos(az), np.sin(t) * np.sin(az), np.cos(t)])
        views.append(look_at(p_base_aim + stand_off_m * d, p_base_aim, x_axis_base))
    return views


def placement_extremes(dx_m: float, dy_m: float, dyaw_rad: float
                       ) -> list[tuple[float, float, float]]:
    """Corners of the placement-uncertainty box (and its centre): (dx, dy, dyaw)."""
    out = [(0.0, 0.0, 0.0)]
    for sx in (-1, 1):
        for sy in (-1, 1):
            for sa in (-1, 0, 1):
                out.append((sx * dx_m, sy * dy_m, sa * dyaw_rad))
    return out


def displaced(T_base_nominal: np.ndarray, dx: float, dy: float, dyaw: float) -> np.ndarray:
    """The nominal pose moved by (dx, dy) in the base frame and turned by dyaw about its z."""
    T = T_base_nominal.copy()
    T[:3, :3] = rot_z(dyaw) @ T[:3, :3]
    T[:3, 3] = T[:3, 3] + np.array([dx, dy, 0.0])
    return T
