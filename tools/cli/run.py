"""`v2x-mass run`, `world`, `spawn`, `router`: the distributed runtime, on one host or
several."""

from __future__ import annotations

from v2x_mass.tools.cli.common import (command_group, _add_degraded_arg, _add_keys_args, _add_live_arg, _add_world_args,
                              _positive, _seconds, _vehicles)
from v2x_mass.tools.cli.options import _access, _check_insiders, _config, _live, _resolve_policy, _what
from v2x_mass.tools.cli.report import _emit, _exit_code, _progress, degradations
from v2x_mass.tools.exits import CliError, run_async


def _add_run(sub) -> None:
    run = sub.add_parser("run", help="the distributed runtime: one process per CAV over Zenoh",
                         description=(
        "Run episodes with every CAV as its own asyncio agent process, exchanging State, "
        "SafeInput and GParam over Zenoh on loopback, the world in this process (lockstep: "
        "reproducible, bit-identical to `simulate`)."))
    _add_world_args(run, policy="best")
    run.add_argument("--episodes", type=_positive, default=1)
    run.add_argument("--seed", type=int, default=0)
    run.add_argument("--mode", default="lockstep",
                     help="lockstep (virtual time, reproducible; default) | realtime (wall-clock "
                          "15 Hz, wall deadlines, the channel really delays)")
    group = run.add_mutually_exclusive_group()
    group.add_argument("--processes", type=_positive, help="agent processes (default: one per CAV)")
    group.add_argument("--agents-per-process", type=_positive, metavar="K")
    run.add_argument("--routers", type=int, default=0, metavar="K",
                     help="relay routers besides the world's, each serving a stretch of the road "
                          "(the agent processes in contiguous blocks of vehicles, so along a "
                          "corridor, connect to their stretch's); default 0")
    run.add_argument("--router-topology", default="star", metavar="star|line",
                     help="star: every relay connects to the world's router; line: each to the "
                          "previous stretch's (the first to the world's); default star")
    run.add_argument("--timeout", type=_seconds, default=10.0, help="seconds before a missing "
                     "message is a transport fault (default 10)")
    run.add_argument("--json", action="store_true")
    _add_degraded_arg(run)
    run.add_argument("--record", metavar="FILE.mcap", help="record every message of the run (MCAP)")
    _add_live_arg(run)
    run.add_argument("--insecure", action="store_true",
                     help="no authentication: an open router and unsigned V2V messages "
                          "(default: fresh keys for the run; the router admits only the run's "
                          "identities, each agent process publishing only its own vehicles' "
                          "keys, and every V2V message signed, ECDSA P-256)")


def _add_spawn(sub) -> None:
    sp = sub.add_parser("spawn", help="start agents only (for runs that span hosts)",
                        description="Start agent processes for some vehicles of a run.")
    sp.add_argument("--run", required=True, help="run id (the world's)")
    sp.add_argument("--connect", action="append", required=True, metavar="ENDPOINT",
                    help="e.g. tcp/127.0.0.1:7447, or tls/HOST:PORT (mutual TLS) (repeatable)")
    sp.add_argument("--vehicles", required=True, help="vehicle ids, e.g. 0,1,2 or 0-5")
    sp.add_argument("--timeout", type=_seconds, default=10.0,
                    help="seconds before a missing message is a transport fault (default 10)")
    _add_keys_args(sp, "the agents log in as their process's identity (identity-agent-<first "
                       "vehicle>.json) and sign V2V with their vehicles' keys")


def _add_world(sub) -> None:
    wd = sub.add_parser("world", help="start the world only (for runs that span hosts)",
                        description="Serve the world of a run and wait for its agents.")
    _add_world_args(wd, policy="best")
    wd.add_argument("--run", required=True)
    wd.add_argument("--listen", action="append", required=True, metavar="ENDPOINT")
    wd.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    wd.add_argument("--vehicles", required=True, help="vehicle ids the agents host, e.g. 0-10")
    wd.add_argument("--episodes", type=_positive, default=1)
    wd.add_argument("--seed", type=int, default=0)
    _add_keys_args(wd, "the world's router admits only the run's identities (access.json, "
                       "zenoh-users.txt) and takes commands only for each agent process's own "
                       "vehicles")
    wd.add_argument("--timeout", type=_seconds, default=10.0,
                    help="seconds before a missing message is a transport fault (default 10)")
    _add_live_arg(wd)
    _add_degraded_arg(wd)
    wd.add_argument("--json", action="store_true")


