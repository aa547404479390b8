"""The small public API for mission scripts: fly a mission, optionally with your own guidance objects.

    from sitl_peg.orchestrator import run_match
    result = run_match("missions/quick_one_vs_one.toml", guidance_overrides={"evader": MyEvader()},
                       speed_factor=4)
    print(result.winner, result.log_path)

A guidance override is any object implementing :class:`sitl_peg.guidance.base.Guidance` (``role`` and
``decide``). It runs in its own worker process (forked, so it needs no pickling; its memory persists
between decisions); if it has a ``reset()`` method, that is called before every game.
"""

from __future__ import annotations

import asyncio
import signal
import threading
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sitl_peg.guidance.base import Guidance
from sitl_peg.mission import Mission, MissionError, load_mission
from sitl_peg.orchestrator.run import MatchError, MatchResult, Run, RunOptions


class MissionLoadError(ValueError):
    """The mission, an override or a guidance is invalid; nothing was started. The message names the field."""


def prepare(
    mission: Mission | str | Path,
    *,
    seed: int | None = None,
    guidance_overrides: Mapping[str, Guidance] | None = None,
) -> tuple[Mission, dict[str, Guidance]]:
    """Load/validate the mission and build every vehicle's guidance, before anything is started."""
    try:
        m = load_mission(mission) if isinstance(mission, (str, Path)) else mission
        if not isinstance(m, Mission):
            raise MissionLoadError(f"mission: expected a Mission or a path, got {type(mission).__name__}")
        if seed is not None:
            m = m.with_overrides(seed=seed)
    except MissionError as exc:
        raise MissionLoadError(str(exc)) from None
    overrides = dict(guidance_overrides or {})
    names = [v.name for v in m.vehicles]
    unknown = [n for n in overrides if n not in names]
    if unknown:
        raise MissionLoadError(f"guidance_overrides: unknown vehicle(s) {unknown}; the mission has {names}")
    guidances: dict[str, Guidance] = {}
    for i, v in enumerate(m.vehicles):
        if v.name in overrides:
            g = overrides[v.name]
            if not isinstance(g, Guidance):
                raise MissionLoadError(f"guidance_overrides[{v.name!r}]: {type(g).__name__} has no role/decide (Guidance protocol)")
            if g.role is not v.role:
                raise MissionLoadError(
                    f"guidance_overrides[{v.name!r}]: guidance role {getattr(g.role, 'value', g.role)!r} "
                    f"does not match the vehicle's role {v.role.value!r}"
                )
            guidances[v.name] = g
            continue
        try:
            from sitl_peg.guidance import build_guidance
        except ImportError as exc:
            raise MissionLoadError(f"vehicles[{i}].guidance: the guidance factory is unavailable ({exc})") from None
        try:
            guidances[v.name] = build_guidance(
                v.guidance.kind, v.role, dict(v.guidance.params), v.airframe, m.volume, name=v.name,
                opponent_airframes=[o.airframe for o in m.vehicles if o.role is not v.role],
            )
        except (ValueError, TypeError, KeyError) as exc:
            raise MissionLoadError(f"{m.source}: vehicles[{i}].guidance ({v.name}): {exc}") from None
    return m, guidances


async def run_match_async(
    mission: Mission | str | Path,
    *,
    guidance_overrides: Mapping[str, Guidance] | None = None,
    speed_factor: float = 1.0,
    seed: int | None = None,
    log_dir: str | Path = "logs",
    connect: Sequence[str] | None = None,
    fleet: str = "sitl",
    clock: str | None = None,
    view: bool = False,
    save_rrd: bool = False,
    quiet: bool = False,
    command_line: Sequence[str] = (),
    handle_signals: bool = True,
    **options: Any,
) -> MatchResult:
    """Fly one match and return its result. ``fleet``: ``"sitl"`` (vehicle processes through MAVSDK, the default)
    or ``"direct"`` (in-process); ``clock``: ``"lockstep"`` (default) or ``"wall"`` (default with ``connect``);
    ``speed_factor``: a number or ``math.inf`` for as fast as possible (lockstep). With ``handle_signals`` (main
    thread only), SIGINT/SIGTERM end the match with a clean landing; a second signal skips the landing. Extra
    ``options`` are :class:`RunOptions` fields (e.g. ``setpoint_mode``, ``worker_mode``, ``telemetry_timeout_s``)."""
    m, guidances = prepare(mission, seed=seed, guidance_overrides=guidance_overrides)
    try:
        opts = RunOptions(
            fleet=fleet, clock=clock, speed_factor=float(speed_factor), seed=seed, log_dir=Path(log_dir),
            connect=list(connect) if connect else None, view=view, save_rrd=save_rrd, quiet=quiet, **options,
        )  # fmt: skip
        runner = Run(m, guidances, opts, command_line=command_line)
    except TypeError as exc:
        raise MissionLoadError(f"run options: {exc}") from None
    except (MatchError, ValueError) as exc:
        raise MissionLoadError(str(exc)) from None
    loop = asyncio.get_running_loop()
    installed: list[signal.Signals] = []
    if handle_signals and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, runner.request_stop, f"interrupted ({signal.Signals(sig).name})")
                installed.append(sig)
            except (NotImplementedError, RuntimeError):
                pass
    try:
        return await runner.run()
    finally:
        for sig in installed:
            loop.remove_signal_handler(sig)


def run_match(mission: Mission | str | Path, **kwargs: Any) -> MatchResult:
    """Blocking variant of :func:`run_match_async` (same arguments)."""
    return asyncio.run(run_match_async(mission, **kwargs))


__all__ = ["MatchResult", "MissionLoadError", "RunOptions", "prepare", "run_match", "run_match_async"]

