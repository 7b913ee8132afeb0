"""The planar calibration target: a checkerboard printed with exact squares on a rigid plate.

Target frame: origin at the first inner corner, x along the ``cols`` inner corners, y along the
``rows``, z out of the printed face; inner corner (i, j) is at (i * square, j * square, 0), which
is OpenCV's object-point layout.  The plate has a one-square white margin around the squares.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole_cli.config import TargetConfig
from peghole_cli.geometry import pose, rpy_matrix
from peghole_cli.scene.speckle import BLACK_GL, WHITE_GL

PX_PER_SQUARE = 32
PLATE_THICKNESS_M = 0.003


@dataclass(frozen=True)
class CalibrationTarget:
    """Geometry of the plate in the target frame and its texture.

    Attributes:
      corners_target_m: (rows*cols, 3) inner corners, row-major as OpenCV returns them.
      x_range_m, y_range_m: extent of the printed face.
      texture: uint8 (rows_px, cols_px); row 0 at y_min, column 0 at x_min.
    """

    config: TargetConfig
    corners_target_m: np.ndarray
    x_range_m: tuple[float, float]
    y_range_m: tuple[float, float]
    texture: np.ndarray

    @property
    def centre_target_m(self) -> np.ndarray:
        return np.array([np.mean(self.x_range_m), np.mean(self.y_range_m), 0.0])


def checker_texture(cfg: TargetConfig) -> np.ndarray:
    """(cols+1) x (rows+1) squares, dark where (a + b) is even, plus a one-square white margin."""
    nx, ny = cfg.cols + 1, cfg.rows + 1
    a = np.arange((nx + 2) * PX_PER_SQUARE) // PX_PER_SQUARE - 1
    b = np.arange((ny + 2) * PX_PER_SQUARE) // PX_PER_SQUARE - 1
    A, B = np.meshgrid(a, b)
    inside = (A >= 0) & (A < nx) & (B >= 0) & (B < ny)
    dark = inside & ((A + B) % 2 == 0)
    return np.where(dark, BLACK_GL, WHITE_GL).astype(np.uint8)


def make_target(cfg: TargetConfig) -> CalibrationTarget:
    sq = cfg.square_m
    i, j = np.meshgrid(np.arange(cfg.cols), np.arange(cfg.rows))
    corners = np.column_stack([i.ravel() * sq, j.ravel() * sq, np.zeros(i.size)])
    x_range = (-2 * sq, (cfg.cols + 1) * sq)
    y_range = (-2 * sq, (cfg.rows + 1) * sq)
    return CalibrationTarget(cfg, corners, x_range, y_range, checker_texture(cfg))


def placed_T_base_target(target: CalibrationTarget) -> np.ndarray:
    """Pose of the target frame when placed: face centre at ``xyz_m``, turned by ``yaw_deg``."""
    cfg = target.config
    T_base_centre = pose(rpy_matrix((0.0, 0.0, np.deg2rad(cfg.yaw_deg))), np.array(cfg.xyz_m))
    return T_base_centre @ pose(np.eye(3), -target.centre_target_m)
