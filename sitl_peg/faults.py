"""Fault injection: what can go wrong on purpose, declared once, for the mission file (``[[faults]]``), the
``sitl-peg vehicle --fault`` option and the orchestrator.

Each fault names a vehicle, a kind, when it starts (``at_s``, sim seconds since the run started, which is the
vehicle's boot in lockstep) and how long it lasts (``duration_s``; absent: to the end of the run), plus the
parameters of its kind::

    [[faults]]
    vehicle = "evader"
    kind = "link_loss"          # see KINDS
    at_s = 20.0
    duration_s = 5.0
    loss = 0.3                  # kind parameters
    direction = "both"          # uplink (to the vehicle), downlink (from it) or both

Kinds and where they act:

=================== ============================================================ =======================
kind                parameters                                                   applied by
=================== ============================================================ =======================
link_loss           loss (0..1), burst_rate (chance a burst starts per datagram), vehicle (SITL only)
                    burst_length (mean datagrams per burst), direction
link_latency        latency_s, jitter_s (uniform 0..jitter added), direction      vehicle (SITL only)
link_outage         direction (nothing passes for the duration)                  vehicle (SITL only)
process_kill        (none; at_s only)                                            orchestrator
motor_failure       motor (1..4, PX4 order; 0 = all)                             MAV_CMD_INJECT_FAILURE
motor_degradation   motor, efficiency (thrust fraction left, 0..1)               vehicle
gnss_noise          sigma_m (position), velocity_sigma_mps                       vehicle telemetry
gnss_dropout        (none)                                                       vehicle telemetry
wind                wind_ned_mps (mean), gust_mps (std of the gusts),            vehicle physics
                    gust_time_s (gust correlation time)
guidance_stall      (none)                                                       orchestrator
=================== ============================================================ =======================

Every random draw comes from a generator seeded by the run's seed, the vehicle and the fault's position in the
list, so a lockstep run repeats exactly. The in-process fleet (``--fleet direct``) applies the physics,
telemetry, motor, kill and stall faults the same way; link faults need a link and are SITL-only (a direct run
logs that it skipped them).
"""

from __future__ import annotations

import enum
import hashlib
import math
import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from sitl_peg import settings as S
from sitl_peg.settings import Settings, SettingsError, setting


class FaultKind(str, enum.Enum):
    LINK_LOSS = "link_loss"
    LINK_LATENCY = "link_latency"
    LINK_OUTAGE = "link_outage"
    PROCESS_KILL = "process_kill"
    MOTOR_FAILURE = "motor_failure"
    MOTOR_DEGRADATION = "motor_degradation"
    GNSS_NOISE = "gnss_noise"
    GNSS_DROPOUT = "gnss_dropout"
    WIND = "wind"
    GUIDANCE_STALL = "guidance_stall"


COMMON_KEYS = ("vehicle", "kind", "at_s", "duration_s")
#: the parameters each kind takes (anything else in its table is refused)
KIND_KEYS: dict[FaultKind, tuple[str, ...]] = {
    FaultKind.LINK_LOSS: ("loss", "burst_rate", "burst_length", "direction"),
    FaultKind.LINK_LATENCY: ("latency_s", "jitter_s", "direction"),
    FaultKind.LINK_OUTAGE: ("direction",),
    FaultKind.PROCESS_KILL: (),
    FaultKind.MOTOR_FAILURE: ("motor",),
    FaultKind.MOTOR_DEGRADATION: ("motor", "efficiency"),
    FaultKind.GNSS_NOISE: ("sigma_m", "velocity_sigma_mps"),
    FaultKind.GNSS_DROPOUT: (),
    FaultKind.WIND: ("wind_ned_mps", "gust_mps", "gust_time_s"),
    FaultKind.GUIDANCE_STALL: (),
}
LINK_KINDS = frozenset({FaultKind.LINK_LOSS, FaultKind.LINK_LATENCY, FaultKind.LINK_OUTAGE})
#: faults the vehicle process applies itself (passed at launch with --fault)
VEHICLE_KINDS = frozenset(LINK_KINDS | {FaultKind.MOTOR_DEGRADATION, FaultKind.GNSS_NOISE, FaultKind.GNSS_DROPOUT, FaultKind.WIND})
#: faults the orchestrator applies at their time (motor failure: MAV_CMD_INJECT_FAILURE, PX4 semantics)
ORCHESTRATOR_KINDS = frozenset({FaultKind.PROCESS_KILL, FaultKind.MOTOR_FAILURE, FaultKind.GUIDANCE_STALL})
DIRECTIONS = ("both", "uplink", "downlink")


