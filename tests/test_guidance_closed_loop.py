"""Closed-loop games on the point-mass model (seeded, deterministic: generous time budgets so a loaded CI
machine never cuts a solve short): capture, escape, level-k, keep-out."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance import (
    GuidanceDecision,
    Plan,
    PointMassState,
    Role,
    build_guidance,
)
from sitl_peg.guidance.problem import GRAVITY_NED_MPS2, VehicleLimits, saturate_thrust

VOL = EngagementVolume((-25.0, -25.0, -15.0), (25.0, 25.0, -2.0))
DT_S = 0.1
CAPTURE_M = 1.0  # thesis 4.1: D < 1 m


class _PurePursuit:
    """Tiny local pure (velocity) pursuit: full speed along the line of sight, thrust saturated to the set."""

    role = Role.PURSUER

    def __init__(self, limits: VehicleLimits, gain_per_s: float = 2.0) -> None:
        self.limits, self.gain = limits, gain_per_s

    def step(self, t: float, own: PointMassState, opps: list[PointMassState], mates: list[Plan]) -> tuple[np.ndarray, Plan | None]:
        los = opps[0].position_ned_m - own.position_ned_m
        v_des = self.limits.max_horizontal_speed_mps * los / max(float(np.linalg.norm(los)), 1e-6)
        u = saturate_thrust(self.gain * (v_des - own.velocity_ned_mps) - GRAVITY_NED_MPS2, self.limits)
        return u + GRAVITY_NED_MPS2, None


class _Mpc:
    def __init__(self, role: Role, params: dict[str, Any]) -> None:
        self.guidance = build_guidance("levelk_mpc", role, {"time_budget_s": 2.0, **params}, None, VOL)
        self.role = role
        self.decisions: list[GuidanceDecision] = []
        self.mates_seen: list[list[Plan]] = []

    def step(self, t: float, own: PointMassState, opps: list[PointMassState], mates: list[Plan]) -> tuple[np.ndarray, Plan]:
        d = self.guidance.decide(t, own, opps, mates)
        self.decisions.append(d)
        self.mates_seen.append(list(mates))
        return d.acceleration_ned_mps2, d.plan


def _dense_separation_m(plan: Plan, others: list[Plan], separation_m: float, samples_per_step: int = 20) -> float:
    """Smallest distance between a plan and other plans, all sampled as the orchestrator does (``Plan.sample``)
    at many instants over the plan's horizon; from the first plan point on when the measured start is already
    closer than ``separation_m`` to a teammate (no plan can change where the vehicle is now)."""
    n = plan.horizon_steps
    start_inside = any(np.linalg.norm(plan.sample(plan.t0_s)[0] - o.sample(plan.t0_s)[0]) < separation_m for o in others)
    times = plan.t0_s + plan.dt_s * np.linspace(1.0 if start_inside else 0.0, n, samples_per_step * n + 1)
    own = np.array([plan.sample(t)[0] for t in times])
    return min(
        (float(np.min(np.linalg.norm(own - np.array([o.sample(t)[0] for t in times]), axis=1))) for o in others),
        default=float("inf"),
    )


class _ConstantVelocity:
    role = Role.EVADER

    def step(self, t: float, own: PointMassState, opps: list[PointMassState], mates: list[Plan]) -> tuple[np.ndarray, None]:
        return np.zeros(3), None


def _play(agents: list[Any], init: list[tuple[Any, Any]], duration_s: float) -> dict[str, np.ndarray]:
    """Exact double-integrator steps with each agent's acceleration held over the control period.

    Pursuers see the evader and the teammates' plans broadcast in the previous period; the evader sees all
    pursuers. Stops at capture. Returns the evader distance and pursuer separation histories."""
    P = [np.array(p, float) for p, _ in init]
    V = [np.array(v, float) for _, v in init]
    plans: list[Plan | None] = [None] * len(agents)
    ev = next(i for i, a in enumerate(agents) if a.role is Role.EVADER)
    pur = [i for i, a in enumerate(agents) if a.role is Role.PURSUER]
    dist, sep = [], []
    t = 0.0
    for _ in range(round(duration_s / DT_S)):
        states = [PointMassState(P[i].copy(), V[i].copy()) for i in range(len(agents))]
        accs = []
        broadcast = list(plans)
        for i, a in enumerate(agents):
            if i == ev:
                acc, plan = a.step(t, states[i], [states[j] for j in pur], [])
            else:
                mates = [broadcast[j] for j in pur if j != i and broadcast[j] is not None]
                acc, plan = a.step(t, states[i], [states[ev]], mates)
            assert np.all(np.isfinite(acc))
            accs.append(acc)
            plans[i] = plan
        for i in range(len(agents)):
            P[i], V[i] = P[i] + V[i] * DT_S + 0.5 * accs[i] * DT_S**2, V[i] + accs[i] * DT_S
        t += DT_S
        dist.append(min(float(np.linalg.norm(P[j] - P[ev])) for j in pur))
        if len(pur) > 1:
            sep.append(min(float(np.linalg.norm(P[a] - P[b])) for a in pur for b in pur if a < b))
        if dist[-1] < CAPTURE_M:
            break
    return {"distance_m": np.array(dist), "separation_m": np.array(sep), "time_s": np.array(t)}


def _random_positions(rng: np.random.Generator, n: int, margin_m: float = 3.0) -> list[np.ndarray]:
    return [rng.uniform(VOL.lower + margin_m, VOL.upper - margin_m) for _ in range(n)]


@pytest.mark.parametrize("level_k", [0, 1])
def test_pursuer_captures_a_constant_velocity_target(level_k: int) -> None:
    pursuer = _Mpc(Role.PURSUER, {"level_k": level_k, "max_horizontal_speed_mps": 8.0})
    out = _play([pursuer, _ConstantVelocity()], [([-10, -10, -8], [0, 0, 0]), ([10, 5, -6], [-1.0, 1.5, 0.0])], 15.0)
    assert out["distance_m"][-1] < CAPTURE_M, f"no capture in 15 s, closest {out['distance_m'].min():.2f} m"
    assert float(out["time_s"]) < 8.0
    assert all(d.stats.fallback is None for d in pursuer.decisions)


def test_evader_escapes_pure_pursuit_of_equal_speed() -> None:
    rng = np.random.default_rng(11)
    limits = VehicleLimits(max_horizontal_speed_mps=6.0)
    for _ in range(2):
        p0, e0 = _random_positions(rng, 2)
        evader = _Mpc(Role.EVADER, {"level_k": 0, "max_horizontal_speed_mps": 6.0})
        out = _play([_PurePursuit(limits), evader], [(p0, np.zeros(3)), (e0, np.zeros(3))], 20.0)
        assert len(out["distance_m"]) == 200 and out["distance_m"].min() > CAPTURE_M
        positions = np.array([d.plan.positions_ned_m[0] for d in evader.decisions])
        assert max(VOL.breach_depth_m(p) for p in positions) < 0.05  # stays in the hall while escaping


def test_level1_pursuer_beats_level0_against_a_maneuvering_evader() -> None:
    """Against an evader that re-plans to maximise its distance (the opponent the level-1 pursuer models),
    predicting its best response keeps the pursuer closer than assuming constant velocity."""
    rng = np.random.default_rng(3)
    mean_distance: dict[int, list[float]] = {0: [], 1: []}
    for _ in range(6):
        p0, e0 = _random_positions(rng, 2)
        for level in (0, 1):
            pursuer = _Mpc(Role.PURSUER, {"level_k": level, "max_horizontal_speed_mps": 8.0})
            evader = _Mpc(Role.EVADER, {"level_k": 0, "max_horizontal_speed_mps": 6.0})
            out = _play([pursuer, evader], [(p0, np.zeros(3)), (e0, np.zeros(3))], 10.0)
            d = out["distance_m"]
            # a capture ends the episode: count the remaining time at distance 0
            mean_distance[level].append(float(d.sum() / 100.0))
            assert all(x.stats.level_k == level for x in pursuer.decisions if x.stats.fallback is None)
            assert all(x.stats.solves >= 2 * level for x in pursuer.decisions)
    k0, k1 = np.array(mean_distance[0]), np.array(mean_distance[1])
    assert k1.mean() < k0.mean()
    assert int(np.sum(k1 < k0)) >= 4, f"level-1 better in only {int(np.sum(k1 < k0))} of 6: {k0} vs {k1}"


@pytest.mark.parametrize("seed", [21, 22])
def test_three_pursuers_keep_their_separation(seed: int) -> None:
    rng = np.random.default_rng(seed)
    separation = 2.0
    centre = rng.uniform(VOL.lower + 6, VOL.upper - 6)
    starts = [centre + np.array([2.5 * i, 0.0, 0.0]) for i in range(3)]
    evader0 = _random_positions(rng, 1)[0]
    pursuers = [_Mpc(Role.PURSUER, {"level_k": 0, "keepout_separation_m": separation}) for _ in range(3)]
    evader = _Mpc(Role.EVADER, {"level_k": 0, "max_horizontal_speed_mps": 5.0})
    out = _play(pursuers + [evader], [(s, np.zeros(3)) for s in starts] + [(evader0, np.zeros(3))], 10.0)
    # teammates act on each other's previous-period plans, hence a small tolerance
    assert out["separation_m"].min() > separation - 0.15, out["separation_m"].min()
    # what each pursuer commands keeps the separation in continuous time from the plans it was given (the
    # keep-out bound of ``guidance.keepout``: exact here, where all plans share the grid), unless flagged.
    # Where the thrust relaxation was not tight its repair re-propagates the plan and may move the tail a little:
    # the flag judges the flown plan, so a repair that costs more than 1 cm of separation is flagged too.
    decisions = [(d, mates) for p in pursuers for d, mates in zip(p.decisions, p.mates_seen)]
    checked = [
        (_dense_separation_m(d.plan, mates, separation), d.stats.relaxation_gap_mps2)
        for d, mates in decisions
        if mates and not d.stats.keepout_violated
    ]
    assert len(checked) > 0.8 * len(decisions)
    tight = [sep for sep, gap in checked if gap < 1e-3]
    assert len(tight) > 0.5 * len(checked) and min(tight) >= separation - 2e-3, min(tight)
    assert min(sep for sep, _ in checked) >= separation - 0.01
    for d, _ in decisions:  # a flag without the least-violating fallback: the thrust repair moved the plan
        if d.stats.keepout_violated and d.stats.fallback is None:
            assert d.stats.thrust_repair_mps2 > 0.0 and d.stats.status == "keepout_violated"
    assert sum(d.stats.keepout_iterations for p in pursuers for d in p.decisions) > 0  # the constraint was active
    assert out["distance_m"].min() < np.linalg.norm(starts[0] - evader0)  # and they still close in


def test_keepout_off_lets_pursuers_bunch_up() -> None:
    """Control for the test above: the same game without keep-out brings pursuers closer than the separation,
    so the separation kept there is the keep-out's doing."""
    rng = np.random.default_rng(21)
    centre = rng.uniform(VOL.lower + 6, VOL.upper - 6)
    starts = [centre + np.array([2.5 * i, 0.0, 0.0]) for i in range(3)]
    evader0 = _random_positions(rng, 1)[0]
    pursuers = [_Mpc(Role.PURSUER, {"level_k": 0, "keepout_separation_m": 0.0}) for _ in range(3)]
    evader = _Mpc(Role.EVADER, {"level_k": 0, "max_horizontal_speed_mps": 5.0})
    out = _play(pursuers + [evader], [(s, np.zeros(3)) for s in starts] + [(evader0, np.zeros(3))], 10.0)
    assert out["separation_m"].min() < 2.0 - 0.15


