"""MAVLink 2 frames from precompiled packers, for the messages a vehicle sends many times a second.

pymavlink builds a message object per send and frames it through several layers; for the fixed set of
streamed telemetry that dominates a vehicle's output, :class:`FramePacker` does the same encoding directly:
the payload with the dialect's precompiled ``struct.Struct`` (pymavlink's ``unpacker``, wire order), MAVLink 2
zero-byte truncation of the payload (trailing zero bytes dropped, at least one kept), the 10-byte header with
the link's sequence number and the sender's ids, and the X.25 (CRC-16/MCRF4XX) checksum over header, payload
and the message's ``crc_extra``. No signing, no MAVLink 1. The frames are byte-for-byte what pymavlink's
``MAVLink_*_message(...).pack(mav)`` gives for the same values and sequence number.

Values are given in the message's documented field order (pymavlink's ``fieldnames``, the constructor's
order), arrays as sequences, char arrays as bytes; trailing fields that pymavlink's constructor defaults
(MAVLink 2 extensions) may be left out.
"""

from __future__ import annotations

import inspect
import struct
from collections.abc import Callable, Sequence
from typing import Any

from pymavlink.dialects.v20 import common as mavlink

_mcrf4xx: Callable[[bytes, int], int] | None
try:
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except ImportError:  # pymavlink's own fallback (pure Python, slower)
    _mcrf4xx = None

MAGIC_V2 = 0xFD
_HEADER = struct.Struct("<BBBBBBBHB")  # magic, len, incompat, compat, seq, sysid, compid, msgid bits 0-15, 16-23
_CRC = struct.Struct("<H")


def x25_crc(data: bytes) -> int:
    """MAVLink's checksum (CRC-16/MCRF4XX, initial 0xFFFF) of ``data``."""
    if _mcrf4xx is not None:
        return int(_mcrf4xx(data, 0xFFFF))
    return int(mavlink.x25crc(data).crc)


class FramePacker:
    """Encodes one message type of pymavlink's MAVLink 2 ``common`` dialect into complete frames."""

    def __init__(self, message_class: type[Any]) -> None:
        self.message_class = message_class
        self.msgid = int(message_class.id)
        self.name = str(message_class.msgname)
        self._crc_extra = bytes([int(message_class.crc_extra)])
        self._struct: struct.Struct = message_class.unpacker
        names: list[str] = list(message_class.fieldnames)
        wire: list[str] = list(message_class.ordered_fieldnames)
        types = dict(zip(names, message_class.fieldtypes, strict=True))
        lengths = dict(zip(wire, message_class.array_lengths, strict=True))
        # for each field in wire order: its index in the documented order, and how many values it expands to
        self._order = tuple(names.index(n) for n in wire)
        self._expand = tuple(0 if types[n].startswith("char") else int(lengths[n]) for n in wire)
        self._has_arrays = any(self._expand)
        params = list(inspect.signature(message_class.__init__).parameters.values())[1:]
        self._defaults = tuple(p.default for p in params)
        self.field_count = len(names)
        self._required = sum(1 for p in params if p.default is inspect.Parameter.empty)

    def _complete(self, values: Sequence[Any]) -> Sequence[Any]:
        n = len(values)
        if n == self.field_count:
            return values
        if not self._required <= n < self.field_count:
            raise ValueError(f"{self.name}: {n} values for {self.field_count} fields ({self._required} required)")
        return (*values, *self._defaults[n:])

    def payload(self, values: Sequence[Any]) -> bytes:
        """The untruncated payload of the message with these field values (documented order)."""
        values = self._complete(values)
        if not self._has_arrays:
            return self._struct.pack(*[values[i] for i in self._order])
        flat: list[Any] = []
        for i, n in zip(self._order, self._expand, strict=True):
            if n:
                flat.extend(values[i][:n])
            else:
                flat.append(values[i])
        return self._struct.pack(*flat)

    def frame(self, seq: int, system_id: int, component_id: int, values: Sequence[Any]) -> bytes:
        """One complete MAVLink 2 frame (header, zero-truncated payload, checksum)."""
        body = self.payload(values)
        trimmed = body.rstrip(b"\x00")
        if not trimmed:
            trimmed = body[:1]
        msgid = self.msgid
        head = _HEADER.pack(MAGIC_V2, len(trimmed), 0, 0, seq & 0xFF, system_id, component_id, msgid & 0xFFFF, msgid >> 16)
        crc = x25_crc(head[1:] + trimmed + self._crc_extra)
        return head + trimmed + _CRC.pack(crc)

    def message(self, values: Sequence[Any]) -> Any:
        """The equivalent pymavlink message object (for code that wants one; slower)."""
        return self.message_class(*self._complete(values))


# The vehicle's streamed telemetry (and the truth stream): encoded with these packers on every send.
M = mavlink
HEARTBEAT = FramePacker(M.MAVLink_heartbeat_message)
SYS_STATUS = FramePacker(M.MAVLink_sys_status_message)
EXTENDED_SYS_STATE = FramePacker(M.MAVLink_extended_sys_state_message)
BATTERY_STATUS = FramePacker(M.MAVLink_battery_status_message)
HOME_POSITION = FramePacker(M.MAVLink_home_position_message)
FENCE_STATUS = FramePacker(M.MAVLink_fence_status_message)
LOCAL_POSITION_NED = FramePacker(M.MAVLink_local_position_ned_message)
ATTITUDE_QUATERNION = FramePacker(M.MAVLink_attitude_quaternion_message)
ATTITUDE = FramePacker(M.MAVLink_attitude_message)
GLOBAL_POSITION_INT = FramePacker(M.MAVLink_global_position_int_message)
ODOMETRY = FramePacker(M.MAVLink_odometry_message)
HIL_STATE_QUATERNION = FramePacker(M.MAVLink_hil_state_quaternion_message)
ACTUATOR_OUTPUT_STATUS = FramePacker(M.MAVLink_actuator_output_status_message)

STREAMED: tuple[FramePacker, ...] = (
    HEARTBEAT, SYS_STATUS, EXTENDED_SYS_STATE, BATTERY_STATUS, HOME_POSITION, FENCE_STATUS, LOCAL_POSITION_NED,
    ATTITUDE_QUATERNION, ATTITUDE, GLOBAL_POSITION_INT, ODOMETRY, HIL_STATE_QUATERNION, ACTUATOR_OUTPUT_STATUS,
)  # fmt: skip


class Frame:
    """A message queued for sending: a packer and its field values; the link's sequence number is given when
    the frame is encoded, at send time, so fast frames and pymavlink messages share one sequence per link."""

    __slots__ = ("packer", "values")

    def __init__(self, packer: FramePacker, values: Sequence[Any]) -> None:
        self.packer = packer
        self.values = values

    def get_type(self) -> str:
        return self.packer.name

    def get_msgId(self) -> int:  # pymavlink's name
        return self.packer.msgid

    def to_message(self) -> Any:
        return self.packer.message(self.values)
