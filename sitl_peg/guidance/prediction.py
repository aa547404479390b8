"""Opponent models of the level-k law on a coarser time grid, and the memory that carries them between decisions.

A level-k decision predicts the opponent (and, from level 2, models itself as the opponent sees it) before it
plans its own flown trajectory. Those models are MPC solves of their own; they are not flown, so they run on
a grid of ``ratio`` own steps per model step over (at least) the same horizon: ``ceil(N / ratio)`` steps of
``ratio dt`` seconds. The model's dynamics are exact for inputs held over its longer steps (zero-order hold;
linear between nodes for the two-node schemes), so :meth:`ModelGrid.sample` gives its positions at the own
grid's instants exactly, not by interpolating positions. The weights are scaled so that the coarse objective
approximates the same time integral: per-step weights (tracking, Gamma, slack penalties) by ``ratio``, the
input-change weight by ``1 / ratio`` (an input changing smoothly changes ``ratio`` times as much per coarse
step). The wall-braking rows sit at every model step: a model arriving fast at a wall could otherwise pass the
margin between two steps (measured up to 0.5 m at 0.5 s steps; 0.1 m with the rows). A cone program's cost grows
linearly with its number of steps, so a model at ``ratio = 5`` (4 steps of 0.5 s for N = 20) costs about a fifth
of the flown plan's program plus a fixed part: measured 0.3 ms against 1.4 ms. The models are solved to a looser
tolerance than the flown plan (1e-5 instead of 1e-8: measured, 3 fewer interior-point iterations and positions
within 2 cm). ``ratio = 7`` (3 steps of 0.7 s) measured the same outcomes in 24 thesis games and 2 % less
decision time.

Real-time iteration: the opponent models that need a linearisation (the evader's distance objective) start from
the previous decision's model of the same level, its inputs re-timed to this decision and re-propagated from the
opponent's observed state (:meth:`ModelMemory.warm_start`); one minorize-maximize step per decision then
continues the iteration across decisions instead of restarting it from a guess every time. A cold start (first
decision, a stale or missing memory) uses the constant-velocity path clipped to the volume margin: a point
inside the hall, never a phantom beyond a wall.
"""

from __future__ import annotations

import math
from collections.abc import Hashable
from dataclasses import dataclass, replace
from functools import cached_property

