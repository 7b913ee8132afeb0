"""Rest-to-rest quintic (fifth-degree) polynomial trajectories, in time, for any vector space.

The paper's insertion reference x_d(t) (§III-D) is "a fifth degree polynomial from the approach
position to P2"; the approach's p_pd(t) (eq. 8) and every joint-space move of `motion` use the
same profile.  With zero boundary velocity and acceleration the polynomial is
``x(t) = x0 + (x1 - x0) s(t/T)``, ``s(u) = 10u^3 - 15u^4 + 6u^5``, whose peaks are
``|v| <= 15/8 |dx|/T``, ``|a| <= 10/sqrt(3) |dx|/T^2``, ``|j| <= 60 |dx|/T^3``.
The profile is `_kernels.quintic_eval` (and its speed-capped progress `_kernels.path_step`, run
by the insertion); `Quintic` is its numpy form.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from peghole_cli.control import _kernels as K

PEAK_VELOCITY = 15.0 / 8.0
PEAK_ACCELERATION = 10.0 / np.sqrt(3.0)
PEAK_JERK = 60.0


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
    """Rest-to-rest quintic from ``start`` to ``goal`` (1-D arrays) in ``duration_s``.

    ``evaluate(t)`` returns position, velocity and acceleration; before 0 it holds ``start``,
    after ``duration_s`` it holds ``goal``.
    """

    start: np.ndarray
    goal: np.ndarray
    duration_s: float

    def __post_init__(self) -> None:
        if not self.duration_s > 0.0:
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")
        object.__setattr__(self, "start", np.array(self.start, dtype=float).ravel())
        object.__setattr__(self, "goal", np.array(self.goal, dtype=float).ravel())
        if self.start.shape != self.goal.shape:
            raise ValueError("start and goal must have the same size")

    def evaluate(self, t_s: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        x, v, a = (np.empty_like(self.start) for _ in range(3))
        K.quintic_eval(self.start, self.goal, float(self.duration_s), float(t_s), x, v, a)
        return x, v, a

    def position(self, t_s: float) -> np.ndarray:
        return self.evaluate(t_s)[0]
