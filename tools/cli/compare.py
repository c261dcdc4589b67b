"""`v2x-mass compare`: two shields on the same seeds, paired differences."""

from __future__ import annotations

import json

from v2x_mass.tools.cli.common import _add_awareness_args, _positive
from v2x_mass.tools.cli.options import _check_insiders, _config, _resolve_policy
from v2x_mass.tools.cli.report import _progress, in_words
from v2x_mass.tools.exits import CliError


def add_parser(sub, name: str) -> None:
    cp = sub.add_parser(name, help="two shields on the same seeds: paired differences",
                        description="Run shield A and shield B on the same seeds (same scene, "
                        "policy stream and faults) in-process; report each side's speed, merging, "
                        "safety figures and shield counters, and the paired differences B - A "
                        "with their standard errors.")
    cp.add_argument("--a", default="hss", help="the baseline shield (default hss)")
    cp.add_argument("--b", default="mass", help="the compared shield (default mass)")
    cp.add_argument("--policy", default="rule",
                    help="idle | random | rule | best | a controller name | PATH.npz")
    cp.add_argument("--episodes", type=_positive, default=100)
    cp.add_argument("--seed", type=int, default=9100)
    _add_awareness_args(cp)
    cp.add_argument("--workers", type=_positive, default=2)
    cp.add_argument("--json", action="store_true")


def main(args) -> int:
    from v2x_mass.tools.compare import compare

    for sh in (args.a, args.b):
        if sh not in ("none", "hss", "mass"):
            raise CliError(f"compare takes the shields none, hss and mass, got {sh!r}")
    args.traffic, args.mixed, args.shield = "dense", False, args.a
    config = _config(args)            # validates --faults, --sensing-range and --insider
    args.policy = _resolve_policy(args.policy, config)
    _check_insiders(config, args.seed, args.episodes)
    seeds = [args.seed + k for k in range(args.episodes)]
    with _progress(2 * len(seeds), "compare", True, "episodes") as prog:
        task = prog.add_task("compare", total=2 * len(seeds))
        doc = compare(args.a, args.b, args.policy, seeds, config.faults,
                      config.sensing_range, workers=args.workers,
                      progress=lambda: prog.advance(task), profile=config.profile,
                      insider=config.insider)
    if args.json:
        print(json.dumps(doc))
        return 0
    for sh, r in doc["shields"].items():
        print(f"{sh:>5}: speed {r['mean_speed_mps']:.2f} m/s, merging {r['merge_percent']:.1f} %, "
              f"collisions {r['collisions']}, min headway/tick {r['min_headway_tick_s']:.3f} s, "
              f"min barrier {r['min_barrier_m']:.2f} m, misbehaviour reports "
              f"{r['misbehaviour_reports']}; counters: {in_words(r['counters'])}")
    for k, d in doc["paired_b_minus_a"].items():
        se = "" if d["se"] is None else f" ± {d['se']:.3f}"
        print(f"{args.b} - {args.a} {k}: {d['mean']:+.3f}{se} (paired over {len(seeds)} seeds)")
    return 0
