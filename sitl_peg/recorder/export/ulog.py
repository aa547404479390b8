"""A ULog writer (PX4's log format, file format version 1), written from the published ULog specification.

Layout of what :class:`ULogWriter` produces, in order:

* Header: the 7-byte magic ``55 4c 6f 67 01 12 35``, version byte ``01``, ``uint64`` start timestamp [µs].
* Flag bits ``B`` (all zero: no appended data, nothing incompatible) as the first message.
* Definitions section: format ``F`` (``name:type field;type field;...``), info ``I`` (key ``type name``, value
  bytes), info-multiple ``M`` and parameter ``P`` (``int32_t`` or ``float``) messages.
* Data section, from the first add-logged ``A`` or logging ``L`` message on: ``A`` (multi id, msg id, name),
  data ``D`` (msg id, the fields packed in format order), logging ``L`` (level, ``uint64`` timestamp [µs], text);
  ``I``/``M``/``P`` may also appear here.

Every message is ``uint16 msg_size`` (payload bytes, header excluded), ``uint8 msg_type``, payload; all binary
values little-endian. Fields are packed in the order given, with no implicit padding (a reader unpacks them in
format order). Only the basic types are supported (no nested formats).
"""

from __future__ import annotations

import math
import re
import struct
from collections.abc import Sequence
from dataclasses import dataclass
from typing import BinaryIO

MAGIC = b"ULog\x01\x12\x35"
VERSION = 1
MAX_PAYLOAD_BYTES = 0xFFFF  # msg_size is a uint16

# ULog basic type -> struct code (little-endian, no alignment)
TYPE_CODES: dict[str, str] = {
    "int8_t": "b",
    "uint8_t": "B",
    "int16_t": "h",
    "uint16_t": "H",
    "int32_t": "i",
    "uint32_t": "I",
    "int64_t": "q",
    "uint64_t": "Q",
    "float": "f",
    "double": "d",
    "bool": "?",
    "char": "s",
}
INT_RANGES: dict[str, tuple[int, int]] = {
    "int8_t": (-(2**7), 2**7 - 1),
    "uint8_t": (0, 2**8 - 1),
    "int16_t": (-(2**15), 2**15 - 1),
    "uint16_t": (0, 2**16 - 1),
    "int32_t": (-(2**31), 2**31 - 1),
    "uint32_t": (0, 2**32 - 1),
    "int64_t": (-(2**63), 2**63 - 1),
    "uint64_t": (0, 2**64 - 1),
}

# Logging levels (Linux kernel numbering, stored as the ASCII digit).
EMERG, ALERT, CRIT, ERR, WARNING, NOTICE, INFO, DEBUG = (ord(c) for c in "01234567")

_NAME_RE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")


class ULogError(ValueError):
    """Something the ULog format cannot hold, or a call out of the format's order; the message says what."""


@dataclass(frozen=True)
class ULogField:
    """One field of a format: ``type`` is a basic ULog type, ``length`` > 0 makes it a fixed-size array
    (``char`` with a length is a fixed-size string)."""

    type: str
    name: str
    length: int = 0

    def __post_init__(self) -> None:
        if self.type not in TYPE_CODES:
            raise ULogError(f"field {self.name!r}: unknown ULog type {self.type!r} (one of {sorted(TYPE_CODES)})")
        if not _NAME_RE.match(self.name):
            raise ULogError(f"field name {self.name!r} must be letters, digits and '_'")
        if self.length < 0 or (self.type == "char" and self.length == 0):
            raise ULogError(f"field {self.name!r}: a char field needs a length > 0, arrays a length >= 0")

    @property
    def declaration(self) -> str:
        return f"{self.type}[{self.length}] {self.name}" if self.length else f"{self.type} {self.name}"

    @property
    def struct_code(self) -> str:
        code = TYPE_CODES[self.type]
        return f"{self.length}{code}" if self.length else code


