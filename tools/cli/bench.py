"""`v2x-mass bench WHAT`: the benchmarks (speed is measured here, never in tests)."""

from __future__ import annotations

import json
import sys

from v2x_mass.tools.cli.common import _Parser, _add_profile_arg, _positive, _seed_list
from v2x_mass.tools.cli.options import _config, _profile, _resolve_policy
from v2x_mass.tools.cli.report import print_fields
from v2x_mass.tools.exits import EXIT_DIFFERENT, CliError
from v2x_mass.config import parse_faults


def add_parser(sub, name: str) -> None:
    bench = sub.add_parser(name, help="benchmarks (medians, p99s)",
                           description="Benchmarks. Speed is measured here, never in tests.")
    bsub = bench.add_subparsers(dest="bench", metavar="WHAT", parser_class=_Parser)
    bs = bsub.add_parser("sim", help="decision steps per second, dense traffic, one process")
    bs.add_argument("--shield", default="none", help="none | hss | mass | cs (default none)")
    bs.add_argument("--policy", default="idle", help="idle | random (default idle)")
    bs.add_argument("--episodes", type=_positive, default=10)
    bs.add_argument("--batch", type=_positive, default=1, metavar="B",
                    help="also run the same episodes batched, B at a time, and report both and "
                         "their ratio (default 1: the scalar runner only)")
    _add_profile_arg(bs)
    bs.add_argument("--json", action="store_true")
    bt = bsub.add_parser("train", help="training throughput and the projected 20,000-episode time",
                         description="A throwaway MAPPO run (a temporary folder): decision steps "
                         "per second in rollouts, updates per second, the share of time in "
                         "rollouts, and the projected wall time of a 20,000-episode run with its "
                         "evaluations (the paper's budget).")
    bt.add_argument("--controller", default="marl-mass", help="the controller to train")
    bt.add_argument("--updates", type=_positive, default=3,
                    help="updates to time (4 episodes each)")
    bt.add_argument("--episodes-target", type=_positive, default=20_000,
                    help="the run length to project")
    _add_profile_arg(bt)
    bt.add_argument("--workers", type=_positive, default=2,
                    help="rollout workers of the scalar baseline, and the processes the "
                         "10-run lockstep is dealt over (as train does; default 2)")
    bt.add_argument("--batch", type=_positive, default=32, metavar="B",
                    help="episodes at a time of the batched run measured beside the baseline "
                         "(1: the baseline only; default 32)")
    bt.add_argument("--json", action="store_true")
    br = bsub.add_parser("runtime", help="11 agents: real-time tick latency, lockstep episode time",
                         description="11 agents over loopback Zenoh. Real-time tick latency "
                         "(tick start -> every safe input published; -> every command in at the "
                         "world) with the agents in 1, 2 and 11 processes, plain, signed and "
                         "signed with the router's access rules; lockstep episode time against "
                         "the in-process runner, and tick latency per topology depth; the "
                         "relay-chain probe (a token through 11 processes) in the same run, and "
                         "the figures as ratios to it; concurrent runs on one router. Set "
                         "V2X_MASS_PROFILE=DIR to have every agent process write a cProfile "
                         "(DIR/agent-<first vehicle>.prof).")
    br.add_argument("--episodes", type=_positive, default=3,
                    help="real-time episodes per 1- and 2-process layout (default 3)")
    br.add_argument("--concurrent", default="1,2,4,8", metavar="N,N,...",
                    help="numbers of lockstep runs at once on one shared router (2 agent "
                         "processes each); '' skips them (default 1,2,4,8)")
    br.add_argument("--json", action="store_true")
    bc = bsub.add_parser("scale", help="the corridor as the fleet grows: per-vehicle cost, "
                         "V2V load per vehicle", description="In-process: decision steps per "
                         "second and time per vehicle-tick on corridor:N for each N (random "
                         "policy, MASS, invariants on), and the per-vehicle cost ratio of the "
                         "largest N to the one before. Distributed: one lockstep episode of "
                         "--distributed CAVs in --processes agent processes (signed, access "
                         "rules on): the States each vehicle heard per tick (mean, max) against "
                         "N - 1, and its digest against in-process.")
    bc.add_argument("--sizes", default="11,100,1000", metavar="N,N,...",
                    help="corridor sizes in CAVs (default 11,100,1000)")
    bc.add_argument("--faults", default="range=300m", metavar="SPEC",
                    help="the channel (default range=300m)")
    bc.add_argument("--episodes", type=_positive, default=None,
                    help="episodes per size (default 5 / 2 / 1 for N <= 11 / <= 100 / more)")
    bc.add_argument("--distributed", type=int, default=100, metavar="N",
                    help="CAVs of the distributed episode; 0 skips it (default 100)")
    bc.add_argument("--processes", type=_positive, default=10,
                    help="agent processes of the distributed episode (default 10)")
    bc.add_argument("--json", action="store_true")
    bm = bsub.add_parser("misbehaviour", help="every insider attack: detection and the promise",
                         description="In-process MASS episodes (random policy, perfect channel) "
                         "for every insider attack x --seeds x 3 liar positions, with sensing on "
                         "and V2V-only: detection rate, first report tick, collisions, the "
                         "honest CAVs' min headway per tick and min barrier, observer "
                         "mismatches; then --honest honest episodes on drop=0.3,latency=40ms "
                         "counting false positives. With --distributed: every attack, transport "
                         "ones included, as the only insider of a live `run` (one agent process "
                         "per CAV, signed, access-controlled; the liar a real agent process): "
                         "exit code, why degraded, the promise's figures, what exposed it, and "
                         "whether its digest is simulate's (exit 1 if not).")
    bm.add_argument("--seeds", default="0-9", metavar="LIST",
                    help="episode seeds, e.g. 0-9 or 0,5 (default 0-9)")
    bm.add_argument("--honest", type=_positive, default=200,
                    help="honest episodes for the false positives (default 200)")
    bm.add_argument("--workers", type=_positive, default=2)
    bm.add_argument("--distributed", action="store_true",
                    help="live distributed runs instead, one per attack, seed --seed, liar "
                         "vehicle --liar (~20-35 s a run here; 17 runs)")
    bm.add_argument("--seed", type=int, default=0, help="--distributed: the seed (default 0)")
    bm.add_argument("--liar", type=int, default=3,
                    help="--distributed: the insider's vehicle id (default 3)")
    bm.add_argument("--attacks", default="", metavar="LIST",
                    help="--distributed: only these attacks, comma-separated (default: all)")
    bm.add_argument("--json", action="store_true")
    bk = bsub.add_parser("seek", help="seek latency in a long MCAP recording")
    bk.add_argument("--hours", type=float, default=1.0)
    bk.add_argument("--json", action="store_true")
    bb = bsub.add_parser("batch", help="the batched simulator against the scalar runner: equal "
                         "episodes and the speed ratio",
                         description="Runs the same dense episodes with the scalar runner and "
                         "batched, for every profile, shield (none, hss, mass) and policy "
                         "(random, rule), and reports how many are equal in every metric (digest "
                         "included), the fields that differ, and both wall times. Exit 1 if any "
                         "differs.")
    bb.add_argument("--seeds", type=_positive, default=200,
                    help="episodes per (shield, policy), seeds 1000.. (default 200)")
    bb.add_argument("--batch", type=_positive, default=32, metavar="B",
                    help="episodes at a time (default 32)")
    bb.add_argument("--policies", default="random,rule",
                    help="comma-separated policies (default random,rule; e.g. best)")
    bb.add_argument("--shields", default="none,hss,mass", metavar="LIST",
                    help="comma-separated shields (default none,hss,mass)")
    bb.add_argument("--profiles", default="provable", metavar="LIST",
                    help="comma-separated shield profiles (default provable; e.g. "
                    "provable,paper)")
    bb.add_argument("--json", action="store_true")
    bh = bsub.add_parser("shield", help="latency of one shield call (constraints + solve)")
    bh.add_argument("--calls", type=_positive, default=100_000)
    bh.add_argument("--json", action="store_true")
    bm = bsub.add_parser("mutants", help="share of planted safety-core bugs the fast tests kill",
                         description="Applies each curated mutant (one source edit in "
                         "v2x_mass/shield.py, vehicle.py, topology.py or channel.py) to a copy of "
                         "the tree and runs the fast tests against it; reports the killed share "
                         "overall, per module and for the safety core (shield, vehicle).")
    bm.add_argument("--only", nargs="+", metavar="NAME",
                    help="run only these mutants (default: all; names in tools/mutants.py)")
    bm.add_argument("--json", action="store_true", help="one JSON document on stdout")


