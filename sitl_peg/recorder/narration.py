"""The human-readable lines a run's events deserve (mode and arming changes, score and breach lines, guidance
concerns): pure functions, so the MCAP log's ``/events`` and the live view's text log say the same thing."""

from __future__ import annotations

from dataclasses import dataclass

from sitl_peg.guidance.base import decision_kind

#: (flight mode, armed, in air, connected) of a vehicle
StatusTuple = tuple[str, bool, bool, bool]


@dataclass(frozen=True)
class Line:
    text: str
    level: str = "info"
    source: str = "orchestrator"


def status_change(vehicle: str, old: StatusTuple | None, new: StatusTuple) -> Line | None:
    """What changed between two status tuples of ``vehicle``, or None when nothing did."""
    if old == new:
        return None
    changes = []
    if old is None or old[0] != new[0]:
        changes.append(f"mode {old[0] if old else '-'} -> {new[0]}")
    if old is None or old[1] != new[1]:
        changes.append("armed" if new[1] else "disarmed")
    if old is None or old[2] != new[2]:
        changes.append("in air" if new[2] else "on ground")
    if old is None or old[3] != new[3]:
        changes.append("connected" if new[3] else "connection lost")
    level = "warning" if (old is not None and old[3] and not new[3]) else "info"
    return Line(f"{vehicle}: " + ", ".join(changes), level, vehicle)


def score_event(kind: str, side: str | None, detail: str) -> Line | None:
    """A score line for everything but time-points (those are too many to read)."""
    if kind == "time_point":
        return None
    who = f" ({side})" if side else ""
    return Line(f"score: {kind}{who} {detail}".rstrip(), "info", "referee")


def breach(vehicle: str, depth_m: float, action: str) -> Line:
    return Line(f"{vehicle}: volume breach {depth_m:.2f} m -> {action}", "warning", "referee")


def guidance_concern(status: str, fallback: str | None) -> str:
    """"" for a plan that keeps every safety constraint, else the fallback used or the violated status."""
    return fallback or (status if decision_kind(status).violates_safety else "")


def guidance_concern_change(vehicle: str, previous: str, status: str, fallback: str | None) -> tuple[str, Line | None]:
    """The vehicle's new concern and the line to log when it changed (a fallback or a flown plan that breaks a
    safety constraint starts one; a solved plan ends it)."""
    concern = guidance_concern(status, fallback)
    if concern == previous:
        return concern, None
    if concern:
        what = "fallback" if fallback else "plan"
        return concern, Line(f"{vehicle}: guidance {what} '{concern}' (status {status})", "warning", vehicle)
    return concern, Line(f"{vehicle}: guidance back to solved plans (status {status})", "info", vehicle)
