"""Seeded disturbances for the physics: wind with gusts (pure numerics, no I/O).

:class:`WindModel` gives the air's velocity (NED m/s) step by step: a mean wind plus a gust per axis that is a
first-order Gauss-Markov (Ornstein-Uhlenbeck) process with standard deviation ``gust_mps`` and correlation time
``gust_time_s``, exactly discretised over the step: ``g[k+1] = a g[k] + gust_mps sqrt(1 - a^2) n[k]``,
``a = exp(-dt / gust_time_s)``, ``n`` standard normal draws of a generator seeded by the caller. The same seed and
steps give the same wind.
"""

from __future__ import annotations

import math
import random
from collections.abc import Sequence


class WindModel:
    """Mean wind plus Gauss-Markov gusts (see the module docstring); :meth:`step` advances it by one step."""

    def __init__(self, mean_ned_mps: Sequence[float], gust_mps: float, gust_time_s: float, rng: random.Random) -> None:
        if len(mean_ned_mps) != 3 or not all(math.isfinite(x) for x in mean_ned_mps):
            raise ValueError(f"mean_ned_mps must be 3 finite numbers, got {mean_ned_mps!r}")
        if not (gust_mps >= 0.0 and gust_time_s > 0.0):
            raise ValueError(f"need gust_mps >= 0 and gust_time_s > 0, got {gust_mps}, {gust_time_s}")
        self.mean = (float(mean_ned_mps[0]), float(mean_ned_mps[1]), float(mean_ned_mps[2]))
        self.gust_mps = float(gust_mps)
        self.gust_time_s = float(gust_time_s)
        self._rng = rng
        self._g = [0.0, 0.0, 0.0]
        self._dt = -1.0
        self._a = self._b = 0.0

    def step(self, dt_s: float) -> tuple[float, float, float]:
        """The wind after one more step of ``dt_s``."""
        if self.gust_mps > 0.0:
            if dt_s != self._dt:
                self._dt = dt_s
                self._a = math.exp(-dt_s / self.gust_time_s)
                self._b = self.gust_mps * math.sqrt(1.0 - self._a * self._a)
            a, b, g, gauss = self._a, self._b, self._g, self._rng.gauss
            g[0] = a * g[0] + b * gauss(0.0, 1.0)
            g[1] = a * g[1] + b * gauss(0.0, 1.0)
            g[2] = a * g[2] + b * gauss(0.0, 1.0)
            m = self.mean
            return (m[0] + g[0], m[1] + g[1], m[2] + g[2])
        return self.mean
