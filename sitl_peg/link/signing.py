"""MAVLink 2 frames as bytes: splitting a datagram into frames, signing and verifying them (MAVLink 2 message
signing), and stripping a signature. Used by the vehicle's endpoint (``--signing-key``) and by the orchestrator's
signing relay in front of MAVSDK (which cannot sign).

Signing (MAVLink 2 spec): incompat flag 0x01 set, the checksum computed over the header with that flag, then a
13-byte block appended: link id (1 byte), timestamp (6 bytes, little-endian, units of 10 us since
2015-01-01 00:00 UTC) and the first 6 bytes of SHA-256(secret key + header + payload + checksum + link id +
timestamp). A verifier keeps the newest timestamp per stream (link id, system id, component id) and accepts a
frame only if its signature matches and its timestamp is newer than the stream's last one; a stream seen for
the first time must not be more than 60 s behind the verifier's own clock. Unlike pymavlink's check, the
stream's timestamp moves only after the signature matched, so a forged frame cannot block a stream.

Key file (``--signing-key FILE``): 64 hexadecimal characters are the 32-byte key itself; any other content is a
passphrase whose SHA-256 is the key (as MAVProxy's ``signing setup``). Empty files are refused.
"""

from __future__ import annotations

import hashlib
import struct
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import common as mavlink

from sitl_peg.link.fastpack import x25_crc

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
IFLAG_SIGNED = 0x01
SIGNATURE_LEN = 13
HEADER_V2 = 10
EPOCH_2015_UNIX_S = 1420070400
NEW_STREAM_WINDOW = 6000 * 1000  # 60 s in 10 us units
_CRC = struct.Struct("<H")


class SigningKeyError(ValueError):
    """A signing key file that cannot be used; the message names the file and the reason."""


def load_key(path: str | Path) -> bytes:
    """The 32-byte secret key of a key file (see the module docstring)."""
    p = Path(path)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise SigningKeyError(f"signing key {str(p)!r}: cannot read ({exc.strerror or exc})") from None
    text = raw.strip()
    if not text:
        raise SigningKeyError(f"signing key {str(p)!r}: the file is empty")
    try:
        hex_text = text.decode("ascii")
        if len(hex_text) == 64:
            return bytes.fromhex(hex_text)
    except (UnicodeDecodeError, ValueError):
        pass
    return hashlib.sha256(text).digest()


def now_timestamp() -> int:
    """The signing clock now: 10 us units since 2015-01-01 UTC."""
    return int((time.time() - EPOCH_2015_UNIX_S) * 1e5)


def _crc_extra(msgid: int) -> int | None:
    cls = mavlink.mavlink_map.get(msgid)
    return None if cls is None else int(cls.crc_extra)


@dataclass(frozen=True, slots=True)
class RawFrame:
    """One frame of a datagram: its bytes and what the header says."""

    data: bytes
    version: int  # 1 or 2
    signed: bool
    system_id: int
    component_id: int
    msgid: int


def split_frames(data: bytes) -> tuple[list[RawFrame], int]:
    """The complete frames of a datagram in order, and the number of bytes that belong to no frame (junk before a
    frame's magic, a frame cut off at the end). Checksums are not checked here."""
    frames: list[RawFrame] = []
    junk = 0
    i, n = 0, len(data)
    while i < n:
        b = data[i]
        if b == MAGIC_V2 and i + HEADER_V2 <= n:
            plen, incompat = data[i + 1], data[i + 2]
            total = HEADER_V2 + plen + 2 + (SIGNATURE_LEN if incompat & IFLAG_SIGNED else 0)
            if i + total > n:
                junk += n - i
                break
            msgid = data[i + 7] | (data[i + 8] << 8) | (data[i + 9] << 16)
            frames.append(RawFrame(bytes(data[i : i + total]), 2, bool(incompat & IFLAG_SIGNED), data[i + 5], data[i + 6], msgid))
            i += total
        elif b == MAGIC_V1 and i + 6 <= n:
            total = 6 + data[i + 1] + 2
            if i + total > n:
                junk += n - i
                break
            frames.append(RawFrame(bytes(data[i : i + total]), 1, False, data[i + 3], data[i + 4], data[i + 5]))
            i += total
        else:
            junk += 1
            i += 1
    return frames, junk


def _next_magic(data: bytes, i: int) -> int:
    a = data.find(b"\xfd", i)
    b = data.find(b"\xfe", i)
    if a < 0:
        return b
    return a if b < 0 else min(a, b)


def _walk(data: bytes, max_frames: int) -> tuple[int, int]:
    """(frames counted, up to ``max_frames``; the byte offset after the last one counted) by headers only."""
    count, i, n = 0, 0, len(data)
    end = 0
    while i < n and count < max_frames:
        b = data[i]
        if b == MAGIC_V2 and i + 3 <= n:
            i += HEADER_V2 + data[i + 1] + 2 + (SIGNATURE_LEN if data[i + 2] & IFLAG_SIGNED else 0)
        elif b == MAGIC_V1 and i + 2 <= n:
            i += 8 + data[i + 1]
        else:
            i = _next_magic(data, i + 1)
            if i < 0:
                break
            continue
        count += 1
        end = min(i, n)
    return count, end


