"""The engagement volume (the thesis's "PEG hall"): an axis-aligned box in the local NED frame."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class EngagementVolume:
    """Box ``min_ned_m <= r <= max_ned_m`` (component-wise) in local NED metres.

    NED z is down, so an altitude band of 2..12 m above home is ``z`` in [-12, -2].
    """

    min_ned_m: tuple[float, float, float]
    max_ned_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        lo, hi = np.asarray(self.min_ned_m, float), np.asarray(self.max_ned_m, float)
        if lo.shape != (3,) or hi.shape != (3,) or not np.all(np.isfinite(lo)) or not np.all(np.isfinite(hi)):
            raise ValueError("engagement volume bounds must be three finite numbers each")
        if np.any(hi <= lo):
            raise ValueError(f"engagement volume max {tuple(hi)} must exceed min {tuple(lo)} on every axis")

    @property
    def lower(self) -> FloatArray:
        return np.asarray(self.min_ned_m, dtype=float)

    @property
    def upper(self) -> FloatArray:
        return np.asarray(self.max_ned_m, dtype=float)

    @property
    def centre_ned_m(self) -> FloatArray:
        return 0.5 * (self.lower + self.upper)

    @property
    def size_m(self) -> FloatArray:
        return self.upper - self.lower

    def contains(self, position_ned_m: FloatArray, margin_m: float = 0.0) -> bool:
        p = np.asarray(position_ned_m, dtype=float)
        return bool(np.all(p >= self.lower + margin_m) and np.all(p <= self.upper - margin_m))

    def breach_depth_m(self, position_ned_m: FloatArray) -> float:
        """How far outside the box a point is (0 inside): the largest per-axis excursion."""
        p = np.asarray(position_ned_m, dtype=float)
        return float(max(0.0, np.max(self.lower - p), np.max(p - self.upper)))
