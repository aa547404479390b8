"""``sitl-peg bench guidance``: what a guidance decision costs in the shipped missions, in units of one cone
program of the same shape measured in the same run, plus the per-solve comparison of the pursuer MPC with its
baselines.

Shipped missions (the headline table, one row per mission, role and level k = 0, 1, 2): ``missions/one_vs_one.toml``,
``one_vs_one_agile_evader.toml``, ``two_vs_one.toml`` and ``three_vs_one.toml`` loaded with :func:`sitl_peg.mission.load_mission`, so each row flies
that mission's hall, airframes (own and opponents') and guidance parameters, with only ``level_k`` replaced.
The states are held out: seeded point-mass games of the shipped guidance (every vehicle at its shipped level,
exact double integrator at the control period, start positions drawn as the mission draws them, seeds the
tests do not use) are recorded first; then each measured law replays one vehicle's recorded states in order, with
the opponents' and teammates' recorded states and broadcast plans, so its memory is warm as in flight. After
every decision the same law solves one program of its flown plan's shape from the same state
(:meth:`~sitl_peg.guidance.levelk.LevelKGuidance.reference_program`: for a pursuer whose flown plan came from the
keep-out iterations, the keep-out program with as many teammates, ``keepout_shape`` counts those decisions);
``ratio`` is the median decision time over the median of those programs. Columns: ``dec_ms``/``dec_p99_ms`` process CPU time of a decision (median, 99th
percentile; CPU time is less disturbed than wall time by other load on a shared machine), ``dec_wall_ms`` its wall
median, ``dec_mean_ms`` its mean (what a vehicle's guidance costs per period on average), ``one_ms`` the reference program's CPU median, ``programs`` the median (``programs_mean`` the mean) number
of cone programs per decision (opponent models on their coarser grid count as one each), ``aim`` whether the ratio
meets 1.5 (k = 1) or 2.5 (k = 2), ``nontight`` decisions whose relaxation was not tight (``Gamma_k > ||u_k||``
by > 1e-3 m/s^2), ``repaired`` decisions whose flown plan needed the thrust repair (a shortfall above 1e-6 m/s^2;
smaller ones are the solver's tolerance), ``early`` iteration loops
stopped by a convergence test, ``warm`` the fraction of decisions with a carried linearisation, ``carried`` the
opponent models per decision carried from an earlier decision instead of solved (``models_per_decision``), ``cut`` decisions
that the time budget cut below the asked level, ``statuses`` the status counts. The summary gives the recorded
games' outcome (pursuer time-points within the capture radius, closest approach) and the machine load.

Per-solve table (notes and ``solve_*`` summary keys; horizon N in {10, 20, 40, 80}, the same seeded random problem
data inside a 60 x 60 x 18 m hall at up to ~0.6 x the default limits): ``ours`` C1's
:class:`~sitl_peg.guidance.socp.SocpTemplate` on Clarabel's native update path; ``cvxpy`` the same SOCP in CVXPY
with Clarabel (:mod:`sitl_peg.guidance.cvxpy_reference`, parametrised so canonicalisation is cached);
``qp_<backend>`` the QP variant (:mod:`sitl_peg.guidance.qp_mpc`) through qpsolvers per backend; ``nmpc`` the
SLSQP nonlinear MPC (:mod:`sitl_peg.guidance.nmpc`) from a hover start. Beside it, as before, one pursuer's full
``levelk_mpc`` decision (k = 0, 1, 2, with and without keep-out from two teammates) inside seeded 3-vs-1
point-mass games in that hall with default limits (``levelk_k{K}_{free|keepout}_*``).
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np

from sitl_peg.bench import BenchResult
from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance import Plan, PointMassState, Role, build_guidance
from sitl_peg.guidance.levelk import LevelKGuidance
from sitl_peg.guidance.nmpc import NmpcSlsqpPlanner
from sitl_peg.guidance.problem import GRAVITY_NED_MPS2, MpcConfig, VehicleLimits
from sitl_peg.guidance.qp_mpc import QpMpcPlanner, available_qp_solvers
from sitl_peg.guidance.socp import SocpTemplate
from sitl_peg.mission import (
    MISSIONS_DIR,
    Mission,
    VehicleSpec,
    load_mission,
    sample_initial_positions,
)

VOLUME = EngagementVolume((-30.0, -30.0, -20.0), (30.0, 30.0, -2.0))
HORIZONS = (10, 20, 40, 80)
SEED = 2026
SHIPPED_MISSIONS = ("one_vs_one", "one_vs_one_agile_evader", "two_vs_one", "three_vs_one")
LEVELS = (0, 1, 2)
#: ratio of a whole decision to one program of the same shape that the design aims at, per level
RATIO_AIMS = {1: 1.5, 2: 2.5}
#: a thrust repair counts in the table above this shortfall (below it the solver's tolerance left ||u|| a hair
#: under u_min; the decision's stats report every repair)
REPAIR_REPORT_MPS2 = 1e-6
#: seeds of the recorded games (set indices of the mission's start-position draw): not used by the tests
RECORD_SETS = (1000, 1001, 1002)


def _problem(rng: np.random.Generator, N: int, dt: float, lim: VehicleLimits) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A realistic tracking instance: both vehicles inside the hall (1 m from the walls), velocities up to
    ~0.6 of the limits, evader moving at constant velocity, last input near hover."""
    lo, hi = VOLUME.lower + 1.0, VOLUME.upper - 1.0
    vh, vz = 0.6 * lim.max_horizontal_speed_mps, 0.6 * min(lim.max_climb_speed_mps, lim.max_descent_speed_mps)
    x0 = np.concatenate([rng.uniform(lo, hi), rng.uniform([-vh, -vh, -vz], [vh, vh, vz])])
    pe = rng.uniform(lo, hi)
    ve = rng.uniform([-vh, -vh, -vz], [vh, vh, vz])
    ref = np.clip(pe + np.arange(1, N + 1)[:, None] * dt * ve, VOLUME.lower, VOLUME.upper)
    u_last = -GRAVITY_NED_MPS2 + rng.normal(0.0, 1.0, 3)
    return x0, u_last, ref


