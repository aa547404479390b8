"""``sitl-peg`` command line: one entry point, each subcommand owned by its layer.

    sitl-peg vehicle --model vehicle_models/x500.toml --instance 0 [--speed-factor K]
    sitl-peg fleet N --model vehicle_models/x500.toml [--speed-factor K] [--gcs HOST:PORT|none]
    sitl-peg run missions/one_vs_one.toml [--speed-factor K] [--seed S] [--log-dir logs/] [--connect URL ...]
    sitl-peg replay logs/FILE.mcap [--save out.rrd]
    sitl-peg log check|summary FILE
    sitl-peg log export FILE --format csv|parquet|ulog [--out DIR_OR_FILE] [--vehicle NAME] [--topics GLOB]
    sitl-peg bench vehicle|guidance|match|log|campaign [--json]
    sitl-peg campaign missions/campaigns/X.toml [--resume] [--dask tcp://host:8786 | --dask local[:N]] [--workers N]
    sitl-peg campaign report DIR [DIR ...] [--out DIR]

Subcommand modules are imported lazily so ``sitl-peg vehicle`` starts fast and does not pull in
solvers or Rerun.
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module, function taking argv and returning an exit code)
_SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "vehicle": ("sitl_peg.vehicle", "main"),
    "fleet": ("sitl_peg.fleet_launcher", "main"),
    "run": ("sitl_peg.orchestrator.cli", "main"),
    "replay": ("sitl_peg.replay.cli", "main"),
    "log": ("sitl_peg.recorder.cli", "main"),
    "bench": ("sitl_peg.bench", "main"),
    "campaign": ("sitl_peg.campaign.cli", "main"),
}


def _usage() -> str:
    return __doc__ or ""


def main(argv: list[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    if not args or args[0] in {"-h", "--help"}:
        print(_usage())
        return 0 if args else 2
    name, rest = args[0], args[1:]
    if name == "--version":
        from sitl_peg import __version__

        print(__version__)
        return 0
    if name not in _SUBCOMMANDS:
        print(f"sitl-peg: unknown command {name!r}; expected one of {', '.join(_SUBCOMMANDS)}", file=sys.stderr)
        return 2
    module_name, func_name = _SUBCOMMANDS[name]
    try:
        func = getattr(importlib.import_module(module_name), func_name)
        return int(func(rest) or 0)
    except KeyboardInterrupt:  # Ctrl-C before the command installed its own handling (e.g. while importing)
        print(f"sitl-peg {name}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    raise SystemExit(main())
