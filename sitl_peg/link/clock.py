"""The lockstep clock channel between an orchestrator and the vehicle processes it started.

In lockstep the orchestrator owns simulated time and grants it to every vehicle, as PX4 SITL and its physics
simulator do for one vehicle (here for several): a vehicle never simulates past the newest grant, and says
when it got there, with its exact state at that instant. MAVLink keeps being served while sim time waits, so
MAVSDK stays connected and commands, parameters and missions are answered at any time.

Transport: UDP on loopback, one socket per side. The orchestrator binds its port first and starts the
vehicle with ``--lockstep-port P``; the vehicle binds any free local port, sends ``HELLO`` to 127.0.0.1:P
(repeated once per wall second until the first grant) and from then on takes grants only from that peer
address. Datagrams from any other address, of the wrong size or with a wrong magic/version are counted and
dropped.

Messages (little-endian, fixed size, version 1):

``GRANT``   orchestrator -> vehicle: ``seq`` (u32, increasing), ``until_us`` (u64): simulate up to this sim
            time; ``sysid`` 0 addresses any vehicle, another vehicle's sysid is dropped. Before stepping, the
            vehicle reads every datagram already waiting on its MAVLink sockets, so a setpoint sent before the
            grant acts from the grant's first step. ``until_us`` is a multiple of the physics step (4000 us);
            ``setpoint_key`` (u32): 0, or the key (:func:`sitl_peg.link.offboard_wire.setpoint_key`) of the offboard
            setpoint the orchestrator handed MAVSDK last: the vehicle steps once that setpoint is in (waiting at
            most ``SETPOINT_WAIT_WALL_S`` of wall time, counted), because MAVSDK sends from its own thread and a
            grant could overtake it. A vehicle never simulates past a grant, so one off the grid runs to the last
            whole step before it
            (counted as ``clock_invalid``) and REACHED says where it stopped. A grant at or before the
            vehicle's time only asks for a fresh ``REACHED`` (a lost reply is recovered by re-sending the same
            grant; time never runs backwards).
``REACHED`` vehicle -> orchestrator: ``seq`` of the grant answered (one REACHED per valid GRANT, re-answers
            included), ``t_us`` (the vehicle's sim time, equal to
            the grant's ``until_us`` once reached), the physics steps run so far, flags (armed, in air, landed),
            and the simulator truth at ``t_us``: position NED m, velocity NED m/s, attitude quaternion
            (w, x, y, z, body -> NED), body rates FRD rad/s, acceleration NED m/s^2. Sent after the MAVLink
            streams due at ``t_us`` have been sent.
``HELLO``   vehicle -> orchestrator: ``sysid`` and the vehicle's current ``t_us`` (0 at boot); ``seq`` is 0.

While sim time waits for a grant the vehicle keeps serving MAVLink at once and sends a HEARTBEAT on every link
once per wall second (MAVSDK drops a system after 3 s of wall time without one). The vehicle's "ready" line
on stdout names its clock port (``clock_local_port``).

Times are integers in microseconds of sim time since the vehicle's boot, so a grant of ``k`` physics steps is
exact (no float drift between vehicles).
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

MAGIC = b"SPCK"
VERSION = 2
#: the longest a vehicle waits (wall) for the setpoint a grant names before it steps anyway (counted)
SETPOINT_WAIT_WALL_S = 0.5


class ClockKind(enum.IntEnum):
    GRANT = 1
    REACHED = 2
    HELLO = 3


class ClockFlags(enum.IntFlag):
    ARMED = 1
    IN_AIR = 2
    LANDED = 4


class ClockDecodeError(ValueError):
    """A clock datagram that is not one of ours (size, magic, version, kind or a non-finite value)."""


# magic, version, kind, sysid, seq
_HEADER = struct.Struct("<4sBBHI")
_GRANT = struct.Struct("<4sBBHIQI")
_HELLO = struct.Struct("<4sBBHIQ")
# header, t_us, steps, flags, 16 doubles: position(3), velocity(3), quaternion(4), rates(3), acceleration(3)
_REACHED = struct.Struct("<4sBBHIQQI16d")


@dataclass(frozen=True)
class Grant:
    seq: int
    until_us: int
    sysid: int = 0
    setpoint_key: int = 0  # the setpoint to wait for before stepping (0: none)


@dataclass(frozen=True)
class Hello:
    sysid: int
    t_us: int


@dataclass(frozen=True)
class Reached:
    """A vehicle's answer to a grant: where it is in sim time and its exact state there (NED, SI units)."""

    seq: int
    sysid: int
    t_us: int
    steps: int
    flags: ClockFlags
    position_ned_m: tuple[float, float, float]
    velocity_ned_mps: tuple[float, float, float]
    attitude_q_wxyz: tuple[float, float, float, float]
    body_rates_frd_radps: tuple[float, float, float]
    acceleration_ned_mps2: tuple[float, float, float]

    @property
    def t_s(self) -> float:
        return self.t_us * 1e-6


