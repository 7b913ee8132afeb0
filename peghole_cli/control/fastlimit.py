"""`RateLimiter` with its arithmetic compiled (the 1 kHz loops call it every period).

Same scheme and numbers as `peghole_cli.control.limits.limit_rate` (tested equal); only the
per-call overhead differs.
"""

from __future__ import annotations

import numpy as np

from peghole_cli.control import _kernels as K
from peghole_cli.control.limits import RateLimiter


class FastRateLimiter(RateLimiter):
    def __init__(self, limits=None, dt_s: float | None = None, margin: float = 0.95):
        super().__init__(limits) if dt_s is None else super().__init__(limits, dt_s)
        lim = self.limits
        self._J = margin * lim.jerk_rad_s3
        self._A = margin * lim.acceleration_rad_s2
        self._V = margin * lim.velocity_rad_s

    def __call__(self, dq_cmd: np.ndarray) -> np.ndarray:
        return K.limit_rate_step(np.asarray(dq_cmd, dtype=float), self.dq_last, self.ddq_last,
                                 self._J, self._A, self._V, self.dt_s)