def count_frames(data: bytes, limit: int) -> int:
    """How many frames a datagram holds, counting at most ``limit`` (cheap: headers only)."""
    return _walk(data, limit)[0]


def frames_prefix(data: bytes, max_frames: int) -> bytes:
    """The first ``max_frames`` frames of a datagram (the whole datagram when it has fewer)."""
    count, end = _walk(data, max_frames)
    return data[:end] if count >= max_frames else data


def _signature(key: bytes, signed_part: bytes) -> bytes:
    return hashlib.sha256(key + signed_part).digest()[:6]


def sign_frame(frame: bytes, key: bytes, link_id: int, timestamp: int) -> bytes | None:
    """A MAVLink 2 frame (signed or not) signed with ``key`` at ``timestamp``; None for a frame that cannot be
    signed (MAVLink 1, unknown message id, malformed)."""
    if len(frame) < HEADER_V2 + 2 or frame[0] != MAGIC_V2:
        return None
    plen = frame[1]
    body_end = HEADER_V2 + plen
    if len(frame) < body_end + 2:
        return None
    msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    extra = _crc_extra(msgid)
    if extra is None:
        return None
    head = bytearray(frame[:body_end])
    head[2] |= IFLAG_SIGNED
    crc = x25_crc(bytes(head[1:]) + bytes([extra]))
    part = bytes(head) + _CRC.pack(crc) + struct.pack("<BQ", link_id & 0xFF, timestamp)[:7]
    return part + _signature(key, part)


def strip_signature(frame: bytes) -> bytes | None:
    """The same frame without its signature block (checksum recomputed); None if it cannot be rebuilt."""
    if len(frame) < HEADER_V2 + 2 or frame[0] != MAGIC_V2 or not frame[2] & IFLAG_SIGNED:
        return frame if len(frame) >= HEADER_V2 + 2 and frame[0] == MAGIC_V2 else None
    plen = frame[1]
    body_end = HEADER_V2 + plen
    msgid = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    extra = _crc_extra(msgid)
    if extra is None or len(frame) != body_end + 2 + SIGNATURE_LEN:
        return None
    head = bytearray(frame[:body_end])
    head[2] &= ~IFLAG_SIGNED & 0xFF
    crc = x25_crc(bytes(head[1:]) + bytes([extra]))
    return bytes(head) + _CRC.pack(crc)


@dataclass
class Signer:
    """Signs outgoing frames with one key, link id and a strictly increasing timestamp (the wall clock or later)."""

    key: bytes
    link_id: int = 0
    timestamp: int = 0

    def next_timestamp(self) -> int:
        self.timestamp = max(self.timestamp + 1, now_timestamp())
        return self.timestamp

    def sign(self, frame: bytes) -> bytes | None:
        return sign_frame(frame, self.key, self.link_id, self.next_timestamp())


@dataclass
class Verifier:
    """Checks incoming signed frames (see the module docstring); counts what it rejects."""

    key: bytes
    streams: dict[tuple[int, int, int], int] = field(default_factory=dict)
    accepted: int = 0
    unsigned: int = 0
    bad_signature: int = 0
    replayed: int = 0

    def check(self, frame: RawFrame) -> bool:
        """True for a correctly signed, fresh frame; counts the reason otherwise."""
        data = frame.data
        if not frame.signed or frame.version != 2 or len(data) < HEADER_V2 + 2 + SIGNATURE_LEN:
            self.unsigned += 1
            return False
        part, sig = data[:-6], data[-6:]
        if _signature(self.key, part) != sig:
            self.bad_signature += 1
            return False
        link_id = data[-SIGNATURE_LEN]
        ts_bytes = data[-12:-6]
        timestamp = int.from_bytes(ts_bytes, "little")
        key = (link_id, frame.system_id, frame.component_id)
        last = self.streams.get(key)
        if last is not None:
            if timestamp <= last:
                self.replayed += 1
                return False
        elif timestamp + NEW_STREAM_WINDOW < now_timestamp():
            self.replayed += 1
            return False
        self.streams[key] = timestamp
        self.accepted += 1
        return True

    def filter(self, data: bytes) -> tuple[bytes, int]:
        """The correctly signed frames of a datagram joined (signatures kept), and how many frames were dropped."""
        frames, _junk = split_frames(data)
        good = [f.data for f in frames if self.check(f)]
        return b"".join(good), len(frames) - len(good)


def iter_signed(data: bytes, signer: Signer) -> Iterator[bytes]:
    """Every MAVLink 2 frame of ``data`` signed by ``signer`` (frames that cannot be signed are left out)."""
    frames, _ = split_frames(data)
    for f in frames:
        out = signer.sign(f.data)
        if out is not None:
            yield out