HALL = EngagementVolume((-8.0, -8.0, -8.0), (8.0, 8.0, -2.0))  # the quick 1-vs-1 mission's hall


def _wall_clearance_with_lag(params: dict[str, Any], own: tuple[list[float], list[float]],
                             target: tuple[list[float], list[float]], lag_s: float, duration_s: float = 4.0) -> float:
    """Smallest distance to the walls (negative: outside) of a point mass whose acceleration follows the
    command with a first-order lag (the attitude and thrust loops of a real vehicle), simulated at 10 ms,
    chasing a target that flies out of the hall (its prediction is clamped to the wall)."""
    g = build_guidance("levelk_mpc", Role.PURSUER, {"time_budget_s": 2.0, "level_k": 0, "horizon_steps": 10, **params},
                       None, HALL)
    p, v, a = np.array(own[0], float), np.array(own[1], float), np.zeros(3)
    tp, tv = np.array(target[0], float), np.array(target[1], float)
    worst = float("inf")
    for i in range(round(duration_s / DT_S)):
        d = g.decide(i * DT_S, PointMassState(p.copy(), v.copy()), [PointMassState(tp.copy(), tv.copy())], [])
        for _ in range(10):
            a = a + (d.acceleration_ned_mps2 - a) * (0.01 / lag_s)
            p, v = p + v * 0.01 + 0.5 * a * 1e-4, v + a * 0.01
            worst = min(worst, float(np.min(np.minimum(p - HALL.lower, HALL.upper - p))))
        tp = tp + DT_S * tv
    return worst