class FaultError(SettingsError):
    """A fault that cannot be applied: the field and the reason."""


@dataclass(frozen=True)
class FaultSpec(Settings):
    """One fault (see the module docstring)."""

    error = FaultError

    vehicle: str = setting(doc="the vehicle it happens to (a mission vehicle's name)", nonempty=True)
    kind: FaultKind = setting(doc="what happens (see the kinds table)")
    at_s: float = setting(0.0, unit="s", lo=0.0, hi=1e6, doc="when it starts: sim seconds since the run started")
    duration_s: float | None = setting(None, unit="s", lo=0.0, lo_open=True, hi=1e6,
                                       doc="how long it lasts; absent: to the end of the run")  # fmt: skip
    direction: str = setting("both", choices=DIRECTIONS, doc="link faults: uplink (to the vehicle), downlink or both")
    loss: float = setting(0.0, lo=0.0, hi=1.0, doc="link_loss: chance each datagram is lost")
    burst_rate: float = setting(0.0, lo=0.0, hi=1.0, doc="link_loss: chance per datagram that a loss burst starts")
    burst_length: float = setting(5.0, lo=1.0, hi=1e6, doc="link_loss: mean datagrams lost per burst")
    latency_s: float = setting(0.0, unit="s", lo=0.0, hi=10.0, doc="link_latency: added delay")
    jitter_s: float = setting(0.0, unit="s", lo=0.0, hi=10.0, doc="link_latency: extra delay uniform in 0..jitter")
    motor: int = setting(0, lo=0, hi=4, doc="motor faults: motor 1..4 in PX4 order; 0 = every motor")
    efficiency: float = setting(0.5, lo=0.0, hi=1.0, doc="motor_degradation: share of the thrust left")
    sigma_m: float = setting(0.0, unit="m", lo=0.0, hi=100.0, doc="gnss_noise: position noise standard deviation")
    velocity_sigma_mps: float = setting(0.0, unit="m/s", lo=0.0, hi=100.0, doc="gnss_noise: velocity noise std")
    wind_ned_mps: tuple[float, float, float] = setting((0.0, 0.0, 0.0), unit="m/s", lo=-50.0, hi=50.0,
                                                       doc="wind: mean wind velocity (NED; the air moves this way)")  # fmt: skip
    gust_mps: float = setting(0.0, unit="m/s", lo=0.0, hi=50.0, doc="wind: gust standard deviation per axis")
    gust_time_s: float = setting(2.0, unit="s", lo=0.05, hi=1000.0, doc="wind: gust correlation time")

    def check(self, label: Callable[[str], str]) -> None:
        k = self.kind
        if k is FaultKind.LINK_LOSS and self.loss == 0.0 and self.burst_rate == 0.0:
            raise FaultError(label("loss"), "link_loss needs loss > 0 or burst_rate > 0")
        if k is FaultKind.LINK_LATENCY and self.latency_s == 0.0 and self.jitter_s == 0.0:
            raise FaultError(label("latency_s"), "link_latency needs latency_s > 0 or jitter_s > 0")
        if k is FaultKind.PROCESS_KILL and self.duration_s is not None:
            raise FaultError(label("duration_s"), "a killed process does not come back: process_kill takes no duration")
        if k is FaultKind.GNSS_NOISE and self.sigma_m == 0.0 and self.velocity_sigma_mps == 0.0:
            raise FaultError(label("sigma_m"), "gnss_noise needs sigma_m > 0 or velocity_sigma_mps > 0")
        if k is FaultKind.WIND and not any(self.wind_ned_mps) and self.gust_mps == 0.0:
            raise FaultError(label("wind_ned_mps"), "wind needs a mean wind or gust_mps > 0")

    @property
    def end_s(self) -> float:
        return math.inf if self.duration_s is None else self.at_s + self.duration_s

    def active(self, t_s: float) -> bool:
        return self.at_s <= t_s < self.end_s

    def describe(self) -> str:
        """One line for the log: what, to whom, when, with which parameters."""
        params = {k: getattr(self, k) for k in KIND_KEYS[self.kind]}
        when = f"at {self.at_s:g} s" + (f" for {self.duration_s:g} s" if self.duration_s is not None else "")
        extra = ", ".join(f"{k}={_fmt(v)}" for k, v in params.items())
        return f"fault {self.kind.value} on {self.vehicle} {when}" + (f" ({extra})" if extra else "")

    def to_dict(self) -> dict[str, Any]:
        """The TOML table of this fault (only the keys its kind takes)."""
        d: dict[str, Any] = {"vehicle": self.vehicle, "kind": self.kind.value, "at_s": self.at_s}
        if self.duration_s is not None:
            d["duration_s"] = self.duration_s
        for k in KIND_KEYS[self.kind]:
            v = getattr(self, k)
            d[k] = list(v) if isinstance(v, tuple) else v
        return d

    def to_cli(self) -> str:
        """The ``sitl-peg vehicle --fault`` form of this fault (without the vehicle name)."""
        d = self.to_dict()
        d.pop("vehicle")
        kind = d.pop("kind")
        parts = []
        for k, v in d.items():
            parts.append(f"{k}={'/'.join(repr(float(x)) for x in v) if isinstance(v, list) else repr(v) if isinstance(v, float) else v}")
        return f"{kind}:" + ",".join(parts)


