"""The vehicle's MAVLink services besides telemetry, commands, parameters and missions: the flight log
(``log_files``: LOG_REQUEST_LIST / LOG_REQUEST_DATA / LOG_ERASE), MAVLink FTP, the MAVLink shell
(SERIAL_CONTROL) and sensor calibration. Each one answers at once: what is not implemented is refused with
the service's own negative answer, never with silence.

* Flight log: the vehicle records its flight at :data:`LOG_RATE_HZ` of sim time (local and global position,
  attitude, vehicle status, battery, status texts, the parameters) and serves it as one ULog file (PX4's log
  format, readable by pyulog, Flight Review, PlotJuggler) with the PX4 topic names ``vehicle_local_position``,
  ``vehicle_global_position``, ``vehicle_attitude``, ``vehicle_status``, ``battery_status``. Log 0 is the
  flight since boot (or since the last LOG_ERASE); it is at most :data:`LOG_MAX_SAMPLES` samples long (the
  oldest are dropped).
* FTP: every request is answered with NAK ``UnknownCommand`` (MAVSDK reports ``UNSUPPORTED``): the vehicle has
  no file system to serve.
* Shell: a small NSH lookalike on SERIAL_CONTROL device SHELL: ``help``, ``ver all``, ``param show [PATTERN]``,
  ``param set NAME VALUE``, ``commander arm|disarm|takeoff|land|rtl``; anything else answers
  ``command not found``.
* Calibration (MAV_CMD_PREFLIGHT_CALIBRATION): gyroscope, level horizon and barometer calibrations complete in
  :data:`CALIBRATION_DURATION_S` of sim time with PX4's ``[cal]`` status texts (the simulated sensors need
  no correction); accelerometer, magnetometer, RC, airspeed and ESC calibrations need a pilot moving the
  vehicle or hardware and fail at once with a ``[cal] calibration failed:`` text saying so.
"""

from __future__ import annotations

import fnmatch
import importlib.util
import io
import math
import struct
import sys
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType
from typing import Any

from pymavlink.dialects.v20 import common as M

from sitl_peg.autopilot.commander import Commander, CommandResult, FlightMode, Outcome, Severity
from sitl_peg.autopilot.params import ParamTable, ParamType
from sitl_peg.link.geo import GeoPoint, ned_to_global

Send = Callable[[Any], None]
StatusText = Callable[[int, str], None]
Kinematics = tuple[Sequence[float], Sequence[float], Sequence[float], Sequence[float]]

LOG_RATE_HZ = 10.0
LOG_MAX_SAMPLES = 36000  # one hour at LOG_RATE_HZ
LOG_DATA_LEN = 90  # LOG_DATA.data
LOG_FRAMES_PER_DATAGRAM = 40
CALIBRATION_DURATION_S = 1.0

# PX4 vehicle_status.nav_state of each mode
NAV_STATE = {
    FlightMode.MANUAL: 0, FlightMode.ALTCTL: 1, FlightMode.POSCTL: 2, FlightMode.MISSION: 3, FlightMode.HOLD: 4,
    FlightMode.RETURN_TO_LAUNCH: 5, FlightMode.ACRO: 10, FlightMode.OFFBOARD: 14, FlightMode.STABILIZED: 15,
    FlightMode.TAKEOFF: 17, FlightMode.LAND: 18, FlightMode.ORBIT: 21,
}  # fmt: skip

_ulog_module: ModuleType | None = None


def _ulog() -> ModuleType:
    """The ULog writer module, loaded from its file: importing it through its package would pull in the MCAP
    recorder and pandas (seconds of start-up the vehicle loop cannot spend)."""
    global _ulog_module
    if _ulog_module is None:
        path = Path(__file__).resolve().parents[1] / "recorder" / "export" / "ulog.py"
        spec = importlib.util.spec_from_file_location("sitl_peg_vehicle_ulog", path)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod  # dataclasses resolve their module through sys.modules
        spec.loader.exec_module(mod)
        _ulog_module = mod
    return _ulog_module


# ------------------------------------------------------------------------------------------------- flight log
@dataclass
class _Sample:
    t_us: int
    position: tuple[float, float, float]
    velocity: tuple[float, float, float]
    q: tuple[float, float, float, float]
    armed: bool
    nav_state: int
    battery_v: float
    battery_remaining: float