WALL_CASES = {
    "head_on_at_10mps": (([-7.0, 0.0, -5.0], [10.0, 0.0, 0.0]), ([6.0, 0.0, -5.0], [3.0, 0.0, 0.0])),
    "into_a_corner": (([-7.0, -7.0, -5.0], [7.0, 7.0, 0.0]), ([6.0, 6.0, -5.0], [3.0, 3.0, 0.0])),
    "down_to_the_floor": (([0.0, 0.0, -7.0], [0.0, 0.0, 3.0]), ([0.0, 0.0, -3.0], [0.0, 0.0, 3.0])),
}


@pytest.mark.parametrize("case", sorted(WALL_CASES))
def test_aggressive_pursuit_towards_a_wall_keeps_the_margin_despite_tracking_lag(case: str) -> None:
    """Full speed at a target beyond the wall with a 1 s horizon (the quick mission's N = 10) and a vehicle
    that lags the command by 0.15 s: the wall-braking condition keeps the flown path inside the box and
    (within 0.1 m) inside the 0.5 m margin."""
    own, target = WALL_CASES[case]
    assert _wall_clearance_with_lag({}, own, target, lag_s=0.15) >= 0.5 - 0.1


def test_without_wall_braking_the_same_pursuit_leaves_the_hall() -> None:
    """Control for the test above: the margin alone does not absorb the braking distance the horizon misses."""
    own, target = WALL_CASES["head_on_at_10mps"]
    assert _wall_clearance_with_lag({"wall_braking_fraction": 0.0}, own, target, lag_s=0.15) < 0.0
