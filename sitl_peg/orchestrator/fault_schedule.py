"""A run's injected faults over time (the mission's ``[[faults]]``, :mod:`sitl_peg.faults`): what each vehicle is
given at launch, what the orchestrator does at each fault's time, and one logged event per start and end.

- Faults the vehicle applies itself (link, wind, motor degradation, GNSS) go to the vehicle process at launch as
  ``--fault`` options (SITL) or into the in-process vehicle (direct fleet); they act at their sim time inside the
  vehicle. The orchestrator only logs them when they start and end.
- ``motor_failure``: MAV_CMD_INJECT_FAILURE (motor ``motor``, type OFF; at the end type OK) through MAVSDK's
  failure plugin after setting SYS_FAILURE_EN = 1, as on PX4 (direct fleet: the same effect in process).
- ``process_kill``: SIGKILL of the vehicle process (direct fleet: the vehicle stops and is reported dead).
- ``guidance_stall``: the vehicle's agent makes no decision until the end (its last plan keeps being flown).

The schedule runs on the match loop's control ticks (:attr:`MatchLoop.fault_hook`), in games and while
repositioning; a fault due earlier (during set-up) acts on the first tick. A motor failure is awaited before the
tick goes on: in lockstep sim time waits until the vehicle has acknowledged it, so it acts at the tick's sim time
in every run. Events carry the fault's scheduled
time and the tick's sim time. Link faults on the direct fleet are logged as skipped (it has no link).
Scoring follows the mission's fault rules (a killed vehicle is a lost vehicle, a stalled one flies on, ...).
"""

from __future__ import annotations

import math
from collections.abc import Awaitable, Sequence
from dataclasses import dataclass
from typing import Any

from sitl_peg.faults import LINK_KINDS, VEHICLE_KINDS, FaultKind, FaultSpec
from sitl_peg.orchestrator.sinks import RunSink, TextLogged


@dataclass(frozen=True)
class _Entry:
    t_s: float
    order: int
    edge: str  # "start" | "end"
    index: int
    spec: FaultSpec


class FaultSchedule:
    """See the module docstring. ``vehicles``: names in mission order (the index seeds each vehicle's draws)."""

    def __init__(self, faults: Sequence[FaultSpec], vehicles: Sequence[str], fleet_kind: str, seed: int, sink: RunSink,
                 external: bool = False) -> None:  # fmt: skip
        self.faults = tuple(faults)
        self.external = external  # --connect: the autopilots are not ours (their own faults need their own --fault)
        self.vehicles = list(vehicles)
        self.fleet_kind = fleet_kind
        self.seed = int(seed)
        self.sink = sink
        entries = []
        for i, f in enumerate(self.faults):
            entries.append(_Entry(f.at_s, 2 * i, "start", i, f))
            if math.isfinite(f.end_s) and f.kind is not FaultKind.PROCESS_KILL:
                entries.append(_Entry(f.end_s, 2 * i + 1, "end", i, f))
        self._pending = sorted(entries, key=lambda e: (e.t_s, e.order))
        self.events: list[dict[str, Any]] = []

    # ------------------------------------------------------------------ launch
    def vehicle_faults(self, name: str) -> tuple[FaultSpec, ...]:
        """The faults ``name`` applies itself (sitl_peg.faults.VEHICLE_KINDS)."""
        return tuple(f for f in self.faults if f.vehicle == name and f.kind in VEHICLE_KINDS)

    def fault_entropy(self, name: str) -> list[int]:
        """The seed entropy of ``name``'s own faults (the vehicle process gets the same through --fault-seed)."""
        return [self.seed, self.vehicles.index(name)]

    def downlink_faulted(self) -> frozenset[str]:
        """Vehicles with a link fault on their downlink: a lockstep tick cannot wait for their telemetry (it may be
        lost or late by design), so it takes what MAVSDK has delivered."""
        return frozenset(f.vehicle for f in self.faults if f.kind in LINK_KINDS and f.direction in ("both", "downlink"))

    def uplink_faulted(self) -> frozenset[str]:
        """Vehicles with a link fault on their uplink: a lockstep grant cannot wait for their setpoints."""
        return frozenset(f.vehicle for f in self.faults if f.kind in LINK_KINDS and f.direction in ("both", "uplink"))

    def launch_args(self, name: str) -> tuple[str, ...]:
        """``sitl-peg vehicle`` options for ``name``: its faults and their seed."""
        specs = self.vehicle_faults(name)
        if not specs:
            return ()
        args: list[str] = ["--fault-seed", str(self.seed)]
        for f in specs:
            args += ["--fault", f.to_cli()]
        return tuple(args)

    # ------------------------------------------------------------------ run time
    def on_tick(self, loop: Any, t_s: float) -> Awaitable[None] | None:
        """Act on and log every start/end due by ``t_s`` (the match loop's fault hook); an awaitable when a failure
        injection must be waited for."""
        waits: list[Awaitable[None]] = []
        while self._pending and self._pending[0].t_s <= t_s + 1e-9:
            e = self._pending.pop(0)
            w = self._fire(loop, e, t_s)
            if w is not None:
                waits.append(w)
        if not waits:
            return None
        return self._wait_all(waits)

    async def _wait_all(self, waits: list[Awaitable[None]]) -> None:
        for w in waits:
            await w

    def _fire(self, loop: Any, e: _Entry, t_s: float) -> Awaitable[None] | None:
        f = e.spec
        fleet = loop.fleet
        note = ""
        wait: Awaitable[None] | None = None
        if e.edge == "start":
            if f.kind is FaultKind.PROCESS_KILL:
                killer = getattr(fleet, "kill", None)
                if killer is None or not killer(f.vehicle):
                    note = " (not applied: the orchestrator does not own that vehicle's process)"
            elif f.kind is FaultKind.GUIDANCE_STALL:
                loop.agents[f.vehicle].stalled_until_s = f.end_s
            elif f.kind is FaultKind.MOTOR_FAILURE:
                wait = self._inject(fleet, f, "OFF")
            elif f.kind in LINK_KINDS and self.fleet_kind == "direct":
                note = " (skipped: the in-process fleet has no link)"
            elif f.kind in VEHICLE_KINDS and self.external:
                note = " (not applied: an external autopilot applies its own faults, e.g. sitl-peg vehicle --fault)"
        elif f.kind is FaultKind.MOTOR_FAILURE:
            wait = self._inject(fleet, f, "OK")
        elif f.kind is FaultKind.GUIDANCE_STALL:
            loop.agents[f.vehicle].stalled_until_s = -math.inf
        text = f"{f.describe()}: {'started' if e.edge == 'start' else 'ended'}{note}"
        event = {"t_s": t_s, "scheduled_s": e.t_s, "edge": e.edge, "vehicle": f.vehicle, "kind": f.kind.value,
                 "index": e.index, "text": text}  # fmt: skip
        self.events.append(event)
        self.sink.on_text(TextLogged(t_s, text, "warning", "faults"))
        return wait

    def _inject(self, fleet: Any, f: FaultSpec, failure_type: str) -> Awaitable[None] | None:
        inject = getattr(fleet, "inject_failure", None)
        if inject is None:
            return None

        async def run() -> None:
            try:
                await inject(f.vehicle, "SYSTEM_MOTOR", failure_type, f.motor)
            except Exception as exc:  # noqa: BLE001 - a failed injection is logged, the run goes on
                self.sink.on_text(TextLogged(fleet.now_s(), f"{f.describe()}: injection failed: {exc}", "error", "faults"))

        return run()