def _fmt(v: Any) -> str:
    if isinstance(v, tuple):
        return "(" + ", ".join(f"{x:g}" for x in v) + ")"
    if isinstance(v, float):
        return f"{v:g}"
    return str(v)


def parse_fault(data: Mapping[str, Any], prefix: str = "") -> FaultSpec:
    """One fault from a TOML table; FaultError naming ``prefix + key`` for a wrong or foreign key."""
    if not isinstance(data, Mapping):
        raise FaultError(prefix.rstrip("."), f"must be a table, got {type(data).__name__}")
    raw_kind = data.get("kind")
    try:
        kind = FaultKind(raw_kind)
    except ValueError:
        allowed = ", ".join(repr(k.value) for k in FaultKind)
        raise FaultError(prefix + "kind", f"must be one of {allowed}, got {raw_kind!r}") from None
    allowed_keys = set(COMMON_KEYS) | set(KIND_KEYS[kind])
    for key in data:
        if key not in allowed_keys:
            known = ", ".join(sorted(allowed_keys))
            raise FaultError(prefix + str(key), f"not a parameter of kind {kind.value!r} (known here: {known})")
    try:
        spec, _ = S.read(FaultSpec, data, prefix=prefix)
    except FaultError:
        raise
    except SettingsError as exc:
        raise FaultError(exc.field, exc.reason) from None
    return spec


def parse_faults(items: Any, vehicles: Sequence[str], prefix: str = "faults") -> tuple[FaultSpec, ...]:
    """The ``[[faults]]`` array of a mission; every vehicle must be one of ``vehicles``."""
    if not isinstance(items, list):
        raise FaultError(prefix, "must be an array of tables ([[faults]])")
    out = []
    for i, item in enumerate(items):
        spec = parse_fault(item, f"{prefix}[{i}].")
        if spec.vehicle not in vehicles:
            raise FaultError(f"{prefix}[{i}].vehicle", f"no vehicle {spec.vehicle!r} in the mission (vehicles: {', '.join(vehicles)})")
        out.append(spec)
    return tuple(out)