def _progress(message: str) -> None:
    """Progress on stderr (the table and ``--json`` go to stdout)."""
    print(f"bench guidance: {message}", file=sys.stderr, flush=True)


def _stats_ms(times_s: list[float]) -> tuple[float, float]:
    if not times_s:
        return math.nan, math.nan
    a = np.asarray(times_s) * 1e3
    return float(np.median(a)), float(np.percentile(a, 99))


def _median_int(values: list[int]) -> float:
    vals = [v for v in values if v >= 0]
    return float(np.median(vals)) if vals else -1.0


def _time_solver(
    solve: Callable[[np.ndarray, np.ndarray, np.ndarray], Any],
    problems: list[tuple[np.ndarray, np.ndarray, np.ndarray]],
    budget_s: float = math.inf,
) -> tuple[list[float], list[int], int, list[float]]:
    """Wall time of each successful solve, its iterations, the number of failures, and the process CPU
    time of each successful solve (robust to other processes on a shared machine); stops early once
    ``budget_s`` is spent (after at least one solve)."""
    times, iters, failed, cpu = [], [], 0, []
    start = time.perf_counter()
    for x0, u_last, ref in problems:
        c0, t0 = time.process_time(), time.perf_counter()
        sol = solve(x0, u_last, ref)
        dt, dc = time.perf_counter() - t0, time.process_time() - c0
        if getattr(sol, "ok", False):
            times.append(dt)
            cpu.append(dc)
            iters.append(int(getattr(sol, "iterations", -1)))
        else:
            failed += 1
        if time.perf_counter() - start > budget_s:
            break
    return times, iters, failed, cpu


