"""The project's own protobuf messages (package ``sitl_peg``), built at runtime.

Why runtime: there is no ``protoc`` in the toolchain, and a descriptor built with ``descriptor_pb2`` is exactly
what MCAP stores anyway (a serialised ``FileDescriptorSet``), so Foxglove and Rerun decode these messages from
the log alone. This table is the single source of truth; ``sitl_peg/recorder/sitl_peg.proto`` is rendered from it by
:func:`proto_source` (a test keeps the committed file in sync) for readers who want the IDL.

Field conventions: flat ``double`` fields (not nested vectors) so Rerun's struct reflection and Foxglove's
Plot panel plot them without a mapping; NaN means "not commanded" in setpoints, as in PX4.
"""

from __future__ import annotations

from typing import Any

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

PACKAGE = "sitl_peg"
FILE_NAME = "sitl_peg/recorder.proto"

_T = descriptor_pb2.FieldDescriptorProto
_TYPES = {
    "double": _T.TYPE_DOUBLE,
    "string": _T.TYPE_STRING,
    "bool": _T.TYPE_BOOL,
    "uint32": _T.TYPE_UINT32,
    "int32": _T.TYPE_INT32,
}

_XYZ = ("north", "east", "down")

# message name -> ordered fields (name, type or message name, repeated?) ; order fixes the field numbers.
MESSAGES: dict[str, list[tuple[str, str, bool]]] = {
    "VehicleState": (
        [("vehicle", "string", False)]
        + [(f"{a}_m", "double", False) for a in _XYZ]
        + [(f"v{a[0]}_mps", "double", False) for a in _XYZ]
        + [("speed_mps", "double", False)]
        + [(f"{a}_rate_radps", "double", False) for a in ("roll", "pitch", "yaw")]
        + [
            ("roll_rad", "double", False),
            ("pitch_rad", "double", False),
            ("yaw_rad", "double", False),
        ]
        + [
            ("source", "string", False)
        ]  # "truth" (simulator) or "telemetry" (as received through MAVSDK)
    ),
    "Setpoint": (
        [("vehicle", "string", False), ("kind", "string", False)]
        + [(f"position_{a}_m", "double", False) for a in _XYZ]
        + [(f"velocity_{a}_mps", "double", False) for a in _XYZ]
        + [(f"acceleration_{a}_mps2", "double", False) for a in _XYZ]
        + [("yaw_rad", "double", False)]
        + [(f"q_{c}", "double", False) for c in "wxyz"]
        + [("thrust_normalised", "double", False)]
    ),
    "VehicleStatus": [
        ("vehicle", "string", False),
        ("flight_mode", "string", False),
        ("armed", "bool", False),
        ("in_air", "bool", False),
        ("connected", "bool", False),
    ],
    "SolverStats": [
        ("vehicle", "string", False),
        ("status", "string", False),
        ("iterations", "uint32", False),
        ("solve_time_ms", "double", False),
        ("fallback", "string", False),  # "" when the solve was used as is
        ("fallback_used", "bool", False),
        ("level_k", "uint32", False),
        ("keepout_iterations", "uint32", False),
        ("relaxation_gap_mps2", "double", False),
        ("solves", "uint32", False),
        ("horizon_steps", "uint32", False),
        ("plan_dt_s", "double", False),
        ("thrust_normalised", "double", False),
        ("latency_ms", "double", False),  # compute latency applied before the plan took effect (sim)
        ("active_from_s", "double", False),  # sim time the plan took effect
    ],
    "Distance": [
        ("pursuer", "string", False),
        ("evader", "string", False),
        ("distance_m", "double", False),
    ],
    "GameState": [
        ("min_distance_m", "double", False),
        ("distances", ".sitl_peg.Distance", True),
        ("set_number", "uint32", False),
        ("game_number", "uint32", False),
        ("pursuer_time_points", "uint32", False),
        ("evader_time_points", "uint32", False),
        ("pursuer_game_points", "uint32", False),
        ("evader_game_points", "uint32", False),
        ("pursuer_sets", "uint32", False),
        ("evader_sets", "uint32", False),
        ("is_over", "bool", False),
        ("winner", "string", False),
        (
            "snapshot_json",
            "string",
            False,
        ),  # the complete scoreboard snapshot, so nothing is lost
    ],
    "ScoreEvent": [
        ("kind", "string", False),
        ("side", "string", False),  # "" when the event has no side (e.g. a void game)
        ("detail", "string", False),
        ("t_s", "double", False),
        (
            "vehicle",
            "string",
            False,
        ),  # the breaching vehicle of a breach event, else ""
    ],
    "Breach": [
        ("vehicle", "string", False),
        ("depth_m", "double", False),
        ("action", "string", False),
    ],
}


def _file_descriptor_proto() -> descriptor_pb2.FileDescriptorProto:
    fdp = descriptor_pb2.FileDescriptorProto(
        name=FILE_NAME, package=PACKAGE, syntax="proto3"
    )
    for msg_name, fields in MESSAGES.items():
        mp = fdp.message_type.add(name=msg_name)
        for number, (fname, ftype, repeated) in enumerate(fields, start=1):
            label = _T.LABEL_REPEATED if repeated else _T.LABEL_OPTIONAL
            if ftype in _TYPES:
                mp.field.add(name=fname, number=number, type=_TYPES[ftype], label=label)
            else:
                mp.field.add(
                    name=fname,
                    number=number,
                    type=_T.TYPE_MESSAGE,
                    type_name=ftype,
                    label=label,
                )
    return fdp


_POOL = descriptor_pool.DescriptorPool()
_POOL.Add(_file_descriptor_proto())


def message_class(name: str) -> Any:
    """The generated Python class of ``sitl_peg.<name>``."""
    return message_factory.GetMessageClass(
        _POOL.FindMessageTypeByName(f"{PACKAGE}.{name}")
    )


VehicleState = message_class("VehicleState")
Setpoint = message_class("Setpoint")
VehicleStatus = message_class("VehicleStatus")
SolverStats = message_class("SolverStats")
Distance = message_class("Distance")
GameState = message_class("GameState")
ScoreEvent = message_class("ScoreEvent")
Breach = message_class("Breach")


def proto_source() -> str:
    """The ``.proto`` text equivalent of :data:`MESSAGES` (documentation; the runtime descriptor is canonical)."""
    lines = [
        "// Generated from sitl_peg/recorder/schemas.py by proto_source(); do not edit by hand.",
        'syntax = "proto3";',
        "",
        f"package {PACKAGE};",
    ]
    for msg_name, fields in MESSAGES.items():
        lines += ["", f"message {msg_name} {{"]
        for number, (fname, ftype, repeated) in enumerate(fields, start=1):
            t = ftype.rsplit(".", 1)[-1] if ftype.startswith(".") else ftype
            lines.append(f"  {'repeated ' if repeated else ''}{t} {fname} = {number};")
        lines.append("}")
    return "\n".join(lines) + "\n"
