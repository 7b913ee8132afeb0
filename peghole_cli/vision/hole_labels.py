"""Ground-truth hole labels in an image: the projected rim circle of each hole (pinhole, OpenCV).

Used by the dataset generator, the benchmark and the tests (never by the pipeline): from the true
hole frames Σh and the true camera pose, the rim (centre, axis z_h, radius) is projected to a
tight box, the projected centre and the centre of the projected rim ellipse.  A hole is labelled
"full" when its whole rim is in the image and unoccluded, "truncated" when partly out of view.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

N_RIM = 72


@dataclass(frozen=True)
class Pinhole:
    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float

    @classmethod
    def centred(cls, width_px: int, height_px: int, fx_px: float, fy_px: float) -> Pinhole:
        """Principal point at the image centre (pixel centres at integers)."""
        return cls(width_px, height_px, fx_px, fy_px, (width_px - 1) / 2, (height_px - 1) / 2)

    def project(self, p_cam: np.ndarray) -> np.ndarray:
        p = np.asarray(p_cam, dtype=float).reshape(-1, 3)
        z = p[:, 2]
        return np.column_stack([self.fx_px * p[:, 0] / z + self.cx_px,
                                self.fy_px * p[:, 1] / z + self.cy_px])


def rim_points_base(T_base_hole: np.ndarray, radius_m: float, n: int = N_RIM) -> np.ndarray:
    """(n, 3) points of the rim circle (in the hole's x-y plane) in the base frame."""
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    local = np.column_stack([radius_m * np.cos(t), radius_m * np.sin(t), np.zeros(n), np.ones(n)])
    return (T_base_hole @ local.T).T[:, :3]


def to_camera(T_base_cam: np.ndarray, p_base: np.ndarray) -> np.ndarray:
    T_cam_base = np.linalg.inv(T_base_cam)
    p = np.asarray(p_base, dtype=float).reshape(-1, 3)
    return p @ T_cam_base[:3, :3].T + T_cam_base[:3, 3]


def ellipse_centre(pts: np.ndarray) -> np.ndarray:
    """Centre of the conic through (n >= 5) points, by linear least squares."""
    x, y = pts[:, 0] - pts[:, 0].mean(), pts[:, 1] - pts[:, 1].mean()
    A = np.column_stack([x * x, x * y, y * y, x, y, np.ones_like(x)])
    _, _, vt = np.linalg.svd(A)
    a, b, c, d, e, _ = vt[-1]
    M = np.array([[2 * a, b], [b, 2 * c]])
    x0, y0 = np.linalg.solve(M, [-d, -e])
    return np.array([x0 + pts[:, 0].mean(), y0 + pts[:, 1].mean()])


@dataclass(frozen=True)
class HoleLabel:
    index: int
    box_xyxy: np.ndarray  # tight box of the projected rim, clipped to the image
    centre_xy: np.ndarray  # projection of the 3D hole centre
    ellipse_centre_xy: np.ndarray  # centre of the projected rim ellipse
    inside_fraction: float  # of the rim points inside the image
    visible_fraction: float  # of the rim points not occluded (depth test), among those inside
    tilt_deg: float  # angle between the hole axis and the line of sight
    depth_m: float

    @property
    def status(self) -> str:
        if self.inside_fraction >= 1.0 and self.visible_fraction >= 0.95 and self.tilt_deg < 80:
            return "full"
        if self.inside_fraction >= 0.5 and self.visible_fraction >= 0.95 and self.tilt_deg < 80:
            return "truncated"
        return "ignore"

    def to_json(self) -> dict:
        return {"index": self.index, "status": self.status,
                "box_xyxy": [round(float(v), 3) for v in self.box_xyxy],
                "centre_xy": [round(float(v), 4) for v in self.centre_xy],
                "ellipse_centre_xy": [round(float(v), 4) for v in self.ellipse_centre_xy],
                "inside_fraction": round(self.inside_fraction, 3),
                "visible_fraction": round(self.visible_fraction, 3),
                "tilt_deg": round(self.tilt_deg, 2), "depth_m": round(self.depth_m, 4)}


def hole_labels(T_base_holes: np.ndarray, radius_m: float, T_base_cam: np.ndarray, cam: Pinhole,
                depth_m: np.ndarray | None = None, depth_tol_m: float = 0.002) -> list[HoleLabel]:
    """Labels of the holes in front of the camera whose rim touches the image.

    ``depth_m``: the rendered z-depth image (metres along the optical axis); a rim point whose
    rendered depth is nearer than its own by more than ``depth_tol_m`` is occluded.
    """
    out = []
    for i, T in enumerate(np.asarray(T_base_holes)):
        rim_c = to_camera(T_base_cam, rim_points_base(T, radius_m))
        c_c = to_camera(T_base_cam, T[:3, 3])[0]
        if np.any(rim_c[:, 2] <= 0.01):
            continue
        uv = cam.project(rim_c)
        inside = ((uv[:, 0] >= -0.5) & (uv[:, 0] <= cam.width_px - 0.5)
                  & (uv[:, 1] >= -0.5) & (uv[:, 1] <= cam.height_px - 0.5))
        if not inside.any():
            continue
        vis = np.ones(len(uv), dtype=bool)
        if depth_m is not None:
            # Sample just outside the rim (on the sheet), where the surface is at the rim's depth.
            iu = np.clip(np.rint(uv[:, 0]).astype(int), 0, cam.width_px - 1)
            iv = np.clip(np.rint(uv[:, 1]).astype(int), 0, cam.height_px - 1)
            vis = depth_m[iv, iu] > rim_c[:, 2] - depth_tol_m
        view = -c_c / np.linalg.norm(c_c)
        tilt = float(np.degrees(np.arccos(np.clip(view @ (np.linalg.inv(T_base_cam)[:3, :3]
                                                         @ T[:3, 2]), -1, 1))))
        box = np.array([uv[:, 0].min(), uv[:, 1].min(), uv[:, 0].max(), uv[:, 1].max()])
        box = np.clip(box, [-0.5, -0.5, -0.5, -0.5],
                      [cam.width_px - 0.5, cam.height_px - 0.5] * 2)
        out.append(HoleLabel(i, box, cam.project(c_c)[0], ellipse_centre(uv),
                             float(inside.mean()), float(vis[inside].mean()), tilt, float(c_c[2])))
    return out
