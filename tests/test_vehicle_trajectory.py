"""The vehicle's numerics stay what they were: a scripted flight (every setpoint kind, takeoff, HOLD, LAND,
auto-disarm) matches the reference recorded from the vehicle before its loop and hot path were reworked."""

from __future__ import annotations

import numpy as np
from trajectory_script import COLUMNS, REFERENCE, fly_script, make_vehicle


def test_scripted_flight_matches_the_recorded_reference() -> None:
    ref = np.load(REFERENCE)
    assert tuple(ref["columns"]) == COLUMNS
    expected = ref["trajectory"]
    v = make_vehicle()
    try:
        got = fly_script(v)
    finally:
        v.close()
    assert got.shape == expected.shape
    np.testing.assert_array_equal(got[:, 0], expected[:, 0])
    np.testing.assert_array_equal(got[:, -2:], expected[:, -2:])  # armed and mode at every sample
    # floating-point tolerance: the same maths, possibly evaluated in a different order
    np.testing.assert_allclose(got[:, 1:-2], expected[:, 1:-2], rtol=0, atol=1e-9)
