"""Subset DIC engine, stereo reconstruction, view merging and meshing (paper §III-B).

Public API::

    correlate(reference, target, points, *, subset=21, shape="affine", initial=None,
              search_px=16, mask=None, ...) -> CorrelationResult
    reconstruct_pair(left, right, calib, *, step=5, subset=21, shape="quadratic", ...)
        -> PointCloud
    merge_views(lefts, clouds) -> MergeResult
    build_mesh(cloud) -> Mesh ;  surface_normal_at(points, p, radius) -> (n, c, rms)
"""

from peghole_cli.artefacts import PointCloud, read_cloud_ply, write_cloud_ply
from peghole_cli.camera import StereoRig
from peghole_cli.dic.bspline import SplineImage, spline_image
from peghole_cli.dic.correlate import (
    AFFINE_PARAMS,
    QUADRATIC_PARAMS,
    CorrelationResult,
    Reason,
    correlate,
    grid_points,
)
from peghole_cli.dic.merge import (
    MergeResult,
    PairRegistration,
    kabsch,
    merge_views,
    register_views,
    rigid_fit,
)
from peghole_cli.dic.mesh import Mesh, build_mesh, surface_normal_at, write_mesh_ply
from peghole_cli.dic.stereo import reconstruct_pair, triangulate
from peghole_cli.ply import read_ply, write_ply

__all__ = [
    "AFFINE_PARAMS", "QUADRATIC_PARAMS", "CorrelationResult", "Mesh", "MergeResult",
    "PairRegistration", "PointCloud", "Reason", "SplineImage", "StereoRig", "build_mesh",
    "correlate", "grid_points", "kabsch", "merge_views", "read_cloud_ply", "read_ply",
    "reconstruct_pair", "register_views", "rigid_fit", "spline_image", "surface_normal_at",
    "triangulate", "write_cloud_ply", "write_mesh_ply", "write_ply",
]  # fmt: skip