def encode_grant(grant: Grant) -> bytes:
    if grant.until_us < 0 or grant.seq < 0:
        raise ValueError(f"grant: seq and until_us must be >= 0, got {grant}")
    return _GRANT.pack(
        MAGIC, VERSION, ClockKind.GRANT, grant.sysid & 0xFFFF, grant.seq & 0xFFFFFFFF, grant.until_us,
        grant.setpoint_key & 0xFFFFFFFF,
    )


def encode_hello(hello: Hello) -> bytes:
    return _HELLO.pack(MAGIC, VERSION, ClockKind.HELLO, hello.sysid & 0xFFFF, 0, max(0, hello.t_us))


def encode_reached(r: Reached) -> bytes:
    values = (*r.position_ned_m, *r.velocity_ned_mps, *r.attitude_q_wxyz, *r.body_rates_frd_radps, *r.acceleration_ned_mps2)
    return _REACHED.pack(
        MAGIC, VERSION, ClockKind.REACHED, r.sysid & 0xFFFF, r.seq & 0xFFFFFFFF, r.t_us, r.steps, int(r.flags), *values
    )


def decode(data: bytes) -> Grant | Hello | Reached:
    """One clock datagram -> its message. Raises :class:`ClockDecodeError` naming what is wrong."""
    if len(data) < _HEADER.size:
        raise ClockDecodeError(f"clock datagram of {len(data)} bytes is shorter than the {_HEADER.size}-byte header")
    magic, version, kind, sysid, seq = _HEADER.unpack_from(data)
    if magic != MAGIC:
        raise ClockDecodeError(f"clock datagram magic {magic!r} is not {MAGIC!r}")
    if version != VERSION:
        raise ClockDecodeError(f"clock protocol version {version} is not {VERSION}")
    if kind == ClockKind.GRANT:
        if len(data) != _GRANT.size:
            raise ClockDecodeError(f"GRANT of {len(data)} bytes, expected {_GRANT.size}")
        fields = _GRANT.unpack(data)
        return Grant(seq=seq, until_us=fields[5], sysid=sysid, setpoint_key=fields[6])
    if kind == ClockKind.HELLO:
        if len(data) != _HELLO.size:
            raise ClockDecodeError(f"HELLO of {len(data)} bytes, expected {_HELLO.size}")
        return Hello(sysid=sysid, t_us=_HELLO.unpack(data)[5])
    if kind == ClockKind.REACHED:
        if len(data) != _REACHED.size:
            raise ClockDecodeError(f"REACHED of {len(data)} bytes, expected {_REACHED.size}")
        f = _REACHED.unpack(data)
        v = f[8:]
        if not all(math.isfinite(x) for x in v):
            raise ClockDecodeError("REACHED carries a non-finite state")
        return Reached(
            seq=seq, sysid=sysid, t_us=f[5], steps=f[6], flags=ClockFlags(f[7] & 7),
            position_ned_m=(v[0], v[1], v[2]), velocity_ned_mps=(v[3], v[4], v[5]),
            attitude_q_wxyz=(v[6], v[7], v[8], v[9]), body_rates_frd_radps=(v[10], v[11], v[12]),
            acceleration_ned_mps2=(v[13], v[14], v[15]),
        )  # fmt: skip
    raise ClockDecodeError(f"clock message kind {kind} is unknown")


GRANT_SIZE = _GRANT.size
REACHED_SIZE = _REACHED.size
HELLO_SIZE = _HELLO.size
