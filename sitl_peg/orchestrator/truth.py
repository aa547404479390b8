"""The simulators' truth stream: an asyncio UDP endpoint per vehicle parsing HIL_STATE_QUATERNION.

The vehicle process (``sitl-peg vehicle --truth-port P``) sends its exact simulated state at 50 Hz of sim
time to 127.0.0.1:P. It is the ground truth the recorder logs next to what MAVSDK telemetry reported, so
a replay shows both. The orchestrator's guidance never sees it (guidance sees only telemetry).

Field mapping (HIL_STATE_QUATERNION): time_usec = vehicle sim time; attitude_quaternion = (w, x, y, z)
body->NED; rollspeed/pitchspeed/yawspeed = FRD body rates rad/s; lat/lon degE7 and alt mm AMSL = home +
NED offset; vx/vy/vz = NED cm/s. When the vehicle also sends LOCAL_POSITION_NED on the truth link, its
exact NED metres replace the (1 cm quantised) lat/lon conversion.
"""

from __future__ import annotations

import asyncio
import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2

from sitl_peg.link.geo import GeoPoint, global_to_ned

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class TruthSample:
    """One truth state of a vehicle (NED, SI units)."""

    vehicle_time_s: float
    position_ned_m: FloatArray
    velocity_ned_mps: FloatArray
    attitude_q_wxyz: FloatArray
    body_rates_radps: FloatArray


class TruthParser:
    """Bytes in, TruthSamples out. Garbage is counted, never raised (the link is local but untrusted)."""

    def __init__(self, home: GeoPoint) -> None:
        self.home = home
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self._local: tuple[float, FloatArray] | None = None  # (time_s, position) from LOCAL_POSITION_NED
        self.samples = 0
        self.bad = 0

    def feed(self, data: bytes) -> list[TruthSample]:
        out: list[TruthSample] = []
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:
            self.bad += 1
            return out
        for msg in msgs:
            kind = msg.get_type()
            if kind == "LOCAL_POSITION_NED":
                self._local = (msg.time_boot_ms * 1e-3, np.array((msg.x, msg.y, msg.z), dtype=np.float64))
            elif kind == "HIL_STATE_QUATERNION":
                sample = self._from_hil(msg)
                if sample is None:
                    self.bad += 1
                else:
                    self.samples += 1
                    out.append(sample)
            elif kind == "BAD_DATA":
                self.bad += 1
        return out

    def _from_hil(self, msg: object) -> TruthSample | None:
        t_s = msg.time_usec * 1e-6  # type: ignore[attr-defined]
        q = np.array(msg.attitude_quaternion, dtype=np.float64)  # type: ignore[attr-defined]
        rates = np.array((msg.rollspeed, msg.pitchspeed, msg.yawspeed), dtype=np.float64)  # type: ignore[attr-defined]
        vel = np.array((msg.vx, msg.vy, msg.vz), dtype=np.float64) * 0.01  # type: ignore[attr-defined]
        if self._local is not None and abs(self._local[0] - t_s) < 0.0015:
            pos = self._local[1]
        else:
            pos = np.array(
                global_to_ned(self.home, msg.lat * 1e-7, msg.lon * 1e-7, msg.alt * 1e-3),  # type: ignore[attr-defined]
                dtype=np.float64,
            )
        if not (np.all(np.isfinite(q)) and np.all(np.isfinite(pos)) and np.all(np.isfinite(vel)) and math.isfinite(t_s)):
            return None
        return TruthSample(t_s, pos, vel, q, rates)


class _TruthProtocol(asyncio.DatagramProtocol):
    def __init__(self, parser: TruthParser, on_sample: Callable[[TruthSample], None]) -> None:
        self.parser = parser
        self.on_sample = on_sample

    def datagram_received(self, data: bytes, addr: tuple[str, int]) -> None:
        for sample in self.parser.feed(data):
            self.on_sample(sample)


class TruthReceiver:
    """Listens on 127.0.0.1:port for one vehicle's truth stream; keeps the newest sample."""

    def __init__(self, name: str, port: int, home: GeoPoint, on_sample: Callable[[str, TruthSample], None] | None = None):
        self.name = name
        self.port = port
        self.parser = TruthParser(home)
        self.latest: TruthSample | None = None
        self._on_sample = on_sample
        self._transport: asyncio.DatagramTransport | None = None

    def _handle(self, sample: TruthSample) -> None:
        self.latest = sample
        if self._on_sample is not None:
            self._on_sample(self.name, sample)

    async def start(self) -> None:
        loop = asyncio.get_running_loop()
        transport, _ = await loop.create_datagram_endpoint(
            lambda: _TruthProtocol(self.parser, self._handle), local_addr=("127.0.0.1", self.port)
        )
        self._transport = transport  # type: ignore[assignment]

    def close(self) -> None:
        if self._transport is not None:
            self._transport.close()
            self._transport = None