@contextlib.contextmanager
def _quiet_native_stdout() -> Iterator[None]:
    """Silence C-level stdout (HiGHS prints a licence banner on first use) so ``--json`` stays parseable."""
    sys.stdout.flush()
    try:
        saved = os.dup(1)
    except OSError:  # no real fd 1 (e.g. captured by a test runner): nothing to protect
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)


def _solve_table(quick: bool, lim: VehicleLimits, notes: list[str]) -> list[dict[str, Any]]:
    rows: list[dict[str, Any]] = []
    try:
        from sitl_peg.guidance.cvxpy_reference import CvxpyPursuerSocp
    except ImportError:  # cvxpy is a test extra
        CvxpyPursuerSocp = None  # type: ignore[assignment,misc]
        notes.append("cvxpy not installed: reference columns empty")
    # scs (a first-order conic solver) is left out of the timing: at the accuracy the backends need to agree
    # it runs up to its iteration cap for minutes at N >= 40
    backends = [b for b in (("clarabel",) if quick else ("clarabel", "osqp", "highs")) if b in available_qp_solvers()]
    rng = np.random.default_rng(SEED)
    for N in HORIZONS:
        _progress(f"solves at N={N}")
        cfg = MpcConfig(horizon_steps=N)
        n_ours = 15 if quick else (300 if N <= 40 else 120)
        n_cvx = 3 if quick else (40 if N <= 40 else 15)
        n_qp = 2 if quick else (15 if N <= 40 else 6)
        problems = [_problem(rng, N, cfg.dt_s, lim) for _ in range(n_ours)]
        tpl = SocpTemplate(cfg, lim, VOLUME)
        tpl.solve(*problems[0][:2], reference_ned_m=problems[0][2])  # build + first solve, not timed
        def ours(x: np.ndarray, u: np.ndarray, r: np.ndarray, tpl: SocpTemplate = tpl) -> Any:
            return tpl.solve(x, u, reference_ned_m=r, time_limit_s=1.0)

        t_ours, it_ours, f_ours, c_ours = _time_solver(ours, problems)
        row: dict[str, Any] = {"N": N}
        row["ours_ms"], row["ours_p99_ms"] = _stats_ms(t_ours)
        row["ours_cpu_ms"] = _stats_ms(c_ours)[0]
        row["ours_it"] = _median_int(it_ours)
        if CvxpyPursuerSocp is not None:
            cvx = CvxpyPursuerSocp(cfg, lim, VOLUME)
            cvx.solve(*problems[0])  # first solve compiles the parametrised problem, not timed
            t_cvx, it_cvx, _, c_cvx = _time_solver(cvx.solve, problems[:n_cvx])
            row["cvxpy_ms"], row["cvxpy_p99_ms"] = _stats_ms(t_cvx)
            row["cvxpy_cpu_ms"] = _stats_ms(c_cvx)[0]
            row["cvxpy_it"] = _median_int(it_cvx)
            row["cvxpy/ours"] = row["cvxpy_ms"] / row["ours_ms"]
            row["cvxpy/ours_cpu"] = row["cvxpy_cpu_ms"] / row["ours_cpu_ms"]
        qp = QpMpcPlanner(cfg, lim, VOLUME)
        qp_medians = []
        with _quiet_native_stdout():
            for b in backends:
                def via(x: np.ndarray, u: np.ndarray, r: np.ndarray, b: str = b, qp: QpMpcPlanner = qp) -> Any:
                    return qp.solve(x, u, r, solver=b)

                t_qp, it_qp, f_qp, _ = _time_solver(via, problems[:n_qp])
                if f_qp:
                    notes.append(f"N={N}: qp via {b} not solved on {f_qp} of {n_qp} instances (2 s cap; excluded)")
                med = _stats_ms(t_qp)[0]
                row[f"qp_{b}_ms"] = med
                if b == "osqp":
                    row["qp_osqp_it"] = _median_int(it_qp)
                qp_medians.append(med)
        if qp_medians:
            row["qp_best/ours"] = float(np.nanmin(qp_medians)) / row["ours_ms"]
        if quick and N > 10:
            row["nmpc_ms"] = math.nan
        else:
            nm = NmpcSlsqpPlanner(cfg, lim, VOLUME)
            hover = np.tile(-GRAVITY_NED_MPS2, (cfg.n_input_nodes, 1))
            budget = 2.0 if quick else 30.0
            n_nm = 1 if quick else 10
            per_solve_limit_s = 5.0 if quick else 60.0

            def nmpc(
                x: np.ndarray, u: np.ndarray, r: np.ndarray,
                nm: NmpcSlsqpPlanner = nm, hover: np.ndarray = hover, limit_s: float = per_solve_limit_s,
            ) -> Any:
                return nm.solve(x, u, r, initial_inputs=hover, time_limit_s=limit_s)

            t_nm, it_nm, f_nm, _ = _time_solver(nmpc, problems[:n_nm], budget_s=budget)
            row["nmpc_ms"], row["nmpc_p99_ms"] = _stats_ms(t_nm)
            row["nmpc_it"] = _median_int(it_nm)
            row["nmpc/ours"] = row["nmpc_ms"] / row["ours_ms"]
            row["nmpc_reps"] = len(t_nm)
            if f_nm:
                notes.append(
                    f"N={N}: SLSQP failed or exceeded {per_solve_limit_s:.0f} s on {f_nm} of {f_nm + len(t_nm)}"
                    " instances (excluded from its times)"
                )
        row["reps"] = len(t_ours)
        if f_ours:
            notes.append(f"N={N}: Clarabel SOCP failed on {f_ours} instances (excluded)")
        rows.append(row)
    if quick:
        notes.append("--quick: NMPC only for N = 10, QP through clarabel only, few repetitions")
    return rows


