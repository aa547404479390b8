"""Speed factor: sim time runs K times faster than wall time and the trajectory (in sim time) is the same."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest
from vehicle_helpers import MavlinkClient, TruthListener, start_vehicle

pytestmark = pytest.mark.slow

MAV_CMD_COMPONENT_ARM_DISARM = 400
MAV_CMD_NAV_TAKEOFF = 22


def _takeoff_profile(tmp_path: Any, k: float, climb_sim_s: float = 3.5) -> tuple[np.ndarray, np.ndarray, float]:
    """Truth (sim time, altitude) of a MIS_TAKEOFF_ALT takeoff at speed factor k, plus sim/wall rate."""
    h = start_vehicle(speed_factor=k, truth=True, tmp_dir=tmp_path)
    try:
        assert h.truth_port is not None
        truth = TruthListener(h.truth_port)
        client = MavlinkClient(h)
        try:
            client.wait_for("HEARTBEAT", 10.0)
            assert client.command(MAV_CMD_COMPONENT_ARM_DISARM, 1.0).result == 0
            nan = float("nan")
            assert client.command(MAV_CMD_NAV_TAKEOFF, nan, nan, nan, nan, nan, nan, nan).result == 0
            samples = truth.collect(climb_sim_s / k + 0.3)
        finally:
            client.close()
            truth.close()
    finally:
        h.stop()
    wall = np.array([s[0] for s in samples])
    sim = np.array([s[1] for s in samples])
    alt = np.array([s[2].alt * 1e-3 - 488.0 for s in samples])  # height above the default home (488 m AMSL)
    # samples queued in the socket before collect() started arrive in a burst: measure the rate after it
    j = int(np.argmax(wall > wall[0] + 0.2))
    rate = (sim[-1] - sim[j]) / (wall[-1] - wall[j])
    return sim, alt, rate


def _liftoff_time(sim: np.ndarray, alt: np.ndarray, threshold_m: float = 0.05) -> float:
    i = int(np.argmax(alt > threshold_m))
    assert alt[i] > threshold_m, "the vehicle never lifted off"
    return float(np.interp(threshold_m, [alt[i - 1], alt[i]], [sim[i - 1], sim[i]]))


def test_speed_factor_runs_sim_time_faster_with_the_same_trajectory(tmp_path: Any) -> None:
    sim1, alt1, rate1 = _takeoff_profile(tmp_path, 1.0)
    sim4, alt4, rate4 = _takeoff_profile(tmp_path, 4.0)
    assert rate1 == pytest.approx(1.0, rel=0.1)
    assert rate4 == pytest.approx(4.0, rel=0.1)
    # the same climb, sample by sample in sim time after lift-off (the takeoff command lands at a different
    # sim instant in each run, so the curves are aligned at lift-off)
    t1, t4 = _liftoff_time(sim1, alt1), _liftoff_time(sim4, alt4)
    tau = np.linspace(0.0, 2.0, 41)
    z1 = np.interp(t1 + tau, sim1, alt1)
    z4 = np.interp(t4 + tau, sim4, alt4)
    assert z1[-1] > 1.5  # it really climbed
    assert np.max(np.abs(z1 - z4)) < 0.03


def test_below_real_time_heartbeats_keep_one_hertz_of_wall_time(tmp_path: Any) -> None:
    """At K < 1 the 1 Hz sim-time heartbeat would starve MAVSDK's 3 s link timeout; the vehicle keeps 1 Hz wall."""
    import time

    h = start_vehicle(speed_factor=0.25, tmp_dir=tmp_path)
    client = MavlinkClient(h)
    try:
        t0 = time.monotonic()
        beats: list[float] = []
        stamps: list[tuple[float, int]] = []
        while time.monotonic() - t0 < 3.5:
            for msg in client.recv(0.05):
                if msg.get_type() == "HEARTBEAT":
                    beats.append(time.monotonic())
                elif msg.get_type() == "ATTITUDE_QUATERNION":
                    stamps.append((time.monotonic(), msg.time_boot_ms))
    finally:
        client.close()
        h.stop()
    assert len(beats) >= 3 and max(np.diff(beats)) < 1.3
    (w0, s0), (w1, s1) = stamps[0], stamps[-1]
    assert (s1 - s0) * 1e-3 / (w1 - w0) == pytest.approx(0.25, rel=0.15)  # sim time still runs at K
