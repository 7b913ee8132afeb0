"""The simulated D435 IR imager's sensor model, shared by every simulated backend.

A renderer gives RGB; the IR imager sees luminance, shaded and blurred by the optics
(`scene.appearance.ImageEffects`: illumination gradient, vignetting, blur, exposure gain; none
by default), scaled by the exposure, with Gaussian read noise, quantised to 8 bits (Y8).
"""

from __future__ import annotations

import numpy as np

from peghole_cli.config import CameraConfig
from peghole_cli.scene.appearance import ImageEffects

LUMA = np.array([0.299, 0.587, 0.114], dtype=np.float32)
"""RGB → grey weights (Rec. 601) applied to rendered images."""


def to_y8(radiance: np.ndarray, camera: CameraConfig, rng: np.random.Generator,
          effects: ImageEffects | None = None) -> np.ndarray:
    """Float grey image in [0, 255] → uint8 after the optics' effects, exposure gain and seeded
    sensor noise.  Without effects (or identity ones) the arithmetic is exactly the plain one."""
    if effects is not None and not effects.is_identity:
        radiance = effects.apply(radiance)
    img = radiance * camera.exposure
    if camera.noise_sigma_gl > 0:
        img += camera.noise_sigma_gl * rng.standard_normal(img.shape, dtype=np.float32)
    return np.clip(np.rint(img), 0, 255).astype(np.uint8)
