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