def _levelk_timings(quick: bool, summary: dict[str, Any]) -> None:
    """One pursuer's full decision in 3-vs-1 point-mass games; keys ``levelk_k{K}_{free|keepout}_*``."""
    dt = 0.1
    steps = 4 if quick else 30
    seeds = (1,) if quick else (1, 2)
    for k in (0, 1, 2):
        for keepout in (False, True):
            times, cpu, solves, ko_iters, levels = [], [], [], [], []
            params = {"level_k": k, "time_budget_s": 1.0, "keepout_separation_m": 3.0 if keepout else 0.0}
            for seed in seeds:
                rng = np.random.default_rng(1000 + seed)
                pursuers = [build_guidance("levelk_mpc", Role.PURSUER, params, None, VOLUME, name=f"p{i}") for i in range(3)]
                evader = build_guidance("levelk_mpc", Role.EVADER, {"level_k": 1, "time_budget_s": 1.0}, None, VOLUME)
                lo, hi = VOLUME.lower + 3.0, VOLUME.upper - 3.0
                P = [rng.uniform(lo, hi) for _ in range(4)]
                V = [rng.uniform(-2.0, 2.0, 3) for _ in range(4)]
                plans: list[Any] = [None, None, None]
                for step in range(steps):
                    t = step * dt
                    states = [PointMassState(P[i].copy(), V[i].copy()) for i in range(4)]
                    accs = []
                    new_plans = []
                    for i, g in enumerate(pursuers):
                        mates = [plans[j] for j in range(3) if j != i and plans[j] is not None] if keepout else []
                        c0, t0 = time.process_time(), time.perf_counter()
                        d = g.decide(t, states[i], [states[3]], mates)
                        elapsed, elapsed_cpu = time.perf_counter() - t0, time.process_time() - c0
                        if i == 0 and step > 0:  # pursuer 0, after its first (cold) decision
                            times.append(elapsed)
                            cpu.append(elapsed_cpu)
                            solves.append(d.stats.solves)
                            ko_iters.append(d.stats.keepout_iterations)
                            levels.append(d.stats.level_k)
                        accs.append(d.acceleration_ned_mps2)
                        new_plans.append(d.plan)
                    de = evader.decide(t, states[3], states[:3], [])
                    accs.append(de.acceleration_ned_mps2)
                    plans = new_plans
                    for i in range(4):
                        P[i], V[i] = P[i] + V[i] * dt + 0.5 * accs[i] * dt * dt, V[i] + accs[i] * dt
            key = f"levelk_k{k}_{'keepout' if keepout else 'free'}"
            _progress(f"{key}: {len(times)} decisions")
            med, p99 = _stats_ms(times)
            summary[f"{key}_median_ms"] = med
            summary[f"{key}_p99_ms"] = p99
            summary[f"{key}_cpu_median_ms"] = _stats_ms(cpu)[0]
            summary[f"{key}_solves"] = float(np.median(solves)) if solves else math.nan
            summary[f"{key}_min_level_reached"] = int(min(levels)) if levels else -1
            if keepout:
                summary[f"{key}_keepout_iterations"] = float(np.median(ko_iters)) if ko_iters else math.nan