class FlightLog:
    """Records the flight and serves it through the MAVLink log protocol; see the module docstring."""

    def __init__(self, params: ParamTable, home: GeoPoint, boot_unix_time_us: int) -> None:
        self.params = params
        self.home = home
        self.boot_unix_time_us = boot_unix_time_us
        self.samples: deque[_Sample] = deque(maxlen=LOG_MAX_SAMPLES)
        self._next_us = 0
        self._texts: list[tuple[int, int, str]] = []  # (t_us, MAV_SEVERITY, text)
        self._snapshot: bytes | None = None

    def due(self, t_us: int) -> bool:
        return t_us >= self._next_us

    def sample(self, t_us: int, kin: Kinematics, commander: Commander) -> None:
        if t_us < self._next_us:
            return
        self._next_us = t_us + int(1e6 / LOG_RATE_HZ)
        p, v, q, _ = kin
        bat = commander.battery
        self.samples.append(_Sample(
            t_us, (float(p[0]), float(p[1]), float(p[2])), (float(v[0]), float(v[1]), float(v[2])),
            (float(q[0]), float(q[1]), float(q[2]), float(q[3])), commander.armed, NAV_STATE.get(commander.mode, 4),
            bat.voltage_v, bat.remaining,
        ))  # fmt: skip

    def text(self, t_us: int, severity: int, text: str) -> None:
        self._texts.append((t_us, severity, text))
        if len(self._texts) > 4096:
            del self._texts[0]

    def erase(self) -> None:
        self.samples.clear()
        self._texts.clear()
        self._snapshot = None

    def ulog_bytes(self) -> bytes:
        """The flight so far as a ULog file."""
        u = _ulog()
        F = u.ULogField
        out = io.BytesIO()
        start = self.samples[0].t_us if self.samples else 0
        w = u.ULogWriter(out, start)
        w.add_format("vehicle_local_position", [F("uint64_t", "timestamp"), *(F("float", n) for n in ("x", "y", "z", "vx", "vy", "vz", "heading"))])
        w.add_format("vehicle_global_position", [F("uint64_t", "timestamp"), F("double", "lat"), F("double", "lon"), F("float", "alt")])
        w.add_format("vehicle_attitude", [F("uint64_t", "timestamp"), F("float", "q", 4)])
        w.add_format("vehicle_status", [F("uint64_t", "timestamp"), F("uint8_t", "arming_state"), F("uint8_t", "nav_state")])
        w.add_format("battery_status", [F("uint64_t", "timestamp"), F("float", "voltage_v"), F("float", "remaining")])
        w.info("sys_name", "sitl-peg")
        w.info("ver_sw", "sitl-peg simulated PX4-like vehicle")
        w.info("sys_mcu", "PX4_SITL")
        w.info("time_ref_utc", 0, "int32_t")
        for name in self.params.names():
            value = self.params.get(name)
            w.parameter(name, int(value) if self.params.spec(name).type is ParamType.INT32 else float(value))
        ids = {n: w.add_logged(n) for n in ("vehicle_local_position", "vehicle_global_position", "vehicle_attitude", "vehicle_status", "battery_status")}
        texts = iter(sorted(self._texts))
        pending = next(texts, None)
        for s in self.samples:
            while pending is not None and pending[0] <= s.t_us:
                w.logging(ord("0") + min(7, pending[1]), pending[0], pending[2])
                pending = next(texts, None)
            q = s.q
            heading = math.atan2(2.0 * (q[0] * q[3] + q[1] * q[2]), 1.0 - 2.0 * (q[2] * q[2] + q[3] * q[3]))
            w.data(ids["vehicle_local_position"], [s.t_us, *s.position, *s.velocity, heading])
            lat, lon, alt = ned_to_global(self.home, *s.position)
            w.data(ids["vehicle_global_position"], [s.t_us, lat, lon, alt])
            w.data(ids["vehicle_attitude"], [s.t_us, list(q)])
            w.data(ids["vehicle_status"], [s.t_us, 2 if s.armed else 1, s.nav_state])
            w.data(ids["battery_status"], [s.t_us, s.battery_v, s.battery_remaining])
        while pending is not None:
            w.logging(ord("0") + min(7, pending[1]), pending[0], pending[2])
            pending = next(texts, None)
        return out.getvalue()

    def handle(self, msg: Any, kind: str, send: Send, flush: Callable[[], None]) -> bool:
        if kind == "LOG_REQUEST_LIST":
            self._snapshot = self.ulog_bytes()
            utc_s = self.boot_unix_time_us // 1_000_000
            send(M.MAVLink_log_entry_message(0, 1, 0, utc_s, len(self._snapshot)))
        elif kind == "LOG_REQUEST_DATA":
            self._send_data(int(msg.id), int(msg.ofs), int(msg.count), send, flush)
        elif kind == "LOG_ERASE":
            self.erase()
        elif kind == "LOG_REQUEST_END":
            pass
        else:
            return False
        return True

    def _send_data(self, log_id: int, ofs: int, count: int, send: Send, flush: Callable[[], None]) -> None:
        if log_id != 0:
            return
        data = self._snapshot if self._snapshot is not None else self.ulog_bytes()
        self._snapshot = data
        end = min(len(data), ofs + count)
        if ofs >= len(data):
            send(M.MAVLink_log_data_message(log_id, ofs, 0, [0] * LOG_DATA_LEN))  # end of the log
            return
        n = 0
        for start in range(ofs, end, LOG_DATA_LEN):
            chunk = data[start : min(end, start + LOG_DATA_LEN)]
            send(M.MAVLink_log_data_message(log_id, start, len(chunk), list(chunk) + [0] * (LOG_DATA_LEN - len(chunk))))
            n += 1
            if n % LOG_FRAMES_PER_DATAGRAM == 0:
                flush()


