"""Conditioning of the estimated wrench before the admittance filter (paper §IV): a digital
low-pass filter and a dead zone with the threshold subtracted (continuous output).

The equations are `_kernels.lowpass_step` and `_kernels.dead_zone6`; these are their numpy forms.
"""

from __future__ import annotations

import numpy as np

from peghole_cli.control import _kernels as K


def lowpass_alpha(cutoff_Hz: float, dt_s: float) -> float:
    """Smoothing factor of a first-order low-pass ``y += alpha (x - y)`` (exact for a step)."""
    if not cutoff_Hz > 0.0:
        raise ValueError(f"cutoff_Hz must be positive, got {cutoff_Hz}")
    return float(1.0 - np.exp(-2.0 * np.pi * cutoff_Hz * dt_s))


def lowpass(x: np.ndarray, alpha: float) -> np.ndarray:
    """The filter run over a sequence ``x`` (n, m) from a zero state, as the insertion runs it."""
    x = np.asarray(x, dtype=float)
    y = np.zeros(x.shape[1])
    out = np.empty_like(x)
    for i, xi in enumerate(x):
        K.lowpass_step(float(alpha), xi, y)
        out[i] = y
    return out


def wrench_dead_zone(h: np.ndarray, force_N: float, moment_Nm: float) -> np.ndarray:
    """Paper §IV: force components below ``force_N`` and moments below ``moment_Nm`` are
    neglected, the thresholds subtracted from larger ones (h = [f; mu], 6-vector)."""
    return K.dead_zone6(np.asarray(h, dtype=float), float(force_N), float(moment_Nm))