def build_for_mission(mission: Mission, vehicle: VehicleSpec, **overrides: Any) -> Any:
    """A vehicle's shipped guidance, as the orchestrator builds it (own and opponents' airframes), with some
    parameters replaced."""
    return build_guidance(
        vehicle.guidance.kind,
        vehicle.role,
        {**vehicle.guidance.params_dict(), **overrides},
        vehicle.airframe,
        mission.volume,
        name=vehicle.name,
        opponent_airframes=[o.airframe for o in mission.vehicles if o.role is not vehicle.role],
    )


Tick = tuple[float, dict[str, PointMassState], dict[str, Plan]]


def record_games(mission: Mission, sets: tuple[int, ...], steps: int, capture_radius_m: float) -> tuple[list[list[Tick]], dict[str, float]]:
    """Seeded point-mass games of the shipped guidance: per game the states at every control period and the
    plans broadcast in the period before (what teammates see). Returns the games and their outcome."""
    dt = 1.0 / mission.rates.control_hz
    names = [v.name for v in mission.vehicles]
    evader = mission.evader.name
    pursuers = [v.name for v in mission.pursuers]
    games: list[list[Tick]] = []
    points = 0
    closest = math.inf
    for set_index in sets:
        start = sample_initial_positions(mission, set_index)
        laws = {v.name: build_for_mission(mission, v) for v in mission.vehicles}
        P = {n: np.array(start[n], float) for n in names}
        V = {n: np.zeros(3) for n in names}
        plans: dict[str, Plan] = {}
        ticks: list[Tick] = []
        for step in range(steps):
            t = step * dt
            states = {n: PointMassState(P[n].copy(), V[n].copy()) for n in names}
            ticks.append((t, states, dict(plans)))
            new_plans: dict[str, Plan] = {}
            for n in names:
                if n == evader:
                    d = laws[n].decide(t, states[n], [states[p] for p in pursuers], [])
                else:
                    d = laws[n].decide(t, states[n], [states[evader]], [plans[p] for p in pursuers if p != n and p in plans])
                a = d.acceleration_ned_mps2
                P[n], V[n] = P[n] + V[n] * dt + 0.5 * a * dt * dt, V[n] + a * dt
                new_plans[n] = d.plan
            plans = new_plans
            dist = min(float(np.linalg.norm(P[p] - P[evader])) for p in pursuers)
            closest = min(closest, dist)
            points += int(dist < capture_radius_m)
        games.append(ticks)
    return games, {"pursuer_time_points": float(points), "time_points": float(len(sets) * steps), "closest_m": closest}


def _reference_programs(
    law: LevelKGuidance, own: PointMassState, opps: list[PointMassState], t_s: float, mates: list[Plan]
) -> dict[str, tuple[Any, float]]:
    """The reference program(s) for one decision and their process CPU: ``"free"`` (the tracking or evasion
    program) and, for a pursuer with teammates' plans, ``"keepout"`` (the keep-out program of that many)."""
    out: dict[str, tuple[Any, float]] = {}
    c = time.process_time()
    ref = law.reference_program(own, opps)
    out["free"] = (ref, time.process_time() - c)
    if mates and law.role is Role.PURSUER:
        c = time.process_time()
        ref = law.reference_program(own, opps, t_s, mates)
        out["keepout"] = (ref, time.process_time() - c)
    return out


