"""Onboard guidance: pure numerics (no I/O, no asyncio) behind the ``Guidance`` protocol of ``base``.

``build_guidance(kind, role, params, airframe, volume, name, opponent_airframes=...)`` makes a guidance law
from a mission file's ``[guidance]`` table. ``opponent_airframes`` are the airframes of the vehicles of the other
role (mission order): a law that models its opponents (``levelk_mpc``) takes their limits from them. Kinds live in
a registry so other modules add theirs with :func:`register_guidance`; the built-in ``"levelk_mpc"`` is the
level-k convex MPC on Clarabel (``levelk``, ``socp``). Modules listed in ``_PLUGIN_MODULES`` (the baselines) are
imported on first use so their kinds register themselves.
"""

from __future__ import annotations

import importlib
import inspect
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any, cast

from sitl_peg.game.volume import EngagementVolume
from sitl_peg.guidance.base import (
    DecisionStatus,
    Guidance,
    GuidanceDecision,
    Plan,
    PointMassState,
    Role,
    SolverStats,
    decision_kind,
)
from sitl_peg.guidance.levelk import LevelKConfig, LevelKGuidance
from sitl_peg.guidance.problem import (
    OPPONENT_PREFIX,
    GuidanceConfigError,
    MpcConfig,
    VehicleLimits,
    check_param_keys,
    limits_from_params,
    param_keys,
    read_params,
)

if TYPE_CHECKING:  # pragma: no cover
    from sitl_peg.airframe import Airframe

GuidanceFactory = Callable[[Role, Mapping[str, Any], "Airframe | None", EngagementVolume, str], Guidance]

_REGISTRY: dict[str, GuidanceFactory] = {}
#: kinds whose factory takes the keyword ``opponent_airframes``
_TAKES_OPPONENTS: set[str] = set()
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
    raise :class:`GuidanceConfigError` naming a bad key. A factory that also declares a keyword parameter
    ``opponent_airframes`` receives the opponents' airframes (a tuple, mission order, possibly empty).
    Re-registering the same factory is a no-op."""
    if not isinstance(kind, str) or not kind:
        raise ValueError("kind: must be a non-empty string")
    existing = _REGISTRY.get(kind)
    if existing is not None and existing is not factory:
        raise ValueError(f"kind: guidance kind {kind!r} is already registered")
    _REGISTRY[kind] = factory
    try:
        takes = "opponent_airframes" in inspect.signature(factory).parameters
    except (TypeError, ValueError):  # a builtin or C callable without a signature
        takes = False
    if takes:
        _TAKES_OPPONENTS.add(kind)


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
    *,
    opponent_airframes: Sequence[Airframe | None] = (),
) -> Guidance:
    """Make the guidance law ``kind`` for one vehicle. Unknown kinds or keys raise :class:`GuidanceConfigError`.

    ``opponent_airframes``: the airframes of the vehicles of the other role, in mission order (the order in which
    ``decide`` receives the opponents). Laws that model their opponents take the opponents' limits from them;
    without them such a law assumes opponents with its own limits unless its parameters say otherwise."""
    _load_plugins()
    factory = _REGISTRY.get(kind)
    if factory is None:
        broken = "".join(f"; plugin {m} failed to import ({e})" for m, e in sorted(_plugin_errors.items()))
        raise GuidanceConfigError(
            "kind", f"unknown guidance kind {kind!r}; expected one of {', '.join(sorted(_REGISTRY))}{broken}"
        )
    if not isinstance(role, Role):
        raise GuidanceConfigError("role", f"must be a Role, got {role!r}")
    if not isinstance(params, Mapping):
        raise GuidanceConfigError("params", f"must be a mapping of parameter names to values, got {type(params).__name__}")
    if kind in _TAKES_OPPONENTS:
        takes_opponents = cast(Callable[..., Guidance], factory)
        return takes_opponents(role, params, airframe, volume, name, opponent_airframes=tuple(opponent_airframes))
    return factory(role, params, airframe, volume, name)


#: ``opponent_<VehicleLimits key>``: explicit opponent limits (override what the opponents' airframes give)
_OPPONENT_LIMIT_KEYS = frozenset(OPPONENT_PREFIX + k for k in param_keys(VehicleLimits))
_LEVELK_KEYS = param_keys(MpcConfig, LevelKConfig, VehicleLimits) | _OPPONENT_LIMIT_KEYS


def _levelk_factory(
    role: Role,
    params: Mapping[str, Any],
    airframe: Airframe | None,
    volume: EngagementVolume,
    name: str,
    opponent_airframes: Sequence[Airframe | None] = (),
) -> Guidance:
    """``levelk_mpc``: keys of MpcConfig, LevelKConfig, (overrides of) VehicleLimits, and ``opponent_<limit>``
    overrides of the opponents' limits.

    The opponents' limits come from ``opponent_airframes`` (with the same ``thrust_margin``), then the
    ``opponent_*`` keys override them; with neither, the opponents are assumed to have this vehicle's limits."""
    check_param_keys("levelk_mpc", params, _LEVELK_KEYS)
    mpc = read_params(MpcConfig, params)
    game = read_params(LevelKConfig, params)
    limits = limits_from_params(params, airframe, game.thrust_margin)
    frames = [a for a in opponent_airframes if a is not None]
    opponent_limits: tuple[VehicleLimits, ...] | None = None
    if frames:
        opponent_limits = tuple(limits_from_params(params, a, game.thrust_margin, OPPONENT_PREFIX) for a in frames)
    elif _OPPONENT_LIMIT_KEYS & set(params):
        opp = {k[len(OPPONENT_PREFIX) :]: v for k, v in params.items() if k in _OPPONENT_LIMIT_KEYS}
        opponent_limits = (read_params(VehicleLimits, opp, OPPONENT_PREFIX, base=limits),)
    return LevelKGuidance(role, mpc, game, limits, volume, opponent_limits=opponent_limits, name=name)


register_guidance("levelk_mpc", _levelk_factory)

__all__ = [
    "GUIDANCE_KINDS",
    "DecisionStatus",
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
    "decision_kind",
    "register_guidance",
]