def parse_cli_fault(text: str, vehicle: str = "vehicle") -> FaultSpec:
    """``KIND:key=value,key=value`` (``sitl-peg vehicle --fault``); vectors as ``a/b/c``. ValueError naming the
    problem."""
    kind, _, rest = text.partition(":")
    data: dict[str, Any] = {"vehicle": vehicle, "kind": kind.strip()}
    for part in filter(None, (p.strip() for p in rest.split(","))):
        key, sep, value = part.partition("=")
        if not sep:
            raise FaultError(f"--fault {text}", f"{part!r} is not key=value")
        data[key.strip()] = _cli_value(value.strip())
    try:
        return parse_fault(data, prefix="")
    except FaultError as exc:
        raise FaultError(f"--fault {text}: {exc.field}", exc.reason) from None


def _cli_value(text: str) -> Any:
    if "/" in text:
        return [_cli_value(x) for x in text.split("/")]
    for conv in (int, float):
        try:
            return conv(text)
        except ValueError:
            pass
    return text


def fault_seed(run_seed: int, vehicle_index: int, fault_index: int) -> list[int]:
    """Entropy for one fault's generator (numpy SeedSequence / random.Random)."""
    return [int(run_seed), 0xFA17, int(vehicle_index), int(fault_index)]


# ----------------------------------------------------------------------------------------------- runtime
def make_rng(entropy: Sequence[int]) -> random.Random:
    """A ``random.Random`` seeded deterministically from a list of integers."""
    digest = hashlib.sha256(",".join(str(int(x)) for x in entropy).encode()).digest()
    return random.Random(int.from_bytes(digest[:8], "little"))


class LinkDirection:
    """What the link faults of one direction do to each datagram: :meth:`decide` returns None (lost) or the extra
    delay in seconds (0: passes now). Times are whatever clock the caller keeps (the vehicle: sim time)."""

    def __init__(self, specs: Sequence[FaultSpec], rng: random.Random) -> None:
        self.specs = tuple(specs)
        self._rng = rng
        self._burst = [False] * len(self.specs)
        self.passed = 0
        self.lost = 0
        self.delayed = 0

    def decide(self, t_s: float) -> float | None:
        rng = self._rng
        delay = 0.0
        for i, f in enumerate(self.specs):
            if not f.active(t_s):
                self._burst[i] = False
                continue
            k = f.kind
            if k is FaultKind.LINK_OUTAGE:
                self.lost += 1
                return None
            if k is FaultKind.LINK_LOSS:
                if self._burst[i]:
                    if rng.random() < 1.0 / f.burst_length:
                        self._burst[i] = False
                    self.lost += 1
                    return None
                if f.burst_rate > 0.0 and rng.random() < f.burst_rate:
                    self._burst[i] = True
                    self.lost += 1
                    return None
                if f.loss > 0.0 and rng.random() < f.loss:
                    self.lost += 1
                    return None
            elif k is FaultKind.LINK_LATENCY:
                delay += f.latency_s + (rng.random() * f.jitter_s if f.jitter_s > 0.0 else 0.0)
        if delay > 0.0:
            self.delayed += 1
        else:
            self.passed += 1
        return delay

    def stats(self) -> dict[str, int]:
        return {"passed": self.passed, "lost": self.lost, "delayed": self.delayed}