def replay_decisions(mission: Mission, vehicle: VehicleSpec, level: int, games: list[list[Tick]]) -> dict[str, Any]:
    """One vehicle's law at ``level`` deciding on the recorded states, timed against one program of the same shape."""
    law = build_for_mission(mission, vehicle, level_k=level)
    assert isinstance(law, LevelKGuidance)
    evader = mission.evader.name
    pursuers = [v.name for v in mission.pursuers]
    cpu, wall, one, programs = [], [], [], []
    nontight = repaired = early = warm = cut = carried = 0
    statuses: dict[str, int] = {}
    shapes = {"free": 0, "keepout": 0}
    for ticks in games:
        law.reset()
        for i, (t, states, plans) in enumerate(ticks):
            own = states[vehicle.name]
            if vehicle.role is Role.EVADER:
                opps, mates = [states[p] for p in pursuers], []
            else:
                opps, mates = [states[evader]], [plans[p] for p in pursuers if p != vehicle.name and p in plans]
            # the reference programs right before the decision on even ticks and right after it on odd ones, so
            # that neither gets the other's warm caches systematically; a pursuer with teammates gets both shapes
            # (tracking, keep-out) and is compared with the one its flown plan came from
            if i % 2 == 0:
                refs = _reference_programs(law, own, opps, t, mates)
            c0, w0 = time.process_time(), time.perf_counter()
            d = law.decide(t, own, opps, mates)
            dc, dw = time.process_time() - c0, time.perf_counter() - w0
            if i % 2 == 1:
                refs = _reference_programs(law, own, opps, t, mates)
            if i == 0:  # the first decision of a game builds templates and starts cold
                continue
            st = d.stats
            cpu.append(dc)
            wall.append(dw)
            shape = "keepout" if st.keepout_iterations > 0 and "keepout" in refs else "free"
            ref, dr = refs[shape]
            shapes[shape] += 1
            if ref.ok:
                one.append(dr)
            programs.append(st.solves)
            nontight += int(st.relaxation_gap_mps2 > 1e-3)
            repaired += int(st.thrust_repair_mps2 > REPAIR_REPORT_MPS2)
            early += st.early_stops
            warm += int(st.warm_started)
            carried += st.models_carried
            cut += int(st.fallback is None and st.level_k < level)
            statuses[st.status] = statuses.get(st.status, 0) + 1
    med, p99 = _stats_ms(cpu)
    one_med = _stats_ms(one)[0]
    ratio = med / one_med if one_med > 0 else math.nan
    row: dict[str, Any] = {
        "mission": mission.name,
        "role": vehicle.role.value,
        "k": level,
        "dec_ms": med,
        "dec_p99_ms": p99,
        "dec_wall_ms": _stats_ms(wall)[0],
        "dec_mean_ms": float(np.mean(cpu)) * 1e3 if cpu else math.nan,
        "one_ms": one_med,
        "ratio": ratio,
        "aim": ("yes" if ratio <= RATIO_AIMS[level] else "NO") if level in RATIO_AIMS else "-",
        "programs": float(np.median(programs)) if programs else math.nan,
        "programs_mean": float(np.mean(programs)) if programs else math.nan,
        "nontight": nontight,
        "repaired": repaired,
        "early": early,
        "warm": warm / max(1, len(programs)),
        "carried": carried / max(1, len(programs)),  # opponent models carried unsolved, per decision
        "cut": cut,
        "n": len(programs),
        "keepout_shape": shapes["keepout"],
        "statuses": ",".join(f"{k}={v}" for k, v in sorted(statuses.items())),
    }
    return row


