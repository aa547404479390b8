"""Plans at the ceiling while braking at a side wall (the 3-vs-1 match breaches of pursuer_2, t = 74.9-75.9 s).

The states are the logged truth of /work/evidence/three_vs_one_breaches.mcap. The pursuer rushes west at ~7.6 m/s
towards the west wall with its altitude at the 0.5 m ceiling margin (z = -11.5). Braking hardest horizontally
needs full tilt at full thrust, which also accelerates it upwards; with one volume slack per step shared by the
axes (and the conservative braking rows at full weight) the plan bought horizontal margin with a climb through
the ceiling and was still reported "solved".
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from sitl_peg.airframe import load_airframe
from sitl_peg.guidance import PointMassState, Role, build_guidance
from sitl_peg.guidance.problem import GuidanceConfigError, MpcConfig, VehicleLimits
from sitl_peg.guidance.socp import braking_coefficients_s
from sitl_peg.mission import MISSIONS_DIR, load_mission
from sitl_peg.orchestrator import run_match
from sitl_peg.rotations import GRAVITY_MPS2

MISSION = load_mission("missions/three_vs_one.toml")
CEILING_MARGIN_Z_M = MISSION.volume.lower[2] + 0.5  # -11.5

# (t_s, own position, own velocity, evader position, evader velocity) from the match log
LOGGED = [
    (74.88, [-5.439, -4.568, -11.562], [1.06, -7.64, -0.52], [-1.0, -9.433, -11.574], [8.32, -0.32, 1.22]),
    (75.17, [-4.835, -6.671, -11.721], [2.96, -7.04, -0.48], [1.349, -9.25, -11.114], [8.59, 2.05, 1.71]),
]


def _pursuer_2():  # type: ignore[no-untyped-def]
    v = MISSION.vehicle("pursuer_2")
    return build_guidance(v.guidance.kind, v.role, v.guidance.params_dict(), v.airframe, MISSION.volume, name=v.name)


@pytest.mark.parametrize("t_s, p, v, pe, ve", LOGGED)
def test_plan_does_not_climb_through_the_ceiling_while_braking_at_a_side_wall(t_s, p, v, pe, ve) -> None:  # type: ignore[no-untyped-def]
    g = _pursuer_2()
    assert g.role is Role.PURSUER
    d = g.decide(t_s, PointMassState(np.array(p), np.array(v)), [PointMassState(np.array(pe), np.array(ve))])
    z = d.plan.positions_ned_m[:, 2]
    # the climb it is already in can be stopped with the downward acceleration g - u_min: the plan may overshoot
    # by at most that stopping distance (plus one step of lag), never keep climbing
    vz_up = max(0.0, -v[2])
    a_down = GRAVITY_MPS2 - g.limits.u_min_mps2
    allowed_m = vz_up**2 / (2.0 * a_down) + vz_up * g.mpc.dt_s
    assert z.min() >= min(p[2], CEILING_MARGIN_Z_M) - allowed_m - 0.01, (z.min(), p[2], allowed_m)
    # it never leaves the hall while it can stay in, and heads back inside the margin by the end of the horizon
    assert z.min() >= MISSION.volume.lower[2]
    assert z[-1] >= CEILING_MARGIN_Z_M - 0.01
    # already above the margin: flagged, not reported as a clean "solved"
    assert d.stats.status == "volume_violated"


def test_a_plan_that_must_leave_the_margin_is_flagged() -> None:
    """Already climbing fast above the ceiling margin: no plan can stay inside it, so the decision says so."""
    g = _pursuer_2()
    own = PointMassState(np.array([0.0, 0.0, -11.9]), np.array([0.0, 0.0, -2.5]))
    ev = PointMassState(np.array([0.0, 3.0, -11.0]), np.zeros(3))
    d = g.decide(10.0, own, [ev])
    assert d.stats.status == "volume_violated", d.stats
    assert d.plan.positions_ned_m[-1, 2] >= CEILING_MARGIN_Z_M - 0.05  # and it comes back


def test_a_plan_inside_the_margin_is_not_flagged() -> None:
    g = _pursuer_2()
    own = PointMassState(np.array([0.0, 0.0, -7.0]), np.zeros(3))
    ev = PointMassState(np.array([3.0, 3.0, -6.0]), np.zeros(3))
    assert g.decide(10.0, own, [ev]).stats.status == "solved"


def _flown_clearances_m(own: tuple[list[float], list[float]], target: tuple[list[float], list[float]],
                        lag_s: float = 0.15, duration_s: float = 4.0) -> tuple[float, float]:
    """Smallest (ceiling, side-wall) clearance of a point mass flying pursuer_2's guidance with a first-order
    acceleration lag (the attitude and thrust loops), at 10 ms, against a target hugging the ceiling."""
    g = _pursuer_2()
    hall = MISSION.volume
    p, v, a = np.array(own[0], float), np.array(own[1], float), np.zeros(3)
    tp, tv = np.array(target[0], float), np.array(target[1], float)
    ceiling_m = side_m = float("inf")
    for i in range(round(duration_s / 0.1)):
        d = g.decide(i * 0.1, PointMassState(p.copy(), v.copy()), [PointMassState(tp.copy(), tv.copy())])
        for _ in range(10):
            a = a + (d.acceleration_ned_mps2 - a) * (0.01 / lag_s)
            p, v = p + v * 0.01 + 0.5 * a * 1e-4, v + a * 0.01
            ceiling_m = min(ceiling_m, float(p[2] - hall.lower[2]))
            side_m = min(side_m, float(np.min(np.minimum(p[:2] - hall.lower[:2], hall.upper[:2] - p[:2]))))
        tp = np.clip(tp + 0.1 * tv, hall.lower, hall.upper)
    return ceiling_m, side_m


CEILING_CASES = {
    # the match: at the ceiling margin, rushing west at 7.6 m/s, the evader along the ceiling ahead of it
    "logged_approach": (([-5.4, -4.6, -11.5], [1.0, -7.6, 0.0]), ([-1.0, -9.4, -11.6], [8.3, -0.3, 0.0])),
    # climbing towards the ceiling while rushing at the west wall, the target in the west-top edge
    "climbing_at_the_west_wall": (([0.0, -2.0, -11.0], [0.0, -9.0, -1.0]), ([0.0, -9.8, -11.9], [0.0, -1.0, -1.0])),
}


@pytest.mark.parametrize("case", sorted(CEILING_CASES))
def test_closed_loop_pursuit_along_the_ceiling_keeps_off_it_while_braking_at_a_wall(case: str) -> None:
    """Flown (not just planned) path with tracking lag: braking at the side wall no longer costs the ceiling
    (before the fix the same pursuits came within 0.18 and 0.04 m of it)."""
    ceiling_m, side_m = _flown_clearances_m(*CEILING_CASES[case])
    assert ceiling_m >= 0.3, ceiling_m
    assert side_m >= 0.5 - 0.1, side_m


# ---- corners: the wall-braking rows of two side walls and the ceiling bind at once --------------------------------

AIRFRAMES = ("x500.toml", "agile_evader.toml")


@pytest.mark.parametrize("airframe", AIRFRAMES)
def test_the_braking_decelerations_of_a_corner_need_one_thrust_vector(airframe: str) -> None:
    """The decelerations behind the wall-braking coefficients are achievable together: braking horizontally at
    the side-wall rows' deceleration and stopping a climb at the ceiling row's (or a descent at the floor row's)
    is one thrust inside the tilt cone and the thrust limits. (The agile evader's rows used to assume 11.2 m/s^2
    horizontally, which needs 7.8 m/s^2 of upward thrust, and a climb stop that leaves 4.0.)"""
    lim = VehicleLimits.from_airframe(load_airframe(Path("vehicle_models") / airframe))
    c = braking_coefficients_s(lim, MpcConfig().wall_braking_fraction)
    g = GRAVITY_MPS2
    turn_s = 2.0 * lim.max_tilt_rad / lim.max_tilt_rate_radps
    a_xy = lim.max_horizontal_speed_mps / (2.0 * (c[0, 0] - turn_s))
    a_climb_stop = lim.max_climb_speed_mps / (2.0 * c[1, 2])
    a_descent_stop = lim.max_descent_speed_mps / (2.0 * c[0, 2])
    for up in (g - a_climb_stop, g + a_descent_stop):  # upward specific thrust at the ceiling, at the floor
        tilt = np.arctan2(a_xy, up)
        assert up > 0.0 and tilt <= lim.max_tilt_rad + 1e-9, (airframe, up, np.degrees(tilt))
        assert lim.u_min_mps2 <= np.hypot(a_xy, up) <= lim.u_max_mps2 + 1e-9
    assert a_xy > 0.5 * g * np.tan(lim.max_tilt_rad) and a_climb_stop > 0.1 * g  # and no axis is left without braking


def test_the_side_wall_rows_count_the_distance_flown_while_the_thrust_turns_round() -> None:
    slow, instant = VehicleLimits(max_tilt_rate_radps=np.radians(100.0)), VehicleLimits(max_tilt_rate_radps=1e9)
    c_slow, c_instant = braking_coefficients_s(slow, 0.8), braking_coefficients_s(instant, 0.8)
    assert np.allclose(c_slow[:, :2] - c_instant[:, :2], 2.0 * slow.max_tilt_rad / slow.max_tilt_rate_radps, atol=1e-6)
    assert np.allclose(c_slow[:, 2], c_instant[:, 2])  # vertical braking turns nothing
    assert not braking_coefficients_s(slow, 0.0).any()  # fraction 0 still turns the rows off
    with pytest.raises(GuidanceConfigError, match="max_tilt_rate_radps"):
        VehicleLimits(max_tilt_rate_radps=0.0)


def _match_breaches(mission_file: str, seed: int, tmp_path: Path) -> dict[str, int]:
    m = load_mission(MISSIONS_DIR / mission_file).with_overrides(seed=seed)
    r = run_match(m, fleet="direct", speed_factor=math.inf, quiet=True, log_dir=tmp_path, handle_signals=False)
    assert not r.aborted and r.clock == "lockstep" and r.judge == "truth", r.end_reason
    return dict(r.scoreboard["breaches"])


@pytest.mark.parametrize(
    "mission_file, seed",
    [
        # the agile evader ran north-west into the top corner at 7 m/s climbing at 1.7 m/s; braking at the side
        # walls at full tilt took it 0.25 m through the ceiling, which gave the pursuer the match
        ("quick_one_vs_one.toml", 3),
        # the same in the thesis hall: two breaches of 0.43 and 0.37 m at the ceiling in the north-west corner
        ("one_vs_one_agile_evader.toml", 3),
    ],
)
def test_agile_evader_brakes_in_a_top_corner_without_leaving_the_hall(mission_file: str, seed: int, tmp_path: Path) -> None:
    """In-process vehicles (rigid body, PX4-style cascade), lockstep: nobody breaches in matches in which the
    evader used to breach the ceiling at a top corner."""
    assert _match_breaches(mission_file, seed, tmp_path) == {"pursuer": 0, "evader": 0}