# ------------------------------------------------------------------------------------------------- FTP
FTP_RSP_NAK = 129
FTP_ERR_UNKNOWN_COMMAND = 7
_FTP_HEADER = struct.Struct("<HBBBBBBI")  # seq, session, opcode, size, req_opcode, burst_complete, padding, offset


def ftp_refusal(msg: Any) -> Any | None:
    """NAK ``UnknownCommand`` for a FILE_TRANSFER_PROTOCOL request (None for malformed payloads)."""
    payload = bytes(msg.payload)
    if len(payload) < _FTP_HEADER.size:
        return None
    seq, session, opcode, _size, _req, _burst, _pad, offset = _FTP_HEADER.unpack_from(payload)
    if opcode >= 128:  # a response, not a request
        return None
    header = _FTP_HEADER.pack((seq + 1) & 0xFFFF, session, FTP_RSP_NAK, 1, opcode, 0, 0, offset)
    body = header + bytes([FTP_ERR_UNKNOWN_COMMAND])
    return M.MAVLink_file_transfer_protocol_message(0, msg.get_srcSystem(), msg.get_srcComponent(), list(body.ljust(251, b"\0")))


# ------------------------------------------------------------------------------------------------- shell
SERIAL_CONTROL_DEV_SHELL = 10
SERIAL_CONTROL_FLAG_REPLY = 1
SHELL_CHUNK = 70
PROMPT = "nsh> "


