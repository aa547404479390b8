"""The pursuer holds a capture in the thesis hall (``missions/one_vs_one.toml``: x500 against x500, level-1 convex MPC
on both sides, the shipped parameters): one game from a seeded start, in-process vehicles (rigid body, PX4-style
cascade), lockstep, the campaign's 20 ms compute latency. Results only, never speed.

Before the velocity-matching term (``velocity_weight``) and the lead on the horizontal thrust command
(``actuation_lag_s``), the pursuer reached the evader with several m/s of closing speed and left the capture radius
again within a few time-points; these games are ones where the shipped pursuer now follows the evader through its
turns for a long stretch inside the radius.
"""

from __future__ import annotations

import io
import math
from typing import Any

import numpy as np
import pytest
from game_helpers import ONE_GAME

from sitl_peg.game.scoring import ScoreEventKind
from sitl_peg.guidance import LevelKGuidance, PointMassState, Role, build_guidance
from sitl_peg.guidance.problem import GRAVITY_NED_MPS2, MpcConfig, VehicleLimits, saturate_thrust
from sitl_peg.guidance.socp import SocpTemplate, reference_velocities
from sitl_peg.mission import MISSIONS_DIR, load_mission
from sitl_peg.orchestrator import run_match
from sitl_peg.orchestrator.sinks import NullSink, RefereeUpdated

#: the pursuer's guidance before the capture-hold terms (thesis eq. 3.3 alone, the planned input sent as is)
THESIS_PURSUER = {"vehicles[0].guidance.velocity_weight": 0.0, "vehicles[0].guidance.actuation_lag_s": 0.0}


class _Streaks(NullSink):
    """The pursuer's time-points of the first game and its longest run of consecutive ones (no evader time-point
    between them: the pursuer stayed inside the capture radius)."""

    def __init__(self) -> None:
        self.points = self.run = self.longest = 0

    def on_referee(self, e: RefereeUpdated) -> None:
        for ev in e.update.events:
            if ev.kind is not ScoreEventKind.TIME_POINT or ev.side is None:
                continue
            if ev.side.value == "pursuer" and ev.detail.startswith("distance"):
                self.points += 1
                self.run += 1
                self.longest = max(self.longest, self.run)
            else:
                self.run = 0


def _game(seed: int, **overrides: Any) -> _Streaks:
    m = load_mission(MISSIONS_DIR / "one_vs_one.toml").with_overrides(seed=seed, values={**ONE_GAME, **overrides})
    sink = _Streaks()
    r = run_match(m, fleet="direct", speed_factor=math.inf, quiet=True, output=io.StringIO(), record=False,
                  handle_signals=False, sinks=(sink,))
    assert not r.aborted and r.clock == "lockstep" and r.judge == "truth", r.end_reason
    assert dict(r.scoreboard["breaches"]) == {"pursuer": 0, "evader": 0}
    return sink


#: seed: (time-points of the shipped pursuer at least, its longest hold at least). Measured: seed 1, 87 time-points
#: with a longest hold of 31 (the thesis pursuer: 0 and 0); seed 8, 78 and 30 (before: 4 and 2)
HOLDS = {1: (70, 20), 8: (60, 20)}


@pytest.mark.parametrize("seed", sorted(HOLDS))
def test_shipped_pursuer_holds_the_capture_where_the_thesis_pursuer_flew_through(seed: int) -> None:
    points, hold = HOLDS[seed]
    shipped = _game(seed)
    assert shipped.points >= points and shipped.longest >= hold, (shipped.points, shipped.longest)
    before = _game(seed, **THESIS_PURSUER)  # the control: the same start, the pursuer without the two terms
    assert before.longest < hold // 2, (before.points, before.longest)


# ------------------------------------------------------------------ the two terms, unit by unit
HALL = load_mission(MISSIONS_DIR / "one_vs_one.toml").volume


def test_reference_velocities_of_a_constant_velocity_prediction_are_exact() -> None:
    k = np.arange(1, 21)[:, None] * 0.1
    ref = np.array([1.0, -2.0, -7.0]) + k * np.array([4.0, -3.0, 0.5])
    assert np.allclose(reference_velocities(ref, 0.1), [4.0, -3.0, 0.5])


@pytest.mark.parametrize("n", [2, 3, 4, 20])
def test_reference_velocities_are_numpys_gradient_bit_for_bit(n: int) -> None:
    ref = np.random.default_rng(n).uniform(-10.0, 10.0, (n, 3))
    assert np.array_equal(reference_velocities(ref, 0.1), np.gradient(ref, 0.1, axis=0))


def test_velocity_term_brings_the_planned_velocity_to_the_evaders() -> None:
    """A pursuer flying at 6 m/s at an evader crossing at 3 m/s 4 m ahead: thesis eq. 3.3 alone plans to enter the
    capture radius at 3.4 m/s of relative speed and to overshoot; with the velocity term it plans a matched
    velocity (and does not overshoot)."""
    k = np.arange(1, 21)[:, None] * 0.1
    evader = np.array([0.0, 0.0, -7.0]) + k * np.array([0.0, 3.0, 0.0])
    x0, hover = np.array([-4.0, 0.0, -7.0, 6.0, 0.0, 0.0]), -GRAVITY_NED_MPS2
    rel = {}
    for vw in (0.0, 2.0):
        s = SocpTemplate(MpcConfig(velocity_weight=vw), VehicleLimits(), HALL).solve(x0, hover, reference_ned_m=evader)
        assert s.ok
        rel[vw] = np.linalg.norm(s.velocities_ned_mps[1:] - [0.0, 3.0, 0.0], axis=1)
        overshoot = float(s.positions_ned_m[:, 0].max())
        assert (overshoot > 0.0) if vw == 0.0 else (overshoot < 0.0)
    assert rel[2.0][-1] < 0.2 < 1.0 < rel[0.0][:10].max()
    assert np.all(rel[2.0] <= rel[0.0][0])


def test_the_lead_acts_on_the_horizontal_command_only() -> None:
    """The flown command leads the plan's first input by (T / dt) (u_0 - u_prev) on the horizontal axes; the
    vertical axis, the plan and the next Delta u_0 keep the planned input."""
    m = load_mission(MISSIONS_DIR / "one_vs_one.toml")
    v = m.vehicle("pursuer")
    params = {**v.guidance.params_dict(), "time_budget_s": 2.0}
    opponents = [m.vehicle("evader").airframe]
    lead = build_guidance("levelk_mpc", Role.PURSUER, params, v.airframe, HALL, name="p", opponent_airframes=opponents)
    assert isinstance(lead, LevelKGuidance) and lead.game.actuation_lag_s == pytest.approx(0.1)
    own, ev = PointMassState(np.array([-4.0, 0.0, -7.0]), np.zeros(3)), PointMassState(np.array([3.0, 2.0, -7.0]), np.zeros(3))
    u_prev = lead._last_u.copy()  # hover before the first decision
    d = lead.decide(0.0, own, [ev])
    u0 = d.plan.specific_thrust_ned_mps2[0]
    cmd = d.acceleration_ned_mps2 - GRAVITY_NED_MPS2
    expected = u0 + np.array([1.0, 1.0, 0.0]) * (0.1 / 0.1) * (u0 - u_prev)
    assert np.allclose(cmd, saturate_thrust(expected, lead.limits))
    assert cmd[2] == pytest.approx(u0[2]) and np.allclose(lead._last_u, u0)
