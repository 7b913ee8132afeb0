"""Rest-to-rest quintic (fifth-degree) polynomial trajectories, in time, for any vector space.

The paper's insertion reference x_d(t) (§III-D) is "a fifth degree polynomial from the approach
position to P2"; the approach's p_pd(t) (eq. 8) and every joint-space move of `motion` use the
same profile.  With zero boundary velocity and acceleration the polynomial is
``x(t) = x0 + (x1 - x0) s(t/T)``, ``s(u) = 10u^3 - 15u^4 + 6u^5``, whose peaks are
``|v| <= 15/8 |dx|/T``, ``|a| <= 10/sqrt(3) |dx|/T^2``, ``|j| <= 60 |dx|/T^3``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

PEAK_VELOCITY = 15.0 / 8.0
PEAK_ACCELERATION = 10.0 / np.sqrt(3.0)
PEAK_JERK = 60.0


def quintic_profile(u: float) -> tuple[float, float, float]:
    """s(u), s'(u), s''(u) of the rest-to-rest quintic on u in [0, 1] (clamped outside)."""
    if u <= 0.0:
        return 0.0, 0.0, 0.0
    if u >= 1.0:
        return 1.0, 0.0, 0.0
    u2 = u * u
    u3 = u2 * u
    s = u3 * (10.0 - 15.0 * u + 6.0 * u2)
    ds = 30.0 * u2 * (1.0 - 2.0 * u + u2)
    dds = 60.0 * u * (1.0 - 3.0 * u + 2.0 * u2)
    return s, ds, dds


def quintic_min_duration(delta: np.ndarray, v_max: np.ndarray, a_max: np.ndarray | None = None,
                         j_max: np.ndarray | None = None) -> float:
    """Shortest T for which a rest-to-rest quintic over ``delta`` respects the given peaks."""
    d = np.abs(np.asarray(delta, dtype=float))
    T = float(np.max(PEAK_VELOCITY * d / np.asarray(v_max, dtype=float)))
    if a_max is not None:
        T = max(T, float(np.max(np.sqrt(PEAK_ACCELERATION * d / np.asarray(a_max, dtype=float)))))
    if j_max is not None:
        T = max(T, float(np.max(np.cbrt(PEAK_JERK * d / np.asarray(j_max, dtype=float)))))
    return T


@dataclass(frozen=True)
class Quintic:
    """Rest-to-rest quintic from ``start`` to ``goal`` in ``duration_s`` (arrays of any shape).

    ``evaluate(t)`` returns position, velocity and acceleration; before 0 it holds ``start``,
    after ``duration_s`` it holds ``goal``.
    """

    start: np.ndarray
    goal: np.ndarray
    duration_s: float

    def __post_init__(self):
        if not self.duration_s > 0.0:
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")
        object.__setattr__(self, "start", np.asarray(self.start, dtype=float).copy())
        object.__setattr__(self, "goal", np.asarray(self.goal, dtype=float).copy())
        object.__setattr__(self, "_delta", self.goal - self.start)

    def evaluate(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        T = self.duration_s
        s, ds, dds = quintic_profile(t_s / T)
        d = self._delta  # type: ignore[attr-defined]
        return self.start + s * d, (ds / T) * d, (dds / (T * T)) * d

    def position(self, t_s: float) -> np.ndarray:
        return self.evaluate(t_s)[0]


class SpeedCappedPath:
    """A path ``x(tau)`` (a `Quintic`) whose progress slows down inside given zones.

    The path time advances as ``dtau/dt = scale * min(1, v_cap / |dx/dtau|)`` while the
    coordinate ``c`` lies in a zone ``(lo, hi, v_cap)``: the reference crosses that zone at no more
    than ``v_cap`` and elsewhere follows the quintic unchanged.  ``c`` is the reference's own
    ``x[axis]`` unless ``step`` is given the measured one (so that the reference stays slow while
    the real tip is still in the zone); ``scale`` in [0, 1] pauses or slows the progress (e.g. while
    a contact force is high).  ``step(dt)`` advances and returns position and velocity; ``done``
    once the quintic's end is reached.  The progress rate changes by at most ``1/ramp_s`` per
    second, so that entering or leaving a zone never steps the reference velocity (a step would
    excite the position loop).
    """

    def __init__(self, path: Quintic, axis: int, zones: list[tuple[float, float, float]],
                 ramp_s: float = 0.2):
        self.path = path
        self.axis = axis
        self.zones = [(min(a, b), max(a, b), float(v)) for a, b, v in zones if v > 0.0]
        self.ramp_s = ramp_s
        self.tau = 0.0
        self.rate = 1.0
        self._last: tuple[np.ndarray, np.ndarray] | None = None

    def _rate(self, x: np.ndarray, v: np.ndarray, c: float | None = None) -> float:
        c = x[self.axis] if c is None else c
        rate = 1.0
        for lo, hi, cap in self.zones:
            if lo <= c <= hi:
                speed = math.sqrt(float(v @ v))
                if speed > cap:
                    rate = min(rate, cap / speed)
        return rate

    def step(self, dt_s: float, coordinate: float | None = None,
             scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
        if self._last is None:
            self._last = self.path.evaluate(self.tau)[:2]
        x, v = self._last
        target = scale * self._rate(x, v, coordinate)
        step = dt_s / self.ramp_s if self.ramp_s > 0.0 else np.inf
        self.rate += min(step, max(-step, target - self.rate))
        self.tau = min(self.tau + dt_s * self.rate, self.path.duration_s)
        x, v, _ = self.path.evaluate(self.tau)
        self._last = (x, v)
        return x, v * self.rate

    @property
    def done(self) -> bool:
        return self.tau >= self.path.duration_s