def _payload(msg_type: bytes, payload: bytes) -> bytes:
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise ULogError(f"ULog {msg_type.decode()} message of {len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    return struct.pack("<HB", len(payload), msg_type[0]) + payload


def _key_value(type_name: str, name: str, value: bytes) -> bytes:
    key = f"{type_name} {name}".encode()
    if len(key) > 255:
        raise ULogError(f"ULog key {key.decode()!r} is longer than 255 bytes")
    return bytes([len(key)]) + key + value


def _encode_value(name: str, ulog_type: str, value: str | float) -> tuple[str, bytes]:
    """(type declaration, little-endian bytes) of one info/parameter value."""
    if ulog_type == "char":
        if not isinstance(value, str):
            raise ULogError(f"{name}: a char value must be a string, got {value!r}")
        raw = value.encode()
        return f"char[{len(raw)}]", raw
    if ulog_type not in TYPE_CODES:
        raise ULogError(f"{name}: unknown ULog type {ulog_type!r}")
    return ulog_type, _pack_scalar(name, ulog_type, value)


def _pack_scalar(name: str, ulog_type: str, value: object) -> bytes:
    code = TYPE_CODES[ulog_type]
    if ulog_type in INT_RANGES:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ULogError(f"{name}: {ulog_type} needs an integer, got {value!r}")
        lo, hi = INT_RANGES[ulog_type]
        if not lo <= value <= hi:
            raise ULogError(f"{name}: {value} is outside {ulog_type} [{lo}, {hi}]")
    elif ulog_type in ("float", "double"):
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ULogError(f"{name}: {ulog_type} needs a number, got {value!r}")
        if ulog_type == "float" and math.isfinite(value) and abs(value) > 3.4028234663852886e38:
            raise ULogError(f"{name}: {value} overflows a float")
    return struct.pack("<" + code, value)


class _Format:
    def __init__(self, name: str, fields: Sequence[ULogField]) -> None:
        self.name = name
        self.fields = tuple(fields)
        self.struct = struct.Struct("<" + "".join(f.struct_code for f in self.fields))
        first = self.fields[0]
        self.logable = (first.type, first.name, first.length) == ("uint64_t", "timestamp", 0)


class ULogWriter:
    """Streams one ULog file to ``out`` (a binary file object the caller owns). Methods raise
    :class:`ULogError` for what the format cannot hold and for calls out of order (a format after the
    definitions section ended, data for an unknown id, a timestamp going backwards on one msg id)."""

    def __init__(self, out: BinaryIO, start_timestamp_us: int) -> None:
        if not INT_RANGES["uint64_t"][0] <= start_timestamp_us <= INT_RANGES["uint64_t"][1]:
            raise ULogError(f"start_timestamp_us must be a uint64, got {start_timestamp_us}")
        self._out = out
        self._formats: dict[str, _Format] = {}
        self._subscriptions: dict[int, _Format] = {}
        self._last_timestamp: dict[int, int] = {}
        self._info_keys: set[str] = set()
        self._definitions = True
        self._next_msg_id = 0
        out.write(MAGIC + bytes([VERSION]) + struct.pack("<Q", start_timestamp_us))
        out.write(_payload(b"B", bytes(8) + bytes(8) + struct.pack("<3Q", 0, 0, 0)))

    # ---------------------------------------------------------------- definitions section
    def add_format(self, name: str, fields: Sequence[ULogField]) -> None:
        """``F``: the layout of message ``name``. A logged message needs ``uint64_t timestamp`` [µs] as its first
        field (the spec only asks for the field; PX4 puts it first and PlotJuggler reads it from there)."""
        if not self._definitions:
            raise ULogError(f"format {name!r}: formats belong to the definitions section, which has ended")
        if not _NAME_RE.match(name):
            raise ULogError(f"format name {name!r} must be letters, digits and '_'")
        if name in self._formats:
            raise ULogError(f"format {name!r} is already defined")
        if not fields:
            raise ULogError(f"format {name!r} needs at least one field")
        names = [f.name for f in fields]
        if len(set(names)) != len(names):
            raise ULogError(f"format {name!r} has duplicate field names")
        fmt = _Format(name, fields)
        self._formats[name] = fmt
        text = f"{name}:" + "".join(f"{f.declaration};" for f in fmt.fields)
        self._out.write(_payload(b"F", text.encode()))

    def info(self, name: str, value: str | float, ulog_type: str = "char") -> None:
        """``I``: one key/value (each key at most once per file). ``ulog_type`` ``char`` stores a string."""
        if name in self._info_keys:
            raise ULogError(f"info {name!r} is already written (a key occurs at most once)")
        decl, raw = _encode_value(name, ulog_type, value)
        self._out.write(_payload(b"I", _key_value(decl, name, raw)))
        self._info_keys.add(name)

    def info_multiple(self, name: str, text: str) -> None:
        """``M``: a string under a key that may repeat, split into as many continued messages as it needs."""
        raw = text.encode()
        room = MAX_PAYLOAD_BYTES - 2 - len(f"char[{MAX_PAYLOAD_BYTES}] {name}".encode())
        pieces = [raw[i : i + room] for i in range(0, len(raw), room)] or [b""]
        for i, piece in enumerate(pieces):
            body = bytes([1 if i else 0]) + _key_value(f"char[{len(piece)}]", name, piece)
            self._out.write(_payload(b"M", body))

    def parameter(self, name: str, value: float) -> None:
        """``P``: a parameter; an ``int`` is stored as ``int32_t``, a ``float`` as ``float`` (the two types allowed)."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ULogError(f"parameter {name}: value must be an int or a float, got {value!r}")
        decl, raw = _encode_value(name, "int32_t" if isinstance(value, int) else "float", value)
        self._out.write(_payload(b"P", _key_value(decl, name, raw)))

    # ---------------------------------------------------------------- data section
    def add_logged(self, name: str, multi_id: int = 0) -> int:
        """``A``: subscribe format ``name`` (instance ``multi_id``); returns the msg id for :meth:`data`."""
        fmt = self._formats.get(name)
        if fmt is None:
            raise ULogError(f"add_logged {name!r}: no such format")
        if not fmt.logable:
            raise ULogError(f"format {name!r} is logged but does not start with a 'uint64_t timestamp' field")
        if not 0 <= multi_id <= 255:
            raise ULogError(f"multi_id must be 0..255, got {multi_id}")
        if self._next_msg_id > INT_RANGES["uint16_t"][1]:
            raise ULogError("more than 65536 subscriptions")
        msg_id = self._next_msg_id
        self._next_msg_id += 1
        self._definitions = False
        self._out.write(_payload(b"A", struct.pack("<BH", multi_id, msg_id) + name.encode()))
        self._subscriptions[msg_id] = fmt
        return msg_id

    def data(self, msg_id: int, values: Sequence[object]) -> None:
        """``D``: one sample, ``values`` in format order (arrays as sequences, ``char[n]`` as ``str``).
        Timestamps of one msg id must not decrease."""
        fmt = self._subscriptions.get(msg_id)
        if fmt is None:
            raise ULogError(f"data for msg id {msg_id}, which add_logged never returned")
        if len(values) != len(fmt.fields):
            raise ULogError(f"{fmt.name}: {len(values)} values for {len(fmt.fields)} fields")
        flat: list[object] = []
        for f, v in zip(fmt.fields, values, strict=True):
            if f.type == "char":
                raw = v.encode() if isinstance(v, str) else v
                if not isinstance(raw, bytes) or len(raw) > f.length:
                    raise ULogError(f"{fmt.name}.{f.name}: needs a string of at most {f.length} bytes, got {v!r}")
                flat.append(raw)
            elif f.length:
                items = list(v)  # type: ignore[call-overload]
                if len(items) != f.length:
                    raise ULogError(f"{fmt.name}.{f.name}: needs {f.length} values, got {len(items)}")
                flat.extend(items)
            else:
                flat.append(v)
        ts = values[0]
        last = self._last_timestamp.get(msg_id)
        if last is not None and ts < last:  # type: ignore[operator]
            raise ULogError(f"{fmt.name}: timestamp {ts} us is before the previous sample's {last} us")
        try:
            packed = fmt.struct.pack(*flat)
        except (struct.error, OverflowError) as e:
            raise ULogError(f"{fmt.name}: {e}") from None
        self._out.write(_payload(b"D", struct.pack("<H", msg_id) + packed))
        self._last_timestamp[msg_id] = ts  # type: ignore[assignment]

    def logging(self, level: int, timestamp_us: int, text: str) -> None:
        """``L``: a text message at ``level`` (:data:`EMERG` .. :data:`DEBUG`, the ASCII digits '0'..'7')."""
        if level not in range(EMERG, DEBUG + 1):
            raise ULogError(f"log level must be one of the ASCII digits '0'..'7', got {level!r}")
        body = struct.pack("<BQ", level, _check_u64("timestamp_us", timestamp_us)) + text.encode()
        self._definitions = False
        self._out.write(_payload(b"L", body))


def _check_u64(name: str, value: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= INT_RANGES["uint64_t"][1]:
        raise ULogError(f"{name} must be a uint64, got {value!r}")
    return value