import numpy as np
from numpy.typing import NDArray

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.base import Plan
from sitl_peg.guidance.problem import GRAVITY_NED_MPS2, MpcConfig, make_discretisation

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ModelGrid:
    """The coarse grid of the opponent models for an own plan of ``own.horizon_steps`` steps of ``own.dt_s``."""

    own: MpcConfig
    ratio: int
    #: the models' solver tolerance (``MpcConfig.solver_tolerance``); None keeps the own one
    tolerance: float | None = None

    @classmethod
    def for_config(cls, own: MpcConfig, ratio: int, tolerance: float | None = None) -> ModelGrid:
        """The grid at ``ratio`` own steps per model step, reduced if that would leave fewer than 2 steps."""
        r = max(1, int(ratio))
        while r > 1 and math.ceil(own.horizon_steps / r) < 2:
            r -= 1
        return cls(own, r, tolerance)

    @property
    def steps(self) -> int:
        return math.ceil(self.own.horizon_steps / self.ratio)

    @property
    def dt_s(self) -> float:
        return self.ratio * self.own.dt_s

    @property
    def config(self) -> MpcConfig:
        """The model's MPC tuning: the own tuning on the coarse grid, weights scaled as the module says."""
        c, r = self.own, float(self.ratio)
        if self.tolerance is not None:
            c = replace(c, solver_tolerance=max(c.solver_tolerance, self.tolerance))
        if self.ratio == 1:
            return c
        c = replace(c, wall_braking_every_step=True)  # a wall can be passed between two coarse steps
        return replace(
            c,
            horizon_steps=self.steps,
            dt_s=self.dt_s,
            q_weight=c.q_weight * r,
            r_weight=c.r_weight / r,
            gamma_weight=c.gamma_weight * r,
            volume_slack_weight=c.volume_slack_weight * r,
            speed_slack_weight=c.speed_slack_weight * r,
            keepout_slack_weight=c.keepout_slack_weight * r,
            slack_quadratic_weight=c.slack_quadratic_weight * r,
        )

    def times_s(self, t0_s: float) -> FloatArray:
        """Instants of the model's states k = 0..steps."""
        return t0_s + self.dt_s * np.arange(self.steps + 1, dtype=np.float64)

    @cached_property
    def _sampling(self) -> tuple[NDArray[np.int64], FloatArray]:
        """For each own instant k = 0..N: the model step j it falls in and the time tau since that step's start."""
        k = np.arange(self.own.horizon_steps + 1)
        j = np.minimum(k // self.ratio, self.steps - 1)
        return j, ((k - j * self.ratio) * self.own.dt_s)[:, None]

    def sample(self, states: FloatArray, inputs: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
        """A model solution (states (steps+1, 6), input nodes) at the own grid's instants k = 0..N: positions and
        velocities (N+1, 3) and the specific thrust (N, 3) at each own step's start, exact for the model's hold."""
        X = np.asarray(states, float)
        U = np.asarray(inputs, float)
        j, tau = self._sampling
        a0 = U[j] + GRAVITY_NED_MPS2
        r = X[j, :3] + X[j, 3:] * tau + 0.5 * a0 * tau**2
        v = X[j, 3:] + a0 * tau
        u = U[j]
        if U.shape[0] > self.steps:  # two-node schemes: the input is linear between nodes
            slope = (U[j + 1] - U[j]) / self.dt_s
            r = r + slope * tau**3 / 6.0
            v = v + 0.5 * slope * tau**2
            u = u + slope * tau
        return r, v, u[: self.own.horizon_steps]

    def plan(self, t0_s: float, states: FloatArray, inputs: FloatArray, volume: EngagementVolume | None = None) -> Plan:
        """The model as a Plan on the own grid (positions clipped to the volume: an opponent cannot leave it
        without losing, and the model's walls hold at its nodes only)."""
        r, v, u = self.sample(states, inputs)
        if volume is not None:
            r = np.clip(r, volume.lower, volume.upper)
        return Plan(t0_s, self.own.dt_s, r, v, u)


def margin_box(volume: EngagementVolume, margin_m: float) -> tuple[FloatArray, FloatArray]:
    """The volume shrunk by ``margin_m`` (an axis narrower than twice the margin: its centre plane), as the SOCP
    templates build their soft walls."""
    lo, hi = volume.lower + margin_m, volume.upper - margin_m
    centre = volume.centre_ned_m
    return np.where(lo < hi, lo, centre), np.where(lo < hi, hi, centre)


def clipped_constant_velocity(
    position_ned_m: FloatArray, velocity_ned_mps: FloatArray, times_s: FloatArray, volume: EngagementVolume, margin_m: float
) -> FloatArray:
    """Positions at ``times_s`` (from now = 0) of a vehicle holding its velocity, clipped to the volume shrunk by
    ``margin_m`` (:func:`margin_box`): a cold linearisation point and trust-region centre inside the hall."""
    lo, hi = margin_box(volume, margin_m)
    t = np.asarray(times_s, float)[:, None]
    p = np.asarray(position_ned_m, float)[None] + t * np.asarray(velocity_ned_mps, float)[None]
    return np.asarray(np.clip(p, lo, hi), dtype=np.float64)


@dataclass(frozen=True)
class CarriedModel:
    """An opponent model of an earlier decision carried to this one: its inputs re-timed to now and re-propagated
    from the opponent's observed state (states (steps+1, 6), input nodes), in place of a new solve."""

    states: FloatArray
    inputs: FloatArray

    @property
    def positions_ned_m(self) -> FloatArray:
        return self.states[:, :3]


class ModelMemory:
    """The previous decisions' opponent models (input nodes on the model grid), keyed by level (or by level and
    opponent), for warm starts and for models carried instead of re-solved. Linearisation points are clipped to
    the box ``lo_ned_m .. hi_ned_m`` (the volume margin, :func:`margin_box`)."""

    def __init__(self, grid: ModelGrid, lo_ned_m: FloatArray, hi_ned_m: FloatArray) -> None:
        self.grid = grid
        self._lo, self._hi = np.asarray(lo_ned_m, float), np.asarray(hi_ned_m, float)
        self._disc = make_discretisation(grid.own.discretisation, grid.dt_s)
        self._models: dict[Hashable, tuple[float, FloatArray]] = {}

    def clear(self) -> None:
        self._models.clear()

    def store(self, key: Hashable, t0_s: float, inputs: FloatArray) -> None:
        U = np.asarray(inputs, float)
        if np.all(np.isfinite(U)):
            self._models[key] = (float(t0_s), U.copy())

    def age_s(self, key: Hashable, t0_s: float) -> float:
        """How old the stored model of ``key`` is at ``t0_s`` (inf: none)."""
        entry = self._models.get(key)
        return math.inf if entry is None else t0_s - entry[0]

    def carried(self, key: Hashable, t0_s: float, state: FloatArray) -> CarriedModel | None:
        """The stored model of ``key`` re-timed to ``t0_s`` and re-propagated from ``state`` (6,); None if there is
        none or it is older than the horizon (or from the future: a reset clock)."""
        entry = self._models.get(key)
        if entry is None:
            return None
        t_prev, U_prev = entry
        age = t0_s - t_prev
        horizon = self.grid.steps * self.grid.dt_s
        if not (0.0 <= age < horizon):
            return None
        n_nodes = U_prev.shape[0]
        # the stored node whose hold interval contains the middle of each new node's interval
        mid = age + self.grid.dt_s * (np.arange(n_nodes) + 0.5)
        idx = np.minimum(np.floor(mid / self.grid.dt_s).astype(np.int64), n_nodes - 1)
        U = U_prev[idx]
        X = self._disc.propagate(np.asarray(state, float), U)
        return CarriedModel(X, U) if np.all(np.isfinite(X)) else None

    def warm_start(self, key: Hashable, t0_s: float, state: FloatArray) -> FloatArray | None:
        """The stored model of ``key`` carried to ``t0_s`` from ``state`` (:meth:`carried`): its positions
        (steps, 3) at k = 1..steps, clipped to the box; None if there is none or it is too old."""
        model = self.carried(key, t0_s, state)
        if model is None:
            return None
        return np.asarray(np.clip(model.states[1:, :3], self._lo, self._hi), dtype=np.float64)
