"""Onboard guidance: pure numerics (no I/O, no asyncio) behind the ``Guidance`` protocol of ``base``.

``build_guidance(kind, role, params, airframe, volume, name)`` makes a guidance law from a mission file's
``[guidance]`` table. Kinds live in a registry so other modules add theirs with :func:`register_guidance`;
the built-in ``"levelk_mpc"`` is the level-k convex MPC on Clarabel (``levelk``, ``socp``). Modules listed
in ``_PLUGIN_MODULES`` (the baselines) are imported on first use so their kinds register themselves.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Mapping
from dataclasses import fields
from typing import TYPE_CHECKING, Any

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.base import (
    Guidance,
    GuidanceDecision,
    Plan,
    PointMassState,
    Role,
    SolverStats,
)
from sitl_peg.guidance.levelk import LevelKConfig, LevelKGuidance
from sitl_peg.guidance.problem import GuidanceConfigError, MpcConfig, VehicleLimits

if TYPE_CHECKING:  # pragma: no cover
    from sitl_peg.airframe import Airframe

GuidanceFactory = Callable[[Role, Mapping[str, Any], "Airframe | None", EngagementVolume, str], Guidance]

_REGISTRY: dict[str, GuidanceFactory] = {}
#: Live view of the registered kinds (``"levelk_mpc"`` plus whatever other modules registered).
GUIDANCE_KINDS = _REGISTRY.keys()
_PLUGIN_MODULES: tuple[str, ...] = (
    "sitl_peg.guidance.baselines",
    "sitl_peg.guidance.nmpc",
    "sitl_peg.guidance.qp_mpc",
)
_plugins_loaded = False
_plugin_errors: dict[str, str] = {}


def register_guidance(kind: str, factory: GuidanceFactory) -> None:
    """Add a guidance kind. ``factory(role, params, airframe, volume, name)`` must validate ``params`` and
    raise :class:`GuidanceConfigError` naming a bad key. Re-registering the same factory is a no-op."""
    if not isinstance(kind, str) or not kind:
        raise ValueError("kind: must be a non-empty string")
    existing = _REGISTRY.get(kind)
    if existing is not None and existing is not factory:
        raise ValueError(f"kind: guidance kind {kind!r} is already registered")
    _REGISTRY[kind] = factory


def _load_plugins() -> None:
    global _plugins_loaded
    if _plugins_loaded:
        return
    _plugins_loaded = True
    for module in _PLUGIN_MODULES:
        try:
            importlib.import_module(module)
        except ModuleNotFoundError as exc:  # a baseline module that does not exist is simply absent
            if exc.name != module:
                _plugin_errors[module] = f"{type(exc).__name__}: {exc}"
        except Exception as exc:  # noqa: BLE001 - a broken plugin must not take down the other kinds
            # recorded and reported when a kind is missing, rather than failing every build_guidance call
            _plugin_errors[module] = f"{type(exc).__name__}: {exc}"


def available_kinds() -> list[str]:
    """All kinds, after importing the plugin modules."""
    _load_plugins()
    return sorted(_REGISTRY)


def build_guidance(
    kind: str,
    role: Role,
    params: Mapping[str, Any],
    airframe: Airframe | None,
    volume: EngagementVolume,
    name: str = "",
) -> Guidance:
    """Make the guidance law ``kind`` for one vehicle. Unknown kinds or keys raise :class:`GuidanceConfigError`."""
    _load_plugins()
    factory = _REGISTRY.get(kind)
    if factory is None:
        broken = "".join(f"; plugin {m} failed to import ({e})" for m, e in sorted(_plugin_errors.items()))
        raise GuidanceConfigError(
            f"kind: unknown guidance kind {kind!r}; expected one of {', '.join(sorted(_REGISTRY))}{broken}"
        )
    if not isinstance(role, Role):
        raise GuidanceConfigError(f"role: must be a Role, got {role!r}")
    if not isinstance(params, Mapping):
        raise GuidanceConfigError(f"params: must be a mapping of parameter names to values, got {type(params).__name__}")
    return factory(role, params, airframe, volume, name)


_MPC_KEYS = frozenset(f.name for f in fields(MpcConfig))
_GAME_KEYS = frozenset(f.name for f in fields(LevelKConfig))
_LIMIT_KEYS = frozenset(f.name for f in fields(VehicleLimits))


def _levelk_factory(
    role: Role, params: Mapping[str, Any], airframe: Airframe | None, volume: EngagementVolume, name: str
) -> Guidance:
    """``levelk_mpc``: keys of MpcConfig, LevelKConfig and (overrides of) VehicleLimits."""
    unknown = sorted(set(params) - _MPC_KEYS - _GAME_KEYS - _LIMIT_KEYS)
    if unknown:
        known = ", ".join(sorted(_MPC_KEYS | _GAME_KEYS | _LIMIT_KEYS))
        raise GuidanceConfigError(f"{unknown[0]}: unknown levelk_mpc parameter (known: {known})")
    try:
        mpc = MpcConfig(**{k: v for k, v in params.items() if k in _MPC_KEYS})
        game = LevelKConfig(**{k: v for k, v in params.items() if k in _GAME_KEYS})
        overrides = {k: v for k, v in params.items() if k in _LIMIT_KEYS}
        if airframe is not None:
            base = VehicleLimits.from_airframe(airframe, game.thrust_margin)
            limits = VehicleLimits(**{**{f.name: getattr(base, f.name) for f in fields(VehicleLimits)}, **overrides})
        else:
            limits = VehicleLimits(**overrides)
    except TypeError as exc:  # e.g. a value of the wrong type reaching a comparison
        raise GuidanceConfigError(f"params: {exc}") from exc
    return LevelKGuidance(role, mpc, game, limits, volume, name=name)


register_guidance("levelk_mpc", _levelk_factory)

__all__ = [
    "GUIDANCE_KINDS",
    "Guidance",
    "GuidanceConfigError",
    "GuidanceDecision",
    "GuidanceFactory",
    "LevelKConfig",
    "LevelKGuidance",
    "MpcConfig",
    "Plan",
    "PointMassState",
    "Role",
    "SolverStats",
    "VehicleLimits",
    "available_kinds",
    "build_guidance",
    "register_guidance",
]