def _add_router(sub) -> None:
    rt = sub.add_parser("router", help="a Zenoh router for one host of a multi-host run",
                        description="Route a run's traffic on this host; connect routers of "
                                    "several hosts to each other. Stops on SIGINT/SIGTERM.")
    rt.add_argument("--listen", action="append", required=True, metavar="ENDPOINT")
    rt.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    _add_keys_args(rt, "the router admits only the run's identities (access.json, "
                       "zenoh-users.txt) and logs in to the routers it connects to as the relay "
                       "router (identity-router.json)")


def cmd_run(args) -> int:
    from v2x_mass.tools import run as rt

    if args.mode not in ("lockstep", "realtime"):
        raise CliError(f"unknown --mode {args.mode!r}; choose lockstep or realtime")
    config = _config(args)
    if config.shield == "cs":
        raise CliError("--shield cs is a centralised supervisor; use it with `simulate`")
    if not 0 <= args.routers <= 16:
        raise CliError(f"--routers {args.routers}: from 0 to 16 relay routers")
    if args.router_topology not in rt.ROUTER_TOPOLOGIES:
        raise CliError(f"unknown --router-topology {args.router_topology!r}; choose star or line")
    args.policy = _resolve_policy(args.policy, config)
    from v2x_mass.dynamics import TICKS_PER_EPISODE

    seeds = [args.seed + k for k in range(args.episodes)]
    _check_insiders(config, args.seed, args.episodes)
    total = len(seeds) * TICKS_PER_EPISODE
    episodes_done = [0]

    def episode_done():          # an episode that ended early (a crash) still counts whole
        episodes_done[0] += 1
        prog.update(task, completed=episodes_done[0] * TICKS_PER_EPISODE)
    with _progress(total, "run", True, "ticks") as prog:
        task = prog.add_task("run", total=total)
        doc = rt.local_run(config, args.policy, seeds, args.processes, args.agents_per_process,
                           timeout_s=args.timeout, secure=not args.insecure,
                           realtime=args.mode == "realtime", record=args.record,
                           progress=episode_done, tick_progress=lambda: prog.advance(task),
                           live=_live(args), routers=args.routers,
                           router_topology=args.router_topology)
    rtm = doc["runtime"]
    rtm["degraded"] = degradations(rtm)
    doc["files"] = [args.record] if args.record else []
    _emit(doc, args, f"run {_what(args)} mode={args.mode} agents={rtm['agents']} "
                     f"processes={rtm['processes']}")
    if args.record and not args.json:
        print(f"wrote {args.record} (every message of the run; `v2x-mass inspect` it)")
    return _exit_code(rtm, args)


def cmd_world(args) -> int:
    from v2x_mass.tools import run as rt

    config = _config(args)
    args.policy = _resolve_policy(args.policy, config)
    seeds = [args.seed + k for k in range(args.episodes)]
    access = _access(args)
    doc = run_async(rt.world_main(config, args.policy, seeds, args.run, args.listen,
                                  args.connect, _vehicles(args.vehicles), args.timeout,
                                  live=_live(args), access=access))
    doc["runtime"]["degraded"] = degradations(doc["runtime"])
    _emit(doc, args, f"world run={args.run}")
    return _exit_code(doc["runtime"], args)


def cmd_spawn(args) -> int:
    from v2x_mass.tools import run as rt

    return rt.agent_process(args.run, _vehicles(args.vehicles), args.connect, args.timeout,
                            args.keys)


def cmd_router(args) -> int:
    from v2x_mass.tools import run as rt
    access = None
    if args.keys:
        from v2x_mass import access as acc
        import dataclasses
        access = dataclasses.replace(acc.load_access(args.keys), relay=True)
        access.router_identity()           # present: fail here, in one line
    run_async(rt.router_main(args.listen, args.connect, access))
    return 0


# command -> (its parser, its main)
add_parser, main = command_group({
    "run": (_add_run, cmd_run),
    "spawn": (_add_spawn, cmd_spawn),
    "world": (_add_world, cmd_world),
    "router": (_add_router, cmd_router),
})
