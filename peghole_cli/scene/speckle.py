"""Random black-on-white speckle pattern (a Boolean model of dark discs), as painted for DIC."""

from __future__ import annotations

import cv2
import numpy as np

WHITE_GL = 235
BLACK_GL = 25
HOLE_GL = 8
_SHIFT = 4  # cv2 fractional bits: sub-pixel disc centres and radii


def disc_count(area_px2: float, mean_radius_px: float, coverage: float, spread: float) -> int:
    """Number of discs of a Boolean model covering ``coverage`` of the area on average.

    ``1 - exp(-lambda E[pi r^2]) = coverage`` with r ~ mean * U(1 - spread, 1 + spread).
    """
    mean_r2 = mean_radius_px**2 * (1.0 + spread**2 / 3.0)
    lam = -np.log(1.0 - coverage) / (np.pi * mean_r2)
    return int(round(lam * area_px2))


def draw_discs(img: np.ndarray, centres_px: np.ndarray, radii_px: np.ndarray, value: int) -> None:
    """Anti-aliased filled discs at sub-pixel positions (in place)."""
    scale = 1 << _SHIFT
    for (x, y), r in zip(centres_px, radii_px):
        cv2.circle(img, (int(round(x * scale)), int(round(y * scale))), int(round(r * scale)),
                   int(value), thickness=-1, lineType=cv2.LINE_AA, shift=_SHIFT)


def speckle_image(width_px: int, height_px: int, mean_radius_px: float, coverage: float,
                  rng: np.random.Generator, spread: float = 0.3) -> np.ndarray:
    """A uint8 (height, width) speckle image: dark discs with random centres and radii."""
    img = np.full((height_px, width_px), WHITE_GL, dtype=np.uint8)
    margin = mean_radius_px * (1.0 + spread)
    area = (width_px + 2 * margin) * (height_px + 2 * margin)
    n = disc_count(area, mean_radius_px, coverage, spread)
    centres = rng.uniform((-margin, -margin), (width_px + margin, height_px + margin), size=(n, 2))
    radii = mean_radius_px * rng.uniform(1.0 - spread, 1.0 + spread, size=n)
    draw_discs(img, centres, radii, BLACK_GL)
    return img