def _profiles(text: str) -> tuple:
    """`--profiles`: each parsed (one line and exit 2 for a bad one)."""
    from v2x_mass.config import Profile
    from v2x_mass.paper_shield import ProfileError
    try:
        return tuple(Profile(p) for p in text.split(",") if p) or (Profile(),)
    except ProfileError as e:
        raise CliError(f"--profiles: {e}") from None


def main(args) -> int:
    from v2x_mass.tools import bench

    if args.bench == "sim":
        args.traffic, args.mixed = "dense", False
        config = _config(args)
        args.policy = _resolve_policy(args.policy, config)
        result = bench.bench_sim(config, args.policy, args.episodes, args.batch)
    elif args.bench == "batch":
        from v2x_mass.simulator.batch.episodes import SHIELDS
        shields = tuple(s for s in args.shields.split(",") if s)
        bad = [s for s in shields if s not in SHIELDS]
        if bad or not shields:
            raise CliError(f"--shields: {','.join(bad) or '(none given)'} (choose from "
                           f"{', '.join(SHIELDS)})")
        result = bench.bench_batch(args.seeds, args.batch, shields=shields,
                                   policies=tuple(p for p in args.policies.split(",") if p),
                                   profiles=_profiles(args.profiles),
                                   progress=lambda r: print(
                                       f"{r['profile']}/{r['shield']}/{r['policy']}: {r['equal']}/"
                                       f"{r['episodes']} equal, x{r['batched_over_scalar']:.1f}",
                                       file=sys.stderr, flush=True))
    elif args.bench == "shield":
        result = bench.bench_shield(args.calls)
    elif args.bench == "train":
        from v2x_mass.simulator import controllers
        try:
            controllers.get(args.controller)
        except ValueError as e:
            raise CliError(str(e)) from None
        result = bench.bench_train(args.controller, args.updates, _profile(args),
                                   args.episodes_target, args.workers, args.batch)
    elif args.bench == "seek":
        result = bench.bench_seek(args.hours)
    elif args.bench == "misbehaviour" and args.distributed:
        from v2x_mass import insider
        from v2x_mass.tools.misbehaviour import bench_distributed
        names = [a.strip() for a in args.attacks.split(",") if a.strip()] or None
        bad = [a for a in names or () if a not in insider.ATTACKS]
        if bad:
            raise CliError(f"--attacks: unknown {', '.join(bad)}; choose from "
                           f"{', '.join(insider.ATTACKS)}")
        result = bench_distributed(args.seed, args.liar, progress=lambda done, total: print(
            f"misbehaviour runs: {done}/{total}", file=sys.stderr, flush=True), attacks=names)
    elif args.bench == "misbehaviour":
        from v2x_mass.tools.misbehaviour import bench_misbehaviour
        result = bench_misbehaviour(
            _seed_list(args.seeds), args.honest, args.workers,
            progress=lambda done, total: print(f"misbehaviour episodes: {done}/{total}",
                                               file=sys.stderr, flush=True)
            if done % 20 == 0 or done == total else None)
    elif args.bench == "scale":
        from v2x_mass.simulator.scenario import ScenarioError, corridor_cavs
        sizes = _counts(args.sizes, "--sizes", 10 ** 6)
        try:
            parse_faults(args.faults)
            for n in sizes + ((args.distributed,) if args.distributed else ()):
                corridor_cavs(f"corridor:{n}")
        except (ValueError, ScenarioError) as e:
            raise CliError(str(e)) from None
        if args.distributed < 0:
            raise CliError("--distributed must be 0 (skip) or a number of CAVs")
        result = bench.bench_scale(sizes, args.faults, args.episodes, args.distributed,
                                   args.processes,
                                   progress=lambda s: print(s, file=sys.stderr, flush=True))
    elif args.bench == "runtime":
        result = bench.bench_runtime(args.episodes, concurrent=_counts(args.concurrent))
    elif args.bench == "mutants":
        from v2x_mass.tools import mutants

        def show(r):
            state = "killed by " + str(r["killed_by"]) if r["killed"] else "SURVIVED"
            print(f"{r['mutant']:>32}: {state} ({r['seconds']} s)", file=sys.stderr, flush=True)
        try:
            result = mutants.bench_mutants(args.only, show)
        except mutants.MutantError as e:
            raise CliError(str(e)) from None
    else:
        raise CliError("v2x-mass bench: choose what to benchmark: sim | batch | shield | train | "
                       "runtime | scale | seek | misbehaviour | mutants")
    if args.json:
        print(json.dumps(result))
    elif args.bench == "misbehaviour" and args.distributed:
        for r in result["attacks"]:     # a line per attack
            print(f"{r['attack']:>14}: exit {r['exit']}, collisions {r['collisions']}, min "
                  f"headway/tick {r['min_headway_tick_s']:.3f} s, min barrier "
                  f"{r['min_barrier_m']:.2f} m; " + ("; ".join(r["degraded"]) or "not degraded")
                  + ("; digest as simulate" if r["digest_equals_simulate"]
                     else "; DIGEST DIFFERS FROM SIMULATE")
                  + ("; digest as honest" if r["digest_equals_honest"] else ""))
    else:
        print_fields(result)
    if args.bench == "batch" and not result["all_equal"]:
        return EXIT_DIFFERENT           # the batched simulator differs from the scalar one
    if args.bench == "misbehaviour" and args.distributed and not all(
            r["digest_equals_simulate"] for r in result["attacks"]):
        return EXIT_DIFFERENT           # a live run differs from the in-process one
    return 0


def _counts(text: str, flag: str = "--concurrent", top: int = 16) -> tuple[int, ...]:
    """'1,2,4,8' -> (1, 2, 4, 8); '' -> ()."""
    try:
        out = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise CliError(f"bad {flag} {text!r}: give e.g. 1,2,4,8") from None
    if any(not 1 <= n <= top for n in out):
        raise CliError(f"{flag} {text!r}: each count from 1 to {top}")
    return out
