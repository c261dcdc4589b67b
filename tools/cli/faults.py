"""`v2x-mass faults`: communication-fault sweeps."""

from __future__ import annotations

import json

from v2x_mass.tools.cli.common import _add_cluster_arg, _add_profile_arg, _positive
from v2x_mass.tools.cli.options import _check_insiders, _check_policy, _insider, _profile
from v2x_mass.tools.cli.report import _progress
from v2x_mass.tools.exits import CliError


def add_parser(sub, name: str) -> None:
    fl = sub.add_parser(name, help="communication-fault sweeps (in-process, parallel, resumable)",
                        description="Sweep a grid of fault settings; see tools/faults.py for axes.")
    fl.add_argument("--grid", required=True,
                    help='e.g. "drop=0,0.1,0.3,0.5;latency=0ms,10ms,50ms,100ms"; axes: fault keys, '
                         "sensing, traffic")
    fl.add_argument("--controller", default=None, help="use a controller's shield and bundled policy")
    fl.add_argument("--shield", default="mass")
    fl.add_argument("--policy", default="best")
    fl.add_argument("--episodes", type=_positive, default=20,
                    help="episodes per cell (default 20)")
    fl.add_argument("--seed", type=int, default=0)
    fl.add_argument("--workers", type=_positive, default=2)
    fl.add_argument("--out", required=True)
    _add_profile_arg(fl)
    _add_cluster_arg(fl, "one Ray task per cell")
    fl.add_argument("--insider", default="", metavar="SPEC",
                    help="the same insider attacks in every cell, 'V:ATTACK[=ARG]' joined by ';' "
                         "(as simulate --insider); default none")
    fl.add_argument("--distributed", type=int, default=0, metavar="K",
                    help="also run the first K cells through real agents and check their digests")
    fl.add_argument("--json", action="store_true")


def main(args) -> int:
    from pathlib import Path

    from v2x_mass.simulator import controllers
    from v2x_mass.tools import faults
    from v2x_mass.tools import run as rt

    shield, policy = args.shield, args.policy
    if args.controller:
        try:
            c = controllers.get(args.controller)
        except ValueError as e:
            raise CliError(str(e)) from None
        shield, policy = c.shield, args.controller
    profile = _profile(args)
    from v2x_mass.policy import resolve
    policy = resolve(policy, profile.name)
    _check_policy(policy)
    attacks = _insider(args)            # validated here, one line; the cells carry its text
    insider_text = args.insider if attacks else ""
    try:
        axes = faults.parse_grid(args.grid)
        cells = faults.cells_of(axes, profile)
    except (faults.GridError, ValueError) as e:
        raise CliError(f"bad --grid: {e}") from None
    if attacks:
        from v2x_mass.simulator.runner import EpisodeConfig
        for traffic in {c["traffic"] for c in cells}:
            _check_insiders(EpisodeConfig(traffic=traffic, insider=attacks), args.seed,
                            args.episodes)
    out = Path(args.out)
    with _progress(1, "faults", True, "episodes") as prog:
        task = prog.add_task("faults", total=1)
        from v2x_mass.tools import cluster
        try:
            rows = faults.sweep(axes, shield, policy, args.episodes, args.seed, args.workers,
                                out, lambda done, total: prog.update(task, completed=done,
                                                                     total=total),
                                profile, args.cluster, insider_text)
        except cluster.ClusterError as e:
            raise CliError(str(e)) from None
    checks = []
    cells = faults.cells_of(axes, profile, insider_text)     # the rows' cells, in order
    for r, cell in list(zip(rows, cells))[: args.distributed]:
        import msgspec
        config = msgspec.structs.replace(cell["config"], shield=shield)
        seeds = [args.seed + k for k in range(args.episodes)]
        doc = rt.local_run(config, policy, seeds, processes=2, secure=False)
        same = [e["digest"] for e in doc["episodes"]] == r["digests"]
        checks.append({"faults": r["faults"], "digests_equal": same})
    if checks:
        (out / "distributed.json").write_text(json.dumps(checks, indent=1))
        if not all(c["digests_equal"] for c in checks):
            raise CliError(f"distributed spot check differs from in-process: {checks}")
    names = ("results.csv", "results.json", "summary.md", "heatmap.png", "curves.png",
             "distributed.json")
    files = [str(out / n) for n in names if (out / n).exists()] + [str(out / "cells") + "/"]
    if args.json:
        print(json.dumps({"out": str(out), "cells": len(rows), "distributed": checks,
                          "files": files}))
    else:
        print((out / "summary.md").read_text())
        print(f"wrote {', '.join(files)}")
    return 0
