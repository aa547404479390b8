"""The paced loop's input timing, in-process: a datagram is stamped with the physics step the schedule asked
for at its kernel arrival time and acted on exactly at that step; sim time is an exact step count."""

from __future__ import annotations

import socket
import time
from collections import deque
from typing import Any

from pymavlink.dialects.v20 import common as m
from vehicle_helpers import X500, free_udp_port

from sitl_peg.airframe import load_airframe
from sitl_peg.vehicle import PHYSICS_STEP_US, Vehicle, VehicleConfig, _Input

AIRFRAME = load_airframe(X500)


def _vehicle() -> Vehicle:
    return Vehicle(VehicleConfig(AIRFRAME, api_port=free_udp_port(), local_port=0, gcs_port=0))


def _ping(seq: int) -> bytes:
    tx = m.MAVLink(None, srcSystem=245, srcComponent=190)
    return bytes(m.MAVLink_ping_message(1, seq, 0, 0).pack(tx))


def test_input_is_stamped_with_the_step_due_at_its_arrival_not_at_its_reading() -> None:
    v = _vehicle()
    sender = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        ep = v.link.links[0].endpoint
        assert ep.enable_receive_timestamps()
        base = time.monotonic()

        def scheduled(t: float) -> int:  # one step per wall millisecond since base
            return int((t - base) * 1000.0)

        # The kernel turns arrival stamping on a moment after the first socket asks for it (until then a datagram
        # is stamped when it is read, so it acts at the read step): try a few datagrams.
        stamped_early = False
        for i in range(50):
            sender.sendto(_ping(i), ("127.0.0.1", v.api_local_port))
            time.sleep(0.05)  # read at least 50 "steps" after it arrived
            now = time.monotonic()
            inbox: deque[_Input] = deque()
            v._read_input({ep.fileno(): ep}, inbox, scheduled, now, True)
            (item,) = inbox
            assert item.data == _ping(i)
            assert item.due_steps <= scheduled(now) and item.wall_s <= now  # never later than its reading
            if item.due_steps <= scheduled(now) - 40:
                stamped_early = True
                break
        assert stamped_early
    finally:
        sender.close()
        v.close()


def test_stamped_input_acts_exactly_at_its_step_while_the_due_steps_run(monkeypatch: Any) -> None:
    v = _vehicle()
    try:
        ep = v.link.links[0].endpoint
        seen: list[tuple[int, int]] = []
        original = v.link.handle_received

        def spy(endpoint: Any, data: bytes, addr: Any, t_s: float, wall_s: float) -> int:
            seen.append((v.steps, round(t_s * 1e6)))
            return original(endpoint, data, addr, t_s, wall_s)

        monkeypatch.setattr(v.link, "handle_received", spy)
        addr = ("127.0.0.1", 9)
        inbox: deque[_Input] = deque(
            [_Input(0, ep, _ping(1), addr, 0.0), _Input(3, ep, _ping(2), addr, 0.0), _Input(7, ep, _ping(3), addr, 0.0)]
        )
        v._steps_with_input(10, inbox)
        assert v.steps == 10 and not inbox
        assert seen == [(0, 0), (3, 3 * PHYSICS_STEP_US), (7, 7 * PHYSICS_STEP_US)]
        late = deque([_Input(12, ep, _ping(4), addr, 0.0)])
        v._steps_with_input(11, late)  # stamped beyond this batch: it waits for its step
        assert v.steps == 11 and len(late) == 1
    finally:
        v.close()


def test_sim_time_is_an_exact_step_count() -> None:
    v = _vehicle()
    try:
        for _ in range(12_345):
            v._advance()
        assert v.steps == 12_345 and v.t_us == 12_345 * PHYSICS_STEP_US
        assert v.link._time_boot_ms() == 0  # the link stamps the time it was last given, not the vehicle's
        v.link.service(v.t_s, 0.0)
        assert v.link._time_boot_ms() == 12_345 * PHYSICS_STEP_US // 1000
    finally:
        v.close()


class _CountingNumpy:
    """Stands in for ``numpy`` in a module: counts calls of the array constructors, forwards everything else."""

    CONSTRUCTORS = frozenset({"array", "asarray", "zeros", "ones", "full", "empty", "concatenate", "stack"})

    def __init__(self, real: Any) -> None:
        self._real = real
        self.calls: list[str] = []

    def __getattr__(self, name: str) -> Any:
        attr = getattr(self._real, name)
        if name in self.CONSTRUCTORS:

            def counted(*args: Any, **kwargs: Any) -> Any:
                self.calls.append(name)
                return attr(*args, **kwargs)

            return counted
        return attr


def test_the_per_step_path_creates_no_numpy_arrays(monkeypatch: Any) -> None:
    """Hovering in OFFBOARD, taking off and landing: physics, cascade and commander build no numpy arrays per step."""
    import numpy as np

    from sitl_peg.autopilot import commander as commander_mod
    from sitl_peg.autopilot import control as control_mod
    from sitl_peg.physics import quadrotor as quadrotor_mod

    v = _vehicle()
    try:
        c = v.commander
        c.arm(0.0)
        c.takeoff(0.0, None)
        counters = {}
        for mod in (control_mod, quadrotor_mod, commander_mod):
            counters[mod.__name__] = _CountingNumpy(np)
            monkeypatch.setattr(mod, "np", counters[mod.__name__])
        for _ in range(300):  # the takeoff ramp
            v._advance()
        assert c.mode.name == "TAKEOFF"
        takeoff_calls = {k: list(x.calls) for k, x in counters.items()}
        for _ in range(900):  # climbs out, holds
            v._advance()
        for x in counters.values():
            x.calls.clear()
        for _ in range(250):  # hover in HOLD: the stored setpoint
            v._advance()
        assert all(not x.calls for x in counters.values()), {k: x.calls[:5] for k, x in counters.items()}
        assert all(not calls for calls in takeoff_calls.values()), takeoff_calls
    finally:
        v.close()


def test_paced_run_serves_input_with_and_without_kernel_arrival_times() -> None:
    """A PING waiting before the loop starts is answered, whether datagrams carry arrival times or not."""
    import select as select_mod

    for stamped in (True, False):
        client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        client.bind(("127.0.0.1", 0))
        v = Vehicle(VehicleConfig(AIRFRAME, api_port=int(client.getsockname()[1]), local_port=0, gcs_port=0, speed_factor=4.0))
        try:
            v._rx_stamped = stamped and v._rx_stamped
            client.sendto(_ping(77), ("127.0.0.1", v.api_local_port))
            stats = v.run(max_sim_time_s=0.4)
            assert v.steps == 100 and stats.steps == 100
            rx = m.MAVLink(None)
            echoed = False
            while select_mod.select([client], [], [], 0)[0]:
                for msg in rx.parse_buffer(client.recv(65535)) or []:
                    if msg.get_type() == "PING" and msg.seq == 77:
                        echoed = msg.target_system == 245
            assert echoed, f"no PING echo (stamped={stamped})"
        finally:
            v.close()
            client.close()
