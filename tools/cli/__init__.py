"""`v2x-mass`: the command line. Every failure is one line on stderr and exit code 2.

One module per command or group of commands (`COMMANDS`), each with `add_parser(sub, name)`
(the command's arguments, help and description) and `main(args) -> int`; what several share
lives in `common` (the parser, argument types, shared arguments), `options` (the run's
settings from the arguments) and `report` (progress, tables, degradations). A command's module
is imported when the parser is built or the command runs, not before.
"""

from __future__ import annotations

import argparse
import importlib

from v2x_mass.tools.cli.common import _Parser, _document
from v2x_mass.tools.cli.report import degradations, runtime_problems
from v2x_mass.tools.exits import guarded

__all__ = ["COMMANDS", "build_parser", "degradations", "main", "runtime_problems"]

# command -> its module (tools.cli.<module>), in the order `v2x-mass --help` lists them
COMMANDS = {
    "simulate": "simulate", "run": "run", "record": "record", "replay": "record",
    "inspect": "record", "export": "record", "diff": "record", "spawn": "run", "keys": "keys",
    "world": "run", "router": "run", "train": "train", "evaluate": "evaluate",
    "table": "evaluate", "faults": "faults", "compare": "compare", "falsify": "falsify",
    "bench": "bench",
}


def _module(command: str):
    return importlib.import_module(f"v2x_mass.tools.cli.{COMMANDS[command]}")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="v2x-mass", description=(
        "Cooperative, provably safe CAV lane changes on a congested on-ramp merge (MARL-MASS). "
        "Simulate episodes in-process, benchmark the world and the shields."))
    from importlib.metadata import PackageNotFoundError, version
    try:
        ver = version("v2x-mass")
    except PackageNotFoundError:
        ver = "unknown (not installed)"
    ap.add_argument("--version", action="version", version=f"v2x-mass {ver}")
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for command in COMMANDS:
        _module(command).add_parser(sub, command)
    _document(ap)
    return ap


def main(argv=None) -> int:
    def dispatch() -> int:
        ap = build_parser()           # inside: a Ctrl-C while it imports is an interruption
        args = ap.parse_args(argv)
        if args.command is None:
            ap.print_help()
            return 2
        return _module(args.command).main(args)
    return guarded(dispatch)
