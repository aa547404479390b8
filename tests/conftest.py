"""Shared fixtures."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
from hypothesis import settings
from vehicle_helpers import VehicleHandle, start_vehicle

# Property tests judge results, never speed: no per-example deadline (a busy machine would fail them). They draw the
# same examples on every run, so `make test` cannot meet a new counterexample by chance; HYPOTHESIS_PROFILE=explore
# draws new ones on every run to look for them.
settings.register_profile("sitl-peg", deadline=None, derandomize=True)
settings.register_profile("explore", deadline=None)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "sitl-peg"))


@pytest.fixture
def vehicle(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Callable[..., VehicleHandle]]:
    """Starts vehicle processes (``start_vehicle`` keywords; the speed factor defaults to the test module's ``K``)
    and stops them after the test, checking each left its exit summary without socket errors."""
    handles: list[VehicleHandle] = []

    def _start(**kw: Any) -> VehicleHandle:
        kw.setdefault("speed_factor", getattr(request.module, "K", 1.0))
        h = start_vehicle(tmp_dir=tmp_path, **kw)
        handles.append(h)
        return h

    yield _start
    for h in handles:
        summary = h.stop()
        assert summary, f"vehicle exited without its summary; stderr:\n{h.stderr_text()[-2000:]}"
        assert summary["rejects"]["socket_error"] == 0


@pytest.fixture
def rig(request: pytest.FixtureRequest) -> Iterator[Any]:
    """The test module's ``Rig`` (an in-process vehicle with a MAVLink client on loopback), run for 0.1 s of sim
    time first, closed after the test."""
    r = request.module.Rig()
    r.pump(0.1)
    yield r
    r.close()