class VehicleFaults:
    """The faults one vehicle applies to itself (physics, telemetry, link), from its specs and a seed entropy list.
    Per physics step :meth:`physics_step` gives the wind and the motor efficiencies; :meth:`gnss` filters the
    position/velocity the telemetry reports; ``uplink``/``downlink`` decide for each datagram. Motor failures
    injected at run time (MAV_CMD_INJECT_FAILURE) are :attr:`injected_efficiency`."""

    def __init__(self, specs: Sequence[FaultSpec], entropy: Sequence[int]) -> None:
        from sitl_peg.physics.disturbances import WindModel

        self.specs = tuple(specs)
        base = list(entropy)

        def rng(i: int, salt: int = 0) -> random.Random:
            return make_rng([*base, i, salt])

        link = [(i, f) for i, f in enumerate(self.specs) if f.kind in LINK_KINDS]
        self.uplink = LinkDirection([f for _, f in link if f.direction in ("both", "uplink")], rng(-1, 1))
        self.downlink = LinkDirection([f for _, f in link if f.direction in ("both", "downlink")], rng(-1, 2))
        self.has_link = bool(link)
        self._wind = [(f, WindModel(f.wind_ned_mps, f.gust_mps, f.gust_time_s, rng(i))) for i, f in enumerate(self.specs)
                      if f.kind is FaultKind.WIND]  # fmt: skip
        self._motors = [f for f in self.specs if f.kind is FaultKind.MOTOR_DEGRADATION]
        self._gnss = [(f, rng(i)) for i, f in enumerate(self.specs) if f.kind in (FaultKind.GNSS_NOISE, FaultKind.GNSS_DROPOUT)]
        self.injected_efficiency = [1.0, 1.0, 1.0, 1.0]
        self.injected_gnss_off = False
        self.has_physics = bool(self._wind or self._motors)
        self.has_gnss = bool(self._gnss)
        self.gnss_dropped = 0

    @property
    def active(self) -> bool:
        return self.has_physics or self.has_gnss or self.has_link or min(self.injected_efficiency) < 1.0

    def physics_step(self, t_s: float, dt_s: float) -> tuple[tuple[float, float, float], list[float]]:
        """(wind NED m/s, the four motor efficiencies) for the step starting at ``t_s``."""
        wx = wy = wz = 0.0
        for f, model in self._wind:
            w = model.step(dt_s)  # advanced every step (the same draws whatever the window), applied inside it
            if f.active(t_s):
                wx, wy, wz = wx + w[0], wy + w[1], wz + w[2]
        eff = list(self.injected_efficiency)
        for f in self._motors:
            if f.active(t_s):
                for i in range(4):
                    if f.motor in (0, i + 1):
                        eff[i] = min(eff[i], f.efficiency)
        return (wx, wy, wz), eff

    def gnss(self, t_s: float, p: Sequence[float], v: Sequence[float]) -> tuple[tuple[float, ...], tuple[float, ...]] | None:
        """The position/velocity the telemetry reports at ``t_s`` (None: no fix, nothing reported)."""
        if self.injected_gnss_off:
            self.gnss_dropped += 1
            return None
        px, py, pz = p[0], p[1], p[2]
        vx, vy, vz = v[0], v[1], v[2]
        for f, rng in self._gnss:
            if not f.active(t_s):
                continue
            if f.kind is FaultKind.GNSS_DROPOUT:
                self.gnss_dropped += 1
                return None
            if f.sigma_m > 0.0:
                px, py, pz = px + rng.gauss(0.0, f.sigma_m), py + rng.gauss(0.0, f.sigma_m), pz + rng.gauss(0.0, f.sigma_m)
            if f.velocity_sigma_mps > 0.0:
                s = f.velocity_sigma_mps
                vx, vy, vz = vx + rng.gauss(0.0, s), vy + rng.gauss(0.0, s), vz + rng.gauss(0.0, s)
        return (px, py, pz), (vx, vy, vz)

    def stats(self) -> dict[str, Any]:
        return {"uplink": self.uplink.stats(), "downlink": self.downlink.stats(), "gnss_dropped": self.gnss_dropped}
