"""Conditioning of the estimated wrench before the admittance filter (paper §IV): a digital
low-pass filter and a dead zone with the threshold subtracted (continuous output)."""

from __future__ import annotations

import numpy as np

from peghole_cli.control import _kernels as K


def lowpass_alpha(cutoff_Hz: float, dt_s: float) -> float:
    """Smoothing factor of a first-order low-pass ``y += alpha (x - y)`` (exact for a step)."""
    return float(1.0 - np.exp(-2.0 * np.pi * cutoff_Hz * dt_s))


class LowPass:
    """First-order digital low-pass filter, per component; starts from the first sample."""

    def __init__(self, cutoff_Hz: float, dt_s: float = 1e-3):
        if cutoff_Hz <= 0.0:
            raise ValueError("cutoff_Hz must be positive")
        self.alpha = lowpass_alpha(cutoff_Hz, dt_s)
        self.y: np.ndarray | None = None

    def reset(self, x: np.ndarray | None = None) -> None:
        self.y = None if x is None else np.asarray(x, dtype=float).copy()

    def __call__(self, x: np.ndarray) -> np.ndarray:
        if self.y is None:
            self.y = np.asarray(x, dtype=float).copy()
        else:
            self.y += self.alpha * (x - self.y)
        return self.y


def dead_zone(x: np.ndarray, threshold: np.ndarray | float) -> np.ndarray:
    """``sign(x) max(|x| - threshold, 0)`` per component: zero inside, continuous outside."""
    return np.sign(x) * np.maximum(np.abs(x) - threshold, 0.0)


def wrench_dead_zone(h: np.ndarray, force_N: float, moment_Nm: float) -> np.ndarray:
    """Paper §IV: force components below ``force_N`` and moments below ``moment_Nm`` are
    neglected, the thresholds subtracted from larger ones (h = [f; mu], 6-vector)."""
    return K.dead_zone6(np.asarray(h, dtype=float), float(force_N), float(moment_Nm))
