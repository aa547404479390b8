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
import struct
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink2
from pymavlink.generator.mavcrc import x25crc

from sitl_peg.link.geo import GeoPoint, global_to_ned

FloatArray = NDArray[np.float64]

_STX_V2 = 0xFD
# msgid -> (CRC_EXTRA, payload layout) of the two messages used; everything else on the link is skipped
_LOCAL_POSITION_NED = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_HIL_STATE_QUATERNION = mavlink2.MAVLINK_MSG_ID_HIL_STATE_QUATERNION
_FAST: dict[int, tuple[int, struct.Struct]] = {
    cls.id: (cls.crc_extra, struct.Struct(cls.unpacker.format))
    for cls in (mavlink2.MAVLink_local_position_ned_message, mavlink2.MAVLink_hil_state_quaternion_message)
}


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
        """Samples in ``data`` (one UDP datagram). A datagram of whole, CRC-checked MAVLink 2 frames, which is
        what the vehicle sends, is decoded with ``struct`` directly (pymavlink's byte-wise parser cost ~5 % of a
        core per vehicle at speed factor 3); anything else goes through pymavlink's robust parser."""
        out: list[TruthSample] = []
        if self._mav.buf_len() == 0 and self._feed_frames(data, out):
            return out
        out.clear()
        try:
            msgs = self._mav.parse_buffer(data) or []
        except Exception:  # noqa: BLE001 - pymavlink raises on some garbage even in robust mode: counted
            self.bad += 1
            return out
        for msg in msgs:
            kind = msg.get_type()
            if kind == "LOCAL_POSITION_NED":
                self._local = (msg.time_boot_ms * 1e-3, np.array((msg.x, msg.y, msg.z), dtype=np.float64))
            elif kind == "HIL_STATE_QUATERNION":
                self._add(out, msg.time_usec, msg.attitude_quaternion, (msg.rollspeed, msg.pitchspeed, msg.yawspeed),
                          (msg.lat, msg.lon, msg.alt), (msg.vx, msg.vy, msg.vz))  # fmt: skip
            elif kind == "BAD_DATA":
                self.bad += 1
        return out

    def _feed_frames(self, data: bytes, out: list[TruthSample]) -> bool:
        """Fast path; False (nothing consumed) unless ``data`` is exactly a sequence of MAVLink 2 frames whose
        used messages pass their CRC."""
        frames: list[tuple[int, bytes]] = []
        i, n = 0, len(data)
        while i < n:
            if data[i] != _STX_V2 or n - i < 12:
                return False
            plen = data[i + 1]
            end = i + 12 + plen + (13 if data[i + 2] & 1 else 0)  # incompat flag 1: 13-byte signature
            if end > n:
                return False
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            spec = _FAST.get(msgid)
            if spec is not None:
                crc = x25crc(data[i + 1 : i + 10 + plen])
                crc.accumulate(bytes((spec[0],)))
                if crc.crc != data[i + 10 + plen] | (data[i + 11 + plen] << 8):
                    return False
                payload = data[i + 10 : i + 10 + plen]
                size = spec[1].size
                frames.append((msgid, payload[:size] if plen >= size else payload + bytes(size - plen)))
            i = end
        for msgid, payload in frames:
            f = _FAST[msgid][1].unpack(payload)
            if msgid == _LOCAL_POSITION_NED:
                self._local = (f[0] * 1e-3, np.array(f[1:4], dtype=np.float64))
            else:
                self._add(out, f[0], f[1:5], f[5:8], f[8:11], f[11:14])
        return True

    def _add(
        self,
        out: list[TruthSample],
        time_usec: int,
        q_wxyz: tuple[float, ...],
        rates_radps: tuple[float, ...],
        lat_lon_e7_alt_mm: tuple[int, ...],
        vel_ned_cmps: tuple[int, ...],
    ) -> None:
        t_s = time_usec * 1e-6
        local = self._local
        if local is not None and abs(local[0] - t_s) < 0.0015:
            pos = local[1]
        else:
            lat, lon, alt = lat_lon_e7_alt_mm
            pos = np.array(global_to_ned(self.home, lat * 1e-7, lon * 1e-7, alt * 1e-3), dtype=np.float64)
        # velocities are integers (cm/s) and always finite; checked on plain floats (cheaper than numpy)
        if not (all(map(math.isfinite, q_wxyz)) and all(map(math.isfinite, pos.tolist())) and math.isfinite(t_s)):
            self.bad += 1
            return
        q = np.array(q_wxyz, dtype=np.float64)
        rates = np.array(rates_radps, dtype=np.float64)
        vel = np.array(vel_ned_cmps, dtype=np.float64) * 0.01
        self.samples += 1
        out.append(TruthSample(t_s, pos, vel, q, rates))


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
