"""A MAVLink UDP relay between one MAVSDK client and one vehicle, on asyncio datagram endpoints (no thread per
packet): it signs what the client sends (MAVSDK 4.1 cannot sign), verifies and strips what the vehicle sends, and
can lose, delay and cut datagrams per direction (a lossy link for rehearsals, tests and benchmarks).

::

    MAVSDK udpin://127.0.0.1:C  <->  relay client side (any port)  |  relay vehicle side :V  <->  vehicle --api-port V

Each side has one partner: the client side takes datagrams only from 127.0.0.1:C (where MAVSDK's ``udpin``
socket sends from), the vehicle side only from the vehicle's address (given, or with signing the first sender
of a correctly signed frame); everything else is counted and dropped. With a key, a client frame that cannot be
signed (MAVLink 1, unknown id) is dropped and a vehicle frame that is not correctly signed is dropped. Loss and
latency come from :class:`sitl_peg.faults.LinkDirection` decisions in wall seconds since the relay started; a
frame is signed when it leaves, after its delay, so the signing timestamps stay in order.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

from sitl_peg.faults import FaultSpec, VehicleFaults
from sitl_peg.link import signing as sg


@dataclass
class RelayStats:
    uplink_datagrams: int = 0  # client -> vehicle, forwarded
    downlink_datagrams: int = 0  # vehicle -> client, forwarded
    uplink_lost: int = 0  # dropped by the injected loss/outage
    downlink_lost: int = 0
    foreign: int = 0  # from neither partner
    rejected_frames: int = 0  # vehicle frames not correctly signed, client frames that cannot be signed
    extra: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, int]:
        return {k: v for k, v in self.__dict__.items() if k != "extra"} | self.extra


class _Side(asyncio.DatagramProtocol):
    def __init__(self, relay: MavlinkRelay, side: str) -> None:
        self.relay, self.side = relay, side

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        if self.side == "client":
            self.relay._from_client(data, addr)
        else:
            self.relay._from_vehicle(data, addr)

    def error_received(self, exc: Exception) -> None:  # ECONNREFUSED of an earlier send: the peer is not up yet
        pass


class MavlinkRelay:
    """See the module docstring. ``await start()``, then give the vehicle ``vehicle_side_port`` as its API port."""

    def __init__(
        self,
        client_port: int,
        *,
        vehicle_addr: tuple[str, int] | None = None,
        key: bytes | None = None,
        faults: Sequence[FaultSpec] = (),
        seed: Sequence[int] = (0,),
        link_id: int = 0,
        host: str = "127.0.0.1",
    ) -> None:
        self.client_addr = (host, int(client_port))
        self.vehicle_addr = vehicle_addr
        self.key = key
        self.signer = sg.Signer(key, link_id) if key is not None else None
        self.verifier = sg.Verifier(key) if key is not None else None
        self.faults = VehicleFaults(faults, list(seed)) if faults else None
        self.host = host
        self.stats = RelayStats()
        self._client: asyncio.DatagramTransport | None = None
        self._vehicle: asyncio.DatagramTransport | None = None
        self.vehicle_side_port = 0
        self.client_side_port = 0
        self._t0 = time.monotonic()
        self._loop: asyncio.AbstractEventLoop | None = None

    async def start(self) -> MavlinkRelay:
        return await self.start_on(self.host, 0)

    async def start_on(self, vehicle_host: str, vehicle_port: int) -> MavlinkRelay:
        """Start with the vehicle side bound to ``vehicle_host:vehicle_port`` (an autopilot's fixed target, e.g.
        ``0.0.0.0:14540`` for ``--connect``); the client side binds any free port on the relay's host."""
        loop = self._loop = asyncio.get_running_loop()
        vt, _ = await loop.create_datagram_endpoint(lambda: _Side(self, "vehicle"), local_addr=(vehicle_host, vehicle_port))
        ct, _ = await loop.create_datagram_endpoint(lambda: _Side(self, "client"), local_addr=(self.host, 0))
        self._vehicle, self._client = vt, ct  # type: ignore[assignment]
        self.vehicle_side_port = int(vt.get_extra_info("sockname")[1])
        self.client_side_port = int(ct.get_extra_info("sockname")[1])
        self._t0 = time.monotonic()
        return self

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://{self.client_addr[0]}:{self.client_addr[1]}"

    def close(self) -> None:
        for t in (self._client, self._vehicle):
            if t is not None:
                t.close()
        self._client = self._vehicle = None

    def _t(self) -> float:
        return time.monotonic() - self._t0

    def _decide(self, uplink: bool) -> float | None:
        if self.faults is None:
            return 0.0
        return (self.faults.uplink if uplink else self.faults.downlink).decide(self._t())

    def _later(self, delay: float, fn: Any, *args: Any) -> None:
        if delay <= 0.0:
            fn(*args)
        elif self._loop is not None:
            self._loop.call_later(delay, fn, *args)

    # ------------------------------------------------------------------ client -> vehicle
    def _from_client(self, data: bytes, addr: tuple[str, int]) -> None:
        if (addr[0], int(addr[1])) != self.client_addr:
            self.stats.foreign += 1
            return
        d = self._decide(True)
        if d is None:
            self.stats.uplink_lost += 1
            return
        self._later(d, self._send_up, data)

    def _send_up(self, data: bytes) -> None:
        if self._vehicle is None or self.vehicle_addr is None:
            return
        if self.signer is not None:
            frames, _ = sg.split_frames(data)
            out = []
            for f in frames:
                signed = self.signer.sign(f.data)
                if signed is None:
                    self.stats.rejected_frames += 1
                else:
                    out.append(signed)
            if not out:
                return
            data = b"".join(out)
        self._vehicle.sendto(data, self.vehicle_addr)
        self.stats.uplink_datagrams += 1

    # ------------------------------------------------------------------ vehicle -> client
    def _from_vehicle(self, data: bytes, addr: tuple[str, int]) -> None:
        src = (addr[0], int(addr[1]))
        if self.vehicle_addr is not None and src != self.vehicle_addr:
            self.stats.foreign += 1
            return
        if self.verifier is not None:
            frames, _ = sg.split_frames(data)
            good = []
            for f in frames:
                if self.verifier.check(f):
                    stripped = sg.strip_signature(f.data)
                    if stripped is not None:
                        good.append(stripped)
                        continue
                self.stats.rejected_frames += 1
            if not good:
                return
            data = b"".join(good)
        elif self.vehicle_addr is None:
            self.stats.foreign += 1  # without a key there is no way to tell the vehicle from a stranger
            return
        if self.vehicle_addr is None:
            self.vehicle_addr = src  # the first sender of a correctly signed frame is the vehicle, once
        d = self._decide(False)
        if d is None:
            self.stats.downlink_lost += 1
            return
        self._later(d, self._send_down, data)

    def _send_down(self, data: bytes) -> None:
        if self._client is not None:
            self._client.sendto(data, self.client_addr)
            self.stats.downlink_datagrams += 1
