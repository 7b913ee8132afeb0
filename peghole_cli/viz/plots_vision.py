"""Pictures of the vision stages' results (PNG overlays a user opens)."""

from __future__ import annotations

import cv2
import numpy as np


def overlay(gray: np.ndarray, dets) -> np.ndarray:
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR)
    for k, d in enumerate(dets):
        x0, y0, x1, y1 = (int(round(v)) for v in d.box_xyxy)
        cv2.rectangle(img, (x0, y0), (x1, y1), (0, 200, 0), 1)
        cv2.putText(img, f"{k} {d.score:.2f}", (x0, max(y0 - 3, 10)), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 200, 0), 1, cv2.LINE_AA)
        if d.centroid_xy is not None:
            cx, cy = d.centroid_xy
            s = 16  # 4 fractional bits: the marker sits on the sub-pixel centre
            cv2.drawMarker(img, (int(round(cx)), int(round(cy))), (0, 0, 255), cv2.MARKER_CROSS,
                           9, 1)
            cv2.circle(img, (int(round(cx * s)), int(round(cy * s))), 2 * s, (0, 0, 255), 1,
                       cv2.LINE_AA, shift=4)
    return img


def hole_id_label(hole_id: int | None) -> str:
    """How a hole is named in pictures: its number on the workpiece model ("#?" without one)."""
    return "#?" if hole_id is None else f"#{hole_id}"


def numbered_overlay(gray: np.ndarray, marks) -> np.ndarray:
    """The image with each localized hole's centroid circled and labelled by its model number.

    ``marks``: (hole id or None, (u, v) centroid [px]) per observation in this image."""
    if gray.dtype != np.uint8:  # a 12/16-bit camera image: stretched to 8 bits for the picture
        gray = cv2.normalize(gray, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    img = cv2.cvtColor(gray, cv2.COLOR_GRAY2BGR) if gray.ndim == 2 else gray.copy()
    for hole_id, (u, v) in marks:
        colour = (0, 160, 255) if hole_id is None else (255, 80, 0)
        c = (int(round(u)), int(round(v)))
        cv2.circle(img, c, 14, colour, 2, cv2.LINE_AA)
        for col, thick in (((255, 255, 255), 6), (colour, 2)):  # white halo: legible on speckle
            cv2.putText(img, hole_id_label(hole_id), (c[0] + 16, c[1] - 16),
                        cv2.FONT_HERSHEY_SIMPLEX, 0.8, col, thick, cv2.LINE_AA)
    return img