def shipped_missions_table(quick: bool, summary: dict[str, Any], notes: list[str]) -> list[dict[str, Any]]:
    """The headline rows: every shipped mission, pursuer (the first) and evader, at levels 0, 1, 2."""
    rows: list[dict[str, Any]] = []
    for name in SHIPPED_MISSIONS:
        mission = load_mission(MISSIONS_DIR / f"{name}.toml")
        sets = RECORD_SETS[:1] if quick else (RECORD_SETS if name == "one_vs_one" else RECORD_SETS[:2])
        steps = 40 if quick else 150
        _progress(f"{name}: recording {len(sets)} point-mass games of {steps} steps")
        games, outcome = record_games(mission, sets, steps, mission.scoring.capture_radius_m)
        for key, value in outcome.items():
            summary[f"{name}_games_{key}"] = value
        for vehicle in (mission.pursuers[0], mission.evader):
            for level in LEVELS:
                _progress(f"{name}: {vehicle.role.value} at k={level}")
                rows.append(replay_decisions(mission, vehicle, level, games))
    misses = [f"{r['mission']} {r['role']} k={r['k']} ({r['ratio']:.2f})" for r in rows if r["aim"] == "NO"]
    summary["aim_decision_ratios_met"] = not misses
    if misses:
        notes.append("decision/program ratio above the aim: " + "; ".join(misses))
    return rows


def run(quick: bool) -> BenchResult:
    lim = VehicleLimits()
    notes: list[str] = []
    summary: dict[str, Any] = {}
    load_before = os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan
    rows = shipped_missions_table(quick, summary, notes)
    solve_rows = _solve_table(quick, lim, notes)
    summary["qp_backends_available"] = ",".join(available_qp_solvers())
    for r in solve_rows:
        for key in ("ours_ms", "ours_cpu_ms", "ours_it", "cvxpy_ms", "cvxpy/ours", "qp_best/ours", "nmpc_ms"):
            if key in r:
                summary[f"solve_n{r['N']}_{key}"] = r[key]
        notes.append(
            f"solve N={r['N']}: ours {r['ours_ms']:.2f} ms (p99 {r['ours_p99_ms']:.2f}, {r['ours_it']:.0f} it)"
            + (f", cvxpy {r['cvxpy_ms']:.2f} ms ({r['cvxpy/ours']:.1f}x)" if "cvxpy_ms" in r else "")
            + "".join(f", qp_{b} {r[f'qp_{b}_ms']:.2f} ms" for b in ("clarabel", "osqp", "highs") if f"qp_{b}_ms" in r)
            + (f", nmpc {r['nmpc_ms']:.1f} ms" if math.isfinite(r.get("nmpc_ms", math.nan)) else "")
        )
    r20 = next(r for r in solve_rows if r["N"] == 20)
    summary["socp_n20_median_ms"] = r20["ours_ms"]
    summary["socp_n20_cpu_median_ms"] = r20["ours_cpu_ms"]
    summary["aim_socp_n20_le_2ms"] = bool(r20["ours_ms"] <= 2.0)
    if "cvxpy/ours" in r20:
        summary["cvxpy_over_ours_n20"] = r20["cvxpy/ours"]
        summary["cvxpy_over_ours_cpu_n20"] = r20["cvxpy/ours_cpu"]
        summary["aim_3x_faster_than_cvxpy"] = bool(r20["cvxpy/ours"] >= 3.0)
    _levelk_timings(quick, summary)
    summary["load_average_1min"] = max(load_before, os.getloadavg()[0] if hasattr(os, "getloadavg") else math.nan)
    notes.append(
        "decision times are process CPU time on a shared machine (load average above): compare the ratio column,"
        " measured decision by decision against one program of the same shape in this run"
    )
    notes.append("solve table times are wall clock on a shared machine: compare within this table, not across runs")
    return BenchResult(
        area="guidance",
        title="guidance: decision cost in the shipped missions (ms, and x one cone program of the same shape)",
        rows=rows,
        summary=summary,
        notes=notes,
    )