class Shell:
    """The NSH lookalike of the module docstring; ``handle`` answers SERIAL_CONTROL input on device SHELL."""

    def __init__(self, commander: Commander, params: ParamTable, version: str) -> None:
        self.commander = commander
        self.params = params
        self.version = version
        self._line = ""
        self.now_s = 0.0

    def handle(self, msg: Any, send: Send) -> bool:
        if int(msg.device) != SERIAL_CONTROL_DEV_SHELL:
            return False
        count = max(0, min(int(msg.count), len(msg.data)))
        text = bytes(msg.data[:count]).decode("ascii", "replace")
        out: list[str] = []
        for ch in text:
            if ch in "\r\n":
                if self._line.strip():
                    out.append(self.run(self._line.strip()))
                out.append(PROMPT)
                self._line = ""
            else:
                self._line += ch
        if not text and int(msg.flags) & 2:  # SERIAL_CONTROL_FLAG_RESPOND with no data: a poll
            return True
        reply = "".join(out)
        for i in range(0, len(reply), SHELL_CHUNK):
            chunk = reply[i : i + SHELL_CHUNK].encode("ascii", "replace")
            send(M.MAVLink_serial_control_message(SERIAL_CONTROL_DEV_SHELL, SERIAL_CONTROL_FLAG_REPLY, 0, 0, len(chunk), list(chunk.ljust(SHELL_CHUNK, b"\0"))))
        return True

    def run(self, line: str) -> str:
        words = line.split()
        cmd, args = words[0], words[1:]
        if cmd == "help":
            return "Builtin commands:\n  commander\n  help\n  param\n  ver\n"
        if cmd == "ver":
            return f"HW arch: PX4_SITL\nFW version: {self.version}\nOS: sitl-peg (simulated vehicle)\n"
        if cmd == "param":
            return self._param(args)
        if cmd == "commander":
            return self._commander(args)
        return f"nsh: {cmd}: command not found\n"

    def _param(self, args: list[str]) -> str:
        t = self.params
        if args and args[0] == "show":
            pattern = args[1] if len(args) > 1 else "*"
            lines = [f"    {n} [{t.index_of(n)}]: {t.get(n)}" for n in t.names() if fnmatch.fnmatchcase(n, pattern.upper())]
            return "\n".join(lines) + f"\n {len(lines)}/{t.count} parameters used.\n"
        if len(args) == 3 and args[0] == "set":
            name = args[1].upper()
            if name not in t:
                return f"ERROR: Parameter {name} not found.\n"
            try:
                value: float = int(args[2]) if t.spec(name).type is ParamType.INT32 else float(args[2])
                t.set(name, value)
            except ValueError as exc:
                return f"ERROR: {exc}\n"
            return f"  {name}: new: {t.get(name)}\n"
        return "usage: param show [PATTERN] | param set NAME VALUE\n"

    def _commander(self, args: list[str]) -> str:
        c, t = self.commander, self.now_s
        actions: dict[str, Callable[[], Outcome]] = {
            "arm": lambda: c.arm(t),
            "disarm": lambda: c.disarm(t),
            "takeoff": lambda: c.takeoff(t, None),
            "land": lambda: c.land(t),
            "rtl": lambda: c.return_to_launch(t),
        }
        if not args or args[0] not in actions:
            return "usage: commander arm|disarm|takeoff|land|rtl\n"
        out = actions[args[0]]()
        return "" if out.ok else f"{out.reason or out.result.name}\n"


# ------------------------------------------------------------------------------------------------- calibration
class Calibration:
    """MAV_CMD_PREFLIGHT_CALIBRATION; see the module docstring. ``poll`` emits the timed status texts."""

    def __init__(self, statustext: StatusText) -> None:
        self._statustext = statustext
        self._queue: deque[tuple[float, str]] = deque()

    def command(self, p: Sequence[float], t_s: float, armed: bool) -> Outcome:
        def flag(i: int) -> int:
            v = p[i]
            return int(v) if math.isfinite(v) else 0

        gyro, mag, baro, rc, accel, airspeed, esc = (flag(i) for i in range(7))
        if not any((gyro, mag, baro, rc, accel, airspeed, esc)):
            if self._queue:
                self._queue.clear()
                self._statustext(Severity.INFO, "[cal] calibration cancelled")
            return Outcome(CommandResult.ACCEPTED)
        if armed:
            return Outcome(CommandResult.TEMPORARILY_REJECTED, "calibration denied: vehicle armed")
        if self._queue:
            return Outcome(CommandResult.TEMPORARILY_REJECTED, "calibration already running")
        if mag or rc or airspeed or esc or accel in {1, 4}:
            what = "magnetometer" if mag else "RC" if rc else "airspeed" if airspeed else "ESC" if esc else "accelerometer"
            self._statustext(Severity.CRITICAL, f"[cal] calibration failed: {what} needs the vehicle moved by hand")
            return Outcome(CommandResult.ACCEPTED)
        name = "gyro" if gyro else "level" if accel == 2 else "baro"
        d = CALIBRATION_DURATION_S
        for frac, text in ((0.0, f"[cal] calibration started: 2 {name}"), (0.5, "[cal] progress <50>"),
                           (1.0, "[cal] progress <100>"), (1.0, f"[cal] calibration done: {name}")):  # fmt: skip
            self._queue.append((t_s + frac * d, text))
        self.poll(t_s)
        return Outcome(CommandResult.ACCEPTED)

    def poll(self, t_s: float) -> None:
        while self._queue and self._queue[0][0] <= t_s + 1e-9:
            self._statustext(Severity.INFO, self._queue.popleft()[1])
