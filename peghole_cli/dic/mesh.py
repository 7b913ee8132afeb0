"""Triangle mesh of a DIC point cloud (Delaunay over the grid, paper §III-B) and robust local
surface normals (the hole axes of the localize stage come from `surface_normal_at`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import Delaunay

from peghole_cli.artefacts import PointCloud
from peghole_cli.ply import write_ply


@dataclass(frozen=True)
class Mesh:
    """Triangles over 3-D vertices.

    Attributes:
      vertices: (V, 3); faces: (F, 3) vertex indices; face_normals: (F, 3) unit;
      vertex_normals: (V, 3) unit, area-weighted mean of the adjacent faces.
    """

    vertices: np.ndarray
    faces: np.ndarray
    face_normals: np.ndarray
    vertex_normals: np.ndarray


def _normals(V, F, viewpoint):
    a, b, c = V[F[:, 0]], V[F[:, 1]], V[F[:, 2]]
    n = np.cross(b - a, c - a)  # |n| = 2 x area
    centroid = (a + b + c) / 3.0
    flip = np.einsum("ij,ij->i", n, viewpoint - centroid) < 0
    n[flip] *= -1
    F = F.copy()
    F[flip] = F[flip][:, [0, 2, 1]]  # keep the winding consistent with the normal
    vn = np.zeros_like(V)
    for k in range(3):
        np.add.at(vn, F[:, k], n)
    fn = n / np.linalg.norm(n, axis=1, keepdims=True)
    ln = np.linalg.norm(vn, axis=1, keepdims=True)
    vn = np.divide(vn, ln, out=np.full_like(vn, np.nan), where=ln > 0)
    return F, fn, vn


def build_mesh(
    cloud_or_xyz, uv=None, *, max_edge_factor: float = 1.6, viewpoint=(0.0, 0.0, 0.0)
) -> Mesh:
    """Delaunay triangulation of the valid points over their left-image pixel positions.

    Triangles with an edge longer than ``max_edge_factor`` x the grid pitch (pixels), or
    degenerate ones, are dropped (they bridge holes and borders).  Normals point towards
    ``viewpoint`` (the camera centre: the origin of the cloud's frame).

    Args:
      cloud_or_xyz: a `PointCloud`, or (N, 3) points together with (N, 2) ``uv``.
    """
    if isinstance(cloud_or_xyz, PointCloud):
        c = cloud_or_xyz
        V = c.xyz[c.valid]
        P = c.uv_left[c.valid]
        pitch = float(c.step)
    else:
        V = np.asarray(cloud_or_xyz, float)
        P = np.asarray(uv, float)
        if P.shape != (len(V), 2):
            raise ValueError(f"uv must be ({len(V)}, 2), got {P.shape}")
        d = np.sort(np.linalg.norm(P[1:] - P[:-1], axis=1)) if len(P) > 1 else np.ones(1)
        pitch = float(np.median(d))
    if len(V) < 3:
        raise ValueError(f"a mesh needs at least 3 valid points, got {len(V)}")
    tri = Delaunay(P).simplices
    e = np.stack([P[tri[:, 1]] - P[tri[:, 0]], P[tri[:, 2]] - P[tri[:, 1]],
                  P[tri[:, 0]] - P[tri[:, 2]]], axis=1)  # fmt: skip
    longest = np.linalg.norm(e, axis=2).max(1)
    area2 = np.abs(e[:, 0, 0] * e[:, 1, 1] - e[:, 0, 1] * e[:, 1, 0])
    keep = (longest <= max_edge_factor * pitch) & (area2 > 1e-6 * pitch * pitch)
    F, fn, vn = _normals(V, tri[keep], np.asarray(viewpoint, float))
    return Mesh(V, F.astype(np.int32), fn, vn)


def write_mesh_ply(path, mesh: Mesh, *, binary: bool = True):
    """PLY with vertices, per-vertex normals and triangle faces."""
    V, N = mesh.vertices, mesh.vertex_normals
    cols = {"x": V[:, 0], "y": V[:, 1], "z": V[:, 2],
            "nx": N[:, 0].astype(np.float32), "ny": N[:, 1].astype(np.float32),
            "nz": N[:, 2].astype(np.float32)}  # fmt: skip
    return write_ply(path, cols, mesh.faces, binary=binary)


def surface_normal_at(
    points, p, radius: float, *, viewpoint=None, iterations: int = 10, inner_radius: float = 0.0
):
    """Unit surface normal at ``p`` from a robust plane fit to ``points`` within ``radius``.

    Iteratively reweighted PCA (Tukey biweight on the point-to-plane distance, scale from the
    MAD) so that stray points, e.g. on a hole's wall, do not tilt the plane.  With
    ``inner_radius`` > 0 only an annulus is used (the ring around a hole).  The normal points
    towards ``viewpoint`` if given.

    Returns:
      (normal (3,), centroid (3,), rms of the inlier distances).

    Raises:
      ValueError: fewer than 3 points in the neighbourhood.
    """
    P = np.asarray(points, float).reshape(-1, 3)
    P = P[np.isfinite(P).all(1)]
    p = np.asarray(p, float).reshape(3)
    r = np.linalg.norm(P - p, axis=1)
    sel = P[(r <= radius) & (r >= inner_radius)]
    if len(sel) < 3:
        raise ValueError(f"only {len(sel)} points within {radius} of {p}; need >= 3")
    w = np.ones(len(sel))
    n = np.array([0.0, 0.0, 1.0])
    c = sel.mean(0)
    for _ in range(iterations):
        c = (w[:, None] * sel).sum(0) / w.sum()
        X = (sel - c) * np.sqrt(w)[:, None]
        _, _, Vt = np.linalg.svd(X, full_matrices=False)
        n = Vt[2]
        d = (sel - c) @ n
        s = 1.4826 * np.median(np.abs(d)) + 1e-12
        u = d / (4.685 * s)
        w_new = np.where(np.abs(u) < 1, (1 - u * u) ** 2, 0.0)
        if w_new.sum() < 3:
            break
        w = w_new
    if viewpoint is not None and n @ (np.asarray(viewpoint, float) - c) < 0:
        n = -n
    d = (sel - c) @ n
    inl = w > 0
    return n, c, float(np.sqrt(np.mean(d[inl] ** 2)))
