"""Subset DIC engine, stereo reconstruction, view merging and meshing (paper §III-B).

Public API::

    correlate(reference, target, points, *, subset=21, shape="affine", initial=None,
              search_px=16, mask=None, ...) -> CorrelationResult
"""

from peghole_cli.dic.bspline import SplineImage, spline_image
from peghole_cli.dic.correlate import CorrelationResult, Reason, correlate, grid_points

__all__ = [
    "CorrelationResult",
    "Reason",
    "SplineImage",
    "correlate",
    "grid_points",
    "spline_image",
]
