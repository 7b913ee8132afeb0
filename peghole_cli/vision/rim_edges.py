"""The one edge primitive of both hole-rim fits: where a grey-level profile running from the
dark hole outward first rises through a level.

Two rim fits use it, for different reasons: the detector's per-image ellipse fit
(`vision.hole_centre`, along rays from the hole's mask, before anything is calibrated or
reconstructed, and on a user's own image) and the localize stage's multi-view fit of the
nominal circle on the reconstructed surface (`vision.localize.fit_hole_rim`, along the normals
of the projected rim, which needs the calibrated cameras, the merge transforms and the surface).
The first seeds the second: its centroids pair the views and start the 3-D fit.
"""

from __future__ import annotations

import numpy as np


def first_rise(prof: np.ndarray, s: np.ndarray, level: float) -> np.ndarray:
    """(N,) offset of each profile's first upward crossing of ``level``.

    ``prof`` (N, M) holds grey levels sampled at the evenly spaced offsets ``s`` (M,); the
    crossing is linearly interpolated between the two samples around it.  NaN where a profile
    does not start below ``level`` or never reaches it.  Computed in ``prof``'s precision."""
    up = (prof[:, :-1] < level) & (prof[:, 1:] >= level)
    i = np.argmax(up, axis=1)
    rows = np.arange(len(prof))
    p0, p1 = prof[rows, i], prof[rows, i + 1]
    frac = np.clip((level - p0) / np.maximum(p1 - p0, 1e-6), 0.0, 1.0)
    off = s[i] + frac * (s[1] - s[0])
    return np.where(up.any(1) & (prof[:, 0] < level), off, np.nan)
