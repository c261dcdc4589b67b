"""`v2x-mass`: the command line. Every failure is one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

from tools.exits import EXIT_DEGRADED, EXIT_LOST, EXIT_PROMISE_BROKEN, CliError, guarded


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump; main prefixes "v2x-mass: error:"
        command = self.prog.removeprefix("v2x-mass").strip()
        raise CliError(f"{command}: {message}" if command else message)


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return v


def _seconds(text: str) -> float:
    """A positive number of seconds."""
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number of seconds: {text!r}") from None
    if not v > 0 or v != v or v == float("inf"):
        raise argparse.ArgumentTypeError(f"must be a positive number of seconds, got {text}")
    return v


def _add_world_args(p: argparse.ArgumentParser, policy: str = "random") -> None:
    p.add_argument("--traffic", default="dense",
                   help="light | moderate | dense (7-11 CAVs, the paper's setting) | corridor[:N] "
                        "(N CAVs, default 100, on merge zones 1,420 m apart; pure CAV); "
                        "default dense")
    p.add_argument("--shield", default="mass", help="none | hss | mass | cs; default mass")
    p.add_argument("--policy", default=policy,
                   help="idle | random | rule | best (the best bundled) | a controller name "
                        f"(marl-mass, ...) | PATH.npz (a trained actor); default {policy}")
    p.add_argument("--mixed", action="store_true", help="keep HDVs (IDM) instead of all-CAV traffic")
    _add_awareness_args(p)


def _add_live_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--live", nargs="?", const="8765", default=None, metavar="[HOST:]PORT",
                   help="serve the run to Foxglove as it happens (WebSocket, foxglove-sdk): "
                        "open Foxglove, connect to ws://HOST:PORT; /scene (vehicles, topology "
                        "arrows), /vehicle/<id>/shield and /messages, and every message on its "
                        "key as `export` writes it; HOST defaults to 127.0.0.1, PORT to 8765")


def _add_keys_args(p: argparse.ArgumentParser, what: str) -> None:
    """--keys DIR or --insecure, one of them required: a run's router admits only its
    identities, and an open one must be asked for."""
    g = p.add_mutually_exclusive_group(required=True)
    g.add_argument("--keys", default=None, metavar="DIR",
                   help=f"the run's key folder from `v2x-mass keys create`: {what}")
    g.add_argument("--insecure", action="store_true",
                   help="no authentication: an open Zenoh session (anyone on the network may "
                        "publish as anyone) and unsigned messages; for experiments")


def _add_degraded_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--allow-degraded", action="store_true",
                   help="exit 0 even if the run was degraded (vehicles without commands, "
                        "transport faults, late commands or tick starts, rejected messages, an "
                        "agent process that died); by default such a run says what happened "
                        "and exits 3")


def _live(args) -> tuple[str, int] | None:
    if getattr(args, "live", None) is None:
        return None
    from tools.live import parse_live
    try:
        return parse_live(args.live)
    except ValueError as e:
        raise CliError(str(e)) from None


def _add_cluster_arg(p: argparse.ArgumentParser, what: str) -> None:
    p.add_argument("--cluster", default=None, metavar="ADDRESS",
                   help="run on a Ray cluster (pip install -e \".[cluster]\"): auto (the one "
                        "`ray start` made), local (a Ray started here), HOST:PORT or "
                        f"ray://HOST:10001; {what}; results equal the local ones; default: local "
                        "processes (--workers)")


def _add_profile_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument("--profile", default="provable",
                   help="the shields' formulation: provable (ours: braking barrier, the promise "
                        "of no collision and headway >= 0.5 s at every tick) | paper (the "
                        "paper-time HSS/MASS of the authors' code, whole: no braking barrier, "
                        "NO promise; paper:standstill-trap=off,unshielded-ticks=0 switches "
                        "those paper-time behaviours off); default provable")


def _profile(args) -> str:
    from v2x_mass.paper_shield import ProfileError, parse_profile
    prof = getattr(args, "profile", "provable")
    try:
        parse_profile(prof)
    except ProfileError as e:
        raise CliError(str(e)) from None
    return prof


def _add_awareness_args(p: argparse.ArgumentParser) -> None:
    """What a CAV can know: its sensors' range and the V2V channel (shield and policy alike);
    and which shields it runs (--profile)."""
    from v2x_mass.observation import PERCEPTION_M
    _add_profile_arg(p)
    p.add_argument("--faults", default="", metavar="SPEC",
                   help="V2V fault spec, e.g. 'drop=0.2,latency=10ms,jitter=5ms' or 'ge=0.05:0.5' "
                        "(grammar: python -c 'import v2x_mass.channel as c; help(c)')")
    p.add_argument("--sensing-range", type=float, default=PERCEPTION_M, metavar="M",
                   help=f"onboard sensor range in m (default {PERCEPTION_M:g}); 0 = V2V-only "
                        "awareness (the policy's observation and the shield both see only what "
                        "the CAV sensed or heard)")
    p.add_argument("--insider", default="", metavar="SPEC",
                   help="one or more insiders: CAVs with valid keys that lie, 'V:ATTACK[=ARG]' "
                        "joined by ';' (e.g. '3:next-speed=100', '2:announce-accel'); attacks: "
                        "const-pos, pos-offset, random-pos, const-speed, speed-offset, "
                        "random-speed, eventual-stop, data-replay, next-speed, announce-accel, "
                        "speed-cap, gparam (what each does: python -c 'import v2x_mass.insider "
                        "as i; help(i)'); simulate only for now; default none")


INSIDER_COMMANDS = ("simulate",)      # the commands that take --insider


def _insider(args) -> tuple:
    """The parsed --insider attacks (empty: none); one line and exit 2 when malformed."""
    from v2x_mass import insider
    text = getattr(args, "insider", "") or ""
    if text and args.command not in INSIDER_COMMANDS:
        raise CliError(f"--insider is not supported by {args.command} yet "
                       f"(only by {', '.join(INSIDER_COMMANDS)})")
    try:
        return insider.parse(text)
    except insider.InsiderError as e:
        raise CliError(str(e)) from None


def _awareness(args):
    """(FaultSpec, sensing range [m]) from --faults and --sensing-range, validated."""
    from v2x_mass import channel
    from v2x_mass.observation import PERCEPTION_M
    _insider(args)          # refused by the commands that do not take it
    try:
        faults = channel.parse(getattr(args, "faults", ""))
    except channel.FaultSpecError as e:
        raise CliError(f"bad --faults: {e}") from None
    rng = getattr(args, "sensing_range", PERCEPTION_M)
    if not rng >= 0:
        raise CliError(f"--sensing-range must be >= 0, got {rng}")
    return faults, rng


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

    sim = sub.add_parser("simulate", help="run episodes in one process and print their metrics",
                         description="Run episodes in-process; episode i uses seed S+i.")
    _add_world_args(sim, policy="best")
    sim.add_argument("--episodes", type=_positive, default=1, help="number of episodes (default 1)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    sim.add_argument("--json", action="store_true", help="one JSON document on stdout")
    sim.add_argument("--video", metavar="FILE", help="render the first episode to FILE.mp4|.gif")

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

    rc = sub.add_parser("record", help="record a run's messages to MCAP (a Zenoh subscriber)",
                        description="Subscribe to v2x/<run>/** and write MCAP until the world "
                                    "shuts down or SIGINT.")
    rc.add_argument("--run", required=True)
    rc.add_argument("--connect", action="append", required=True, metavar="ENDPOINT")
    _add_keys_args(rc, "the recorder logs in as the run's read-only identity "
                       "(identity-recorder.json)")
    rc.add_argument("file", help="the MCAP file to write")

    rp = sub.add_parser("replay", help="re-publish a recording, or verify it bit for bit",
                        description="Re-publish a recording onto Zenoh (exact bytes), or with "
                                    "--verify re-simulate it from its recorded settings and "
                                    "compare every V2V message bit for bit.")
    rp.add_argument("file", help="an MCAP recording (`record` or `run --record`)")
    rp.add_argument("--verify", action="store_true")
    rp.add_argument("--rate", type=_rate, default=1.0,
                    help="1 = recorded pace, 0 = as fast as possible, else 0.001 to 1000 "
                         "(default 1)")
    rp.add_argument("--from", dest="t_from", type=int, default=None, metavar="TICK")
    rp.add_argument("--to", dest="t_to", type=int, default=None, metavar="TICK")
    rp.add_argument("--only", default=None, help="a message kind (state, ...) or a vehicle id")
    rp.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                    help="Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447 (repeatable)")
    rp.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    rp.add_argument("--json", action="store_true")

    ip = sub.add_parser("inspect", help="summarise a recording: counts, drops, events")
    ip.add_argument("file", help="an MCAP recording")
    ip.add_argument("--json", action="store_true")

    ex = sub.add_parser("export", help="a JSON-encoded copy of a recording (for Foxglove)")
    ex.add_argument("file", help="an MCAP recording (msgpack messages)")
    ex.add_argument("out", help="the JSON-encoded MCAP copy to write")

    df = sub.add_parser("diff", help="the first divergent message of two recordings")
    df.add_argument("a", help="the first MCAP recording")
    df.add_argument("b", help="the second MCAP recording (exit 1 if they differ)")
    df.add_argument("--json", action="store_true")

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

    ks = sub.add_parser("keys", help="create and inspect run keys and vehicle certificates",
                        description="A run authority key signs one certificate per vehicle.")
    ksub = ks.add_subparsers(dest="keys_command", metavar="ACTION", parser_class=_Parser)
    kc = ksub.add_parser("create", help="authority key plus a key and certificate per vehicle")
    kc.add_argument("--out", required=True)
    kc.add_argument("--run", required=True)
    kc.add_argument("--vehicles", required=True, help="e.g. 0-10")
    kc.add_argument("--groups", default=None, metavar="LIST",
                    help="the agent processes' vehicles, e.g. '0-4;5-10' (one Zenoh identity "
                         "per process, allowed to publish only its vehicles' keys; default: one "
                         "process per vehicle)")
    kc.add_argument("--validity", type=_seconds, default=24 * 3600.0,
                    help="certificate validity in seconds (default 86400, one day)")
    kc.add_argument("--force", action="store_true",
                    help="replace an existing authority key in --out (default: refuse)")
    ki = ksub.add_parser("inspect", help="what key or certificate files hold")
    ki.add_argument("files", nargs="+")
    ki.add_argument("--json", action="store_true")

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

    rt = sub.add_parser("router", help="a Zenoh router for one host of a multi-host run",
                        description="Route a run's traffic on this host; connect routers of "
                                    "several hosts to each other. Stops on SIGINT/SIGTERM.")
    rt.add_argument("--listen", action="append", required=True, metavar="ENDPOINT")
    rt.add_argument("--connect", action="append", default=[], metavar="ENDPOINT")
    _add_keys_args(rt, "the router admits only the run's identities (access.json, "
                       "zenoh-users.txt) and logs in to the routers it connects to as the relay "
                       "router (identity-router.json)")

    tr = sub.add_parser("train", help="train a MAPPO lane-change policy (resumable)",
                        description="Train one controller's MAPPO policy; kill it and start it "
                                    "again with the same arguments and it continues.")
    tr.add_argument("--controller", required=True,
                    help="marl-mass | marl-mass-wdr | marl-hss-wcr | marl-hss | marl-cs | unsafe")
    tr.add_argument("--seed", type=int, default=0)
    tr.add_argument("--seeds", default=None, metavar="LIST",
                    help="several runs, one per seed (e.g. 0,2000,2024 or 0-4); with several "
                         "controllers (comma-separated) or seeds --out is their parent folder")
    tr.add_argument("--episodes", type=_positive, default=1200)
    tr.add_argument("--out", default=None, help="run folder (default runs/<controller>-s<seed>)")
    _add_cluster_arg(tr, "several runs: one Ray task per run; one run: its rollouts and "
                         "evaluations as Ray tasks")
    _add_awareness_args(tr)
    tr.add_argument("--workers", type=_positive, default=2,
                    help="processes collecting each update's episodes and the evaluations "
                         "(the trained weights do not depend on it)")
    tr.add_argument("--json", action="store_true")

    ev = sub.add_parser("evaluate", help="evaluate a trained policy (same JSON as simulate)",
                        description="Evaluate an actor: greedy actions by default (--sample "
                                    "samples, as the reference does).")
    ev.add_argument("--controller",
                    help="the controller whose shield to run: marl-mass | marl-mass-wdr | "
                         "marl-hss-wcr | marl-hss | marl-cs | unsafe; without --checkpoint, its "
                         "bundled policy (seed 0). Give --controller, --checkpoint or both")
    ev.add_argument("--checkpoint", help="an actor .npz or a run folder of `train` (its "
                                         "actor-best.npz); default: the bundled policy")
    ev.add_argument("--episodes", type=_positive, default=100)
    ev.add_argument("--seed", type=int, default=0)
    ev.add_argument("--sample", action="store_true", help="sample actions instead of argmax")
    _add_awareness_args(ev)
    ev.add_argument("--workers", type=_positive, default=1,
                    help="processes running the episodes (the metrics do not depend on it)")
    _add_cluster_arg(ev, "one Ray task per episode")
    ev.add_argument("--json", action="store_true")

    tb = sub.add_parser("table", help="the paper's Table from trained runs",
                        description="Evaluate every run folder RUNS/<controller>-s<seed> "
                                    "(100 episodes each, argmax actions unless --sample) and "
                                    "print mean (standard error over seeds) beside the paper's "
                                    "numbers.")
    tb.add_argument("--runs", default=None, help="folder of runs (default: the bundled policies)")
    tb.add_argument("--episodes", type=_positive, default=100)
    tb.add_argument("--sample", action="store_true",
                    help="sample evaluation actions from the policy (as the reference does; "
                         "seeded per episode and vehicle) instead of argmax")
    from simulator.controllers import CHECKPOINTS
    tb.add_argument("--checkpoint", choices=tuple(CHECKPOINTS), default="best",
                    help="which actor of each run: best (the best evaluation score, speed/30 + "
                         "merge/100 - 10 collisions; default), best-reward (the best mean "
                         "evaluation reward, the reference's choice) or last")
    tb.add_argument("--workers", type=_positive, default=2)
    _add_awareness_args(tb)
    _add_cluster_arg(tb, "one Ray task per trained actor")
    tb.add_argument("--json", action="store_true")

    fl = sub.add_parser("faults", help="communication-fault sweeps (in-process, parallel, resumable)",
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
    fl.add_argument("--distributed", type=int, default=0, metavar="K",
                    help="also run the first K cells through real agents and check their digests")
    fl.add_argument("--json", action="store_true")

    cp = sub.add_parser("compare", help="two shields on the same seeds: paired differences",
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

    fz = sub.add_parser("falsify", help="search for counterexamples to the promise (exit 3: found)",
                        description="Differential evolution over adversarial scenarios within the "
                        "promise's assumptions (hard-braking fronts, cut-ins, random lane-change "
                        "policies, V2V loss/latency/bursts (each 0 on half its axis), sensing on or "
                        "V2V-only (then on a perfect channel), one insider attack on half the "
                        "candidates) minimising the robustness over the honest CAVs: the "
                        "smallest braking-barrier margin on ground truth [m], or minus the largest "
                        "announced-vs-applied speed gap [m/s]. Writes OUT/worst-SHIELD.json (the "
                        "scenario), OUT/worst-SHIELD.mcap (replay --verify), evaluations-SHIELD.jsonl "
                        "(resume: rerun the same command). Exit 0: no counterexample; 3: one "
                        "found (robustness < 0); 2: bad input.")
    fz.add_argument("--shield", nargs="+", default=["hss", "mass"],
                    help="shields to falsify (default: hss mass)")
    from simulator.falsify import DIMENSIONS, MIN_BUDGET
    fz.add_argument("--budget", type=_positive, default=1000,
                    help=f"scenarios per shield (default 1000; at least {MIN_BUDGET}, two "
                         f"generations of {2 * DIMENSIONS}): the search runs whole generations, "
                         "so it evaluates up to a generation more")
    fz.add_argument("--seed", type=int, default=0, help="seed of the search (default 0)")
    fz.add_argument("--ticks", type=_positive, default=300,
                    help="ticks per scenario (default 300, a whole episode; 15 ticks = 1 s)")
    fz.add_argument("--workers", type=_positive, default=1,
                    help="worker processes evaluating scenarios (default 1)")
    fz.add_argument("--out", default="runs/falsify", help="output folder (default runs/falsify)")
    fz.add_argument("--scenario", metavar="FILE",
                    help="re-run one scenario file instead of searching (prints its robustness)")
    fz.add_argument("--json", action="store_true", help="one JSON document on stdout")

    bench = sub.add_parser("bench", help="benchmarks (medians, p99s)",
                           description="Benchmarks. Speed is measured here, never in tests.")
    bsub = bench.add_subparsers(dest="bench", metavar="WHAT", parser_class=_Parser)
    bs = bsub.add_parser("sim", help="decision steps per second, dense traffic, one process")
    bs.add_argument("--shield", default="none", help="none | hss | mass | cs (default none)")
    bs.add_argument("--policy", default="idle", help="idle | random (default idle)")
    bs.add_argument("--episodes", type=_positive, default=10)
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
                    help="rollout workers of the measured run (the baseline is 1, same run)")
    bt.add_argument("--json", action="store_true")
    br = bsub.add_parser("runtime", help="11 agents: real-time tick latency, lockstep episode time",
                         description="11 agents over loopback Zenoh. Real-time tick latency "
                         "(tick start -> every safe input published; -> every command in at the "
                         "world) with the agents in 1, 2 and 11 processes, plain, signed and "
                         "signed with the router's access rules; lockstep episode time against "
                         "the in-process runner, and tick latency per topology depth; the "
                         "relay-chain probe (a token through 11 processes) in the same run, and "
                         "the figures as ratios to it; concurrent runs on one router. About 20 s "
                         "of wall time per real-time episode; 10-15 minutes in all. Set "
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
                         "N - 1, and its digest against in-process. ~5 minutes with defaults.")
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
                         "counting false positives. ~1 s per episode per worker.")
    bm.add_argument("--seeds", default="0-9", metavar="LIST",
                    help="episode seeds, e.g. 0-9 or 0,5 (default 0-9)")
    bm.add_argument("--honest", type=_positive, default=200,
                    help="honest episodes for the false positives (default 200)")
    bm.add_argument("--workers", type=_positive, default=2)
    bm.add_argument("--json", action="store_true")
    bk = bsub.add_parser("seek", help="seek latency in a long MCAP recording")
    bk.add_argument("--hours", type=float, default=1.0)
    bk.add_argument("--json", action="store_true")
    bh = bsub.add_parser("shield", help="latency of one shield call (constraints + solve)")
    bh.add_argument("--calls", type=_positive, default=100_000)
    bh.add_argument("--json", action="store_true")
    bm = bsub.add_parser("mutants", help="share of planted safety-core bugs the fast tests kill",
                         description="Applies each curated mutant (one source edit in "
                         "v2x_mass/shield.py, vehicle.py, topology.py or channel.py) to a copy of "
                         "the tree and runs the fast tests against it; reports the killed share "
                         "overall, per module and for the safety core (shield, vehicle). About "
                         "10-40 s per mutant on 2 cores.")
    bm.add_argument("--only", nargs="+", metavar="NAME",
                    help="run only these mutants (default: all; names in tools/mutants.py)")
    bm.add_argument("--json", action="store_true", help="one JSON document on stdout")
    _document(ap)
    return ap


# help for flags that many commands share, by destination; "(default X)" is added from the parser
_COMMON_HELP = {
    "episodes": "number of episodes",
    "seed": "seed of the first episode (episode i uses seed + i)",
    "json": "one JSON document on stdout instead of the table",
    "run": "run id (the world's; every key of the run starts v2x/<run>/)",
    "listen": ("Zenoh endpoint to listen on, e.g. tcp/127.0.0.1:7447, or tls/HOST:PORT for "
               "mutual TLS with the run's certificates (needs --keys) (repeatable)"),
    "connect": ("Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 or tls/HOST:PORT "
                "(repeatable)"),
    "workers": "worker processes",
    "out": "output folder",
    "agents_per_process": "host K agents per process (instead of --processes)",
    "verify": "re-simulate the recording's runs and compare every V2V message bit for bit",
    "t_from": "replay from this tick of each episode",
    "t_to": "replay up to this tick of each episode",
    "shield": "none | hss | mass | cs",
    "policy": "idle | random | rule | best | a controller name | PATH.npz",
    "vehicles": "vehicle ids, e.g. 0,1,2 or 0-5",
}


def _document(parser: argparse.ArgumentParser) -> None:
    """Give every flag of every command a help text that states its default."""
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _document(sub)
            continue
        if not action.option_strings or action.help == argparse.SUPPRESS or \
                action.dest == "help":
            continue
        if action.help is None:
            action.help = _COMMON_HELP.get(action.dest, action.dest.replace("_", " "))
        d = action.default
        unset = d is None or d is False or d is argparse.SUPPRESS or d == []
        if "default" not in action.help and not unset:
            action.help += " (default: empty)" if d == "" else f" (default {d})"
        elif action.required and "required" not in action.help:
            action.help += " (required)"


class _PlainProgress:
    """Progress for a stderr that is not a terminal: a plain line at every tenth of the work
    (and nothing for work of fewer than 10 steps), with rich's add_task/advance/update calls."""

    def __init__(self, label: str):
        self.label, self.total, self.done, self.shown = label, 0, 0, 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return False

    def add_task(self, _description, total: int = 0):
        self.total = total or 0
        return 0

    def update(self, _task, completed: int | None = None, total: int | None = None, **_):
        if total is not None:
            self.total = total
        if completed is not None:
            self.done = completed
        self._say()

    def advance(self, _task, n: int = 1):
        self.done += n
        self._say()

    def _say(self):
        if self.total < 10:
            return
        tenth = min(10, self.done * 10 // self.total)
        if tenth > self.shown:
            self.shown = tenth
            print(f"{self.label}: {self.done}/{self.total} ({tenth * 10} %)", file=sys.stderr,
                  flush=True)


def _progress(total: int, label: str, enabled: bool, unit: str = ""):
    """A rich progress bar on a terminal; plain lines every 10 % otherwise (`enabled` False:
    nothing at all)."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
    from rich.console import Console

    if enabled and not sys.stderr.isatty():
        return _PlainProgress(f"{label} {unit}".strip())
    return Progress(TextColumn(label), BarColumn(),
                    TextColumn("{task.completed}/{task.total} " + unit), TimeRemainingColumn(),
                    console=Console(stderr=True), disable=not enabled, transient=True)


def cmd_simulate(args) -> int:
    from simulator.render import Renderer, write_video
    from v2x_mass.dynamics import TICKS_PER_EPISODE
    from simulator.runner import run_episode
    from simulator.metrics import summarise
    from v2x_mass.policy import make_policy

    config = _config(args)
    _check_insiders(config, args.seed, args.episodes)
    policy = make_policy(args.policy)
    episodes = []
    frames: list = []
    renderer = Renderer() if args.video else None
    total = args.episodes * TICKS_PER_EPISODE
    with _progress(total, "simulate", True, "ticks") as prog:
        task = prog.add_task("simulate", total=total)
        for k in range(args.episodes):
            record = renderer is not None and k == 0

            def hook(ep):
                prog.advance(task)
                if record:
                    frames.append(renderer.frame(ep.world, ep.cores))
            episodes.append(run_episode(args.seed + k, config, policy, hook))
            prog.update(task, completed=(k + 1) * TICKS_PER_EPISODE)   # an episode ended early
    if renderer is not None:
        write_video(args.video, frames)
        renderer.close()
    doc = {"episodes": [e.to_dict() for e in episodes], "summary": summarise(episodes),
           "profile": config.profile, "files": [args.video] if args.video else []}
    if args.json:
        print(json.dumps(doc))
    else:
        _print_table(doc, f"simulate {_what(args)}")
        if args.video:
            print(f"wrote {args.video} ({len(frames)} frames, the first episode)")
    return _simulate_exit(doc["summary"], config)


def _check_insiders(config, seed: int, episodes: int) -> None:
    """Every --insider vehicle is a CAV of every episode to run (one line, exit 2, else)."""
    from simulator.scenario import generate
    for a in config.insider:
        for s in range(seed, seed + episodes):
            if not any(sp.is_cav and sp.id == a.vehicle
                       for sp in generate(config.traffic, s, config.mixed)):
                raise CliError(f"--insider: vehicle {a.vehicle} is no CAV of the episode with "
                               f"seed {s}")


def promise_offered(config) -> bool:
    """The promise holds for the provable profile's shields with sensing on."""
    return (config.shield in ("hss", "mass") and config.profile == "provable"
            and config.sensing_range > 0)


def _simulate_exit(s: dict, config) -> int:
    """0; EXIT_PROMISE_BROKEN when an offered promise broke; EXIT_DEGRADED when a CAV found
    misbehaviour (an insider's lie): each said on stderr."""
    if promise_offered(config) and s.get("episodes") and (
            s["collisions"] or s["min_headway_tick_s"] < 0.5 or s["unexplained_violations"]):
        print(f"v2x-mass: promise broken: {s['collisions']} collisions, min headway/tick "
              f"{s['min_headway_tick_s']:.3f} s, {s['unexplained_violations']} unexplained "
              f"barrier violations (exit {EXIT_PROMISE_BROKEN})", file=sys.stderr)
        return EXIT_PROMISE_BROKEN
    if s.get("misbehaviour_reports"):
        reasons = ", ".join(f"{k} {n}" for k, n in s["misbehaviour_by_reason"].items())
        print(f"v2x-mass: degraded run: {s['misbehaviour_reports']} misbehaviour reports "
              f"({reasons}) (exit {EXIT_DEGRADED})", file=sys.stderr)
        return EXIT_DEGRADED
    return 0


def _what(args) -> str:
    """The title of a result table: what was run."""
    return (f"shield={args.shield} policy={args.policy} traffic={args.traffic} "
            f"faults={args.faults or 'none'} sensing={args.sensing_range:g} m "
            f"profile={args.profile} "
            + (f"insider={args.insider} " if getattr(args, "insider", "") else "")
            + f"seeds={args.seed}..{args.seed + args.episodes - 1}")


def _config(args):
    from simulator.runner import SHIELDS, EpisodeConfig
    from simulator.scenario import ScenarioError, check_traffic

    try:
        check_traffic(args.traffic)
        if args.mixed and args.traffic.startswith("corridor"):
            raise ScenarioError("the corridor is pure CAV traffic (no --mixed)")
    except ScenarioError as e:
        raise CliError(str(e)) from None
    if args.shield not in SHIELDS:
        raise CliError(f"unknown shield {args.shield!r}; choose one of {', '.join(SHIELDS)}")
    faults, rng = _awareness(args)
    return EpisodeConfig(traffic=args.traffic, shield=args.shield, mixed=args.mixed,
                         faults=faults, sensing_range=rng, profile=_profile(args),
                         insider=_insider(args))


def _print_table(doc: dict, title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for col in ("seed", "CAVs", "ramp", "collisions", "min headway s", "min headway/tick s",
                "min barrier m", "speed m/s", "merge %", "ticks"):
        t.add_column(col, justify="right")

    def barrier(v):
        return "-" if v is None else f"{v:.2f}"
    for e in doc["episodes"]:
        t.add_row(str(e["seed"]), str(e["n_cavs"]), str(e["n_ramp_cavs"]), str(e["collisions"]),
                  f"{e['min_headway_s']:.3f}", f"{e['min_headway_tick_s']:.3f}",
                  barrier(e["min_barrier_m"]), f"{e['mean_speed_mps']:.2f}",
                  f"{e['merge_percent']:.1f}", str(e["ticks"]))
    s = doc["summary"]
    t.add_row("all", "", "", str(s["collisions"]), f"{s['min_headway_s']:.3f}",
              f"{s['min_headway_tick_s']:.3f}", barrier(s["min_barrier_m"]),
              f"{s['mean_speed_mps']:.2f}", f"{s['merge_percent']:.1f}", "", style="bold")
    # piped: wide enough that no header is cut (rich assumes 80 columns off a terminal)
    Console(width=None if sys.stdout.isatty() else 160).print(t)
    print("legend: ramp = CAVs that started on the ramp; merge % = of those, the share that "
          "left the ramp lanes; min headway s = at decisions (the paper's metric), /tick = at "
          "every tick (the promise); min barrier m = smallest braking-barrier margin on ground "
          "truth (< 0: broken); all = minima, sums and means over the episodes")
    if s.get("episodes") and doc.get("profile", "provable").startswith("paper"):
        print("promise: not offered (the paper profile's shields have no braking barrier; "
              "collisions and headways below 0.5 s are measured, not excluded)")
    elif s.get("episodes"):
        kept = s["collisions"] == 0 and s["min_headway_tick_s"] >= 0.5
        print(f"promise kept (0 collisions, headway >= 0.5 s at every tick): "
              f"{'yes' if kept else 'NO'}")
        print("invariants: braking barrier broken on "
              f"{s['barrier_violations']} (tick, CAV, front) pairs, gap below tau v + d0 on "
              f"{s['gap_violations']}, announced speed not applied "
              + ("- (no CAV announced a speed)" if s["announce_mismatches"] is None
                 else f"{s['announce_mismatches']} times"))
    if s.get("misbehaviour_reports"):
        print(f"misbehaviour reports: {s['misbehaviour_reports']} ("
              + ", ".join(f"{k} {n}" for k, n in s["misbehaviour_by_reason"].items()) + ")")


def cmd_bench(args) -> int:
    from tools import bench

    if args.bench == "sim":
        args.traffic, args.mixed = "dense", False
        result = bench.bench_sim(_config(args), args.policy, args.episodes)
    elif args.bench == "shield":
        result = bench.bench_shield(args.calls)
    elif args.bench == "train":
        from simulator import controllers
        try:
            controllers.get(args.controller)
        except ValueError as e:
            raise CliError(str(e)) from None
        result = bench.bench_train(args.controller, args.updates, _profile(args),
                                   args.episodes_target, args.workers)
    elif args.bench == "seek":
        result = bench.bench_seek(args.hours)
    elif args.bench == "misbehaviour":
        from tools.misbehaviour import bench_misbehaviour
        result = bench_misbehaviour(
            _seed_list(args.seeds), args.honest, args.workers,
            progress=lambda done, total: print(f"misbehaviour episodes: {done}/{total}",
                                               file=sys.stderr, flush=True)
            if done % 20 == 0 or done == total else None)
    elif args.bench == "scale":
        from v2x_mass import channel
        from simulator.scenario import ScenarioError, corridor_cavs
        sizes = _counts(args.sizes, "--sizes", 10 ** 6)
        try:
            channel.parse(args.faults)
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
        from tools import mutants

        def show(r):
            state = "killed by " + str(r["killed_by"]) if r["killed"] else "SURVIVED"
            print(f"{r['mutant']:>32}: {state} ({r['seconds']} s)", file=sys.stderr, flush=True)
        try:
            result = mutants.bench_mutants(args.only, show)
        except mutants.MutantError as e:
            raise CliError(str(e)) from None
    else:
        raise CliError("v2x-mass bench: choose what to benchmark: sim | shield | train | runtime "
                       "| scale | seek | mutants")
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>28}: {v}")
    return 0


def cmd_compare(args) -> int:
    from tools.compare import compare

    for sh in (args.a, args.b):
        if sh not in ("none", "hss", "mass"):
            raise CliError(f"compare takes the shields none, hss and mass, got {sh!r}")
    _check_policy(args.policy)
    args.traffic, args.mixed, args.shield = "dense", False, args.a
    config = _config(args)            # validates --faults and --sensing-range
    seeds = [args.seed + k for k in range(args.episodes)]
    with _progress(2 * len(seeds), "compare", True, "episodes") as prog:
        task = prog.add_task("compare", total=2 * len(seeds))
        doc = compare(args.a, args.b, args.policy, seeds, config.faults.text,
                      config.sensing_range, workers=args.workers,
                      progress=lambda: prog.advance(task), profile=config.profile)
    if args.json:
        print(json.dumps(doc))
        return 0
    for sh, r in doc["shields"].items():
        print(f"{sh:>5}: speed {r['mean_speed_mps']:.2f} m/s, merging {r['merge_percent']:.1f} %, "
              f"collisions {r['collisions']}, min headway/tick {r['min_headway_tick_s']:.3f} s, "
              f"min barrier {r['min_barrier_m']:.2f} m; counters {r['counters']}")
    for k, d in doc["paired_b_minus_a"].items():
        se = "" if d["se"] is None else f" ± {d['se']:.3f}"
        print(f"{args.b} - {args.a} {k}: {d['mean']:+.3f}{se} (paired over {len(seeds)} seeds)")
    return 0


def cmd_falsify(args) -> int:
    from pathlib import Path

    from simulator import falsify
    from tools.record import record_scenario

    if args.scenario:
        try:
            sc = falsify.Scenario.from_json(Path(args.scenario).read_text())
        except OSError as e:
            raise CliError(f"cannot read {args.scenario}: {e.strerror}") from None
        r = falsify.run_scenario(sc)
        print(json.dumps(r) if args.json else f"robustness {r['robustness']:.4f} "
              f"(min barrier {r['min_barrier_m']} m, collisions {r['collisions']})")
        return 3 if r["robustness"] < 0 else 0
    for sh in args.shield:
        if sh not in ("hss", "mass"):
            raise CliError(f"falsify takes the shields hss and mass, got {sh!r}")
    out, results, found = Path(args.out), {}, False
    for sh in args.shield:
        t0 = time.time()
        show = sys.stderr.isatty() and not args.json

        def batch(n, best, sh=sh):
            if show or n % 184 == 0:
                print(f"falsify {sh}: {n} scenarios, worst robustness {best:.4f}",
                      file=sys.stderr, flush=True)
        search = falsify.Search(sh, args.budget, args.seed, out, args.workers,
                                ticks=args.ticks, on_batch=batch)
        r = search.run()
        r["seconds"] = round(time.time() - t0, 1)
        r["scenarios_per_s"] = round((r["scenarios"] - r["resumed"]) / max(r["seconds"], 1e-9), 2)
        sc = falsify.Scenario(**r["worst"])
        (out / f"worst-{sh}.json").write_text(sc.to_json() + "\n")
        rec = record_scenario(sc, out / f"worst-{sh}.mcap")
        r["worst_min_barrier_m"] = rec["min_barrier_m"]
        r["files"] = [str(out / f"worst-{sh}.json"), str(out / f"worst-{sh}.mcap"),
                      str(search.log)]
        found = found or r["worst_robustness"] < 0
        results[sh] = r
    if args.json:
        print(json.dumps({"shields": results, "counterexample": found}))
    else:
        for sh, r in results.items():
            verdict = "COUNTEREXAMPLE" if r["worst_robustness"] < 0 else "no counterexample"
            print(f"{sh}: {verdict}; {r['scenarios']} scenarios ({r['resumed']} resumed), worst "
                  f"robustness {r['worst_robustness']:.4f}, {r['scenarios_per_s']} scenarios/s; "
                  f"wrote {', '.join(r['files'])}")
    return 3 if found else 0


def _counts(text: str, flag: str = "--concurrent", top: int = 16) -> tuple[int, ...]:
    """'1,2,4,8' -> (1, 2, 4, 8); '' -> ()."""
    try:
        out = tuple(int(t) for t in text.split(",") if t.strip())
    except ValueError:
        raise CliError(f"bad {flag} {text!r}: give e.g. 1,2,4,8") from None
    if any(not 1 <= n <= top for n in out):
        raise CliError(f"{flag} {text!r}: each count from 1 to {top}")
    return out


def _access(args):
    """The run's access rules of `--keys` (None with --insecure)."""
    if not getattr(args, "keys", None):
        return None
    from v2x_mass import access
    a = access.load_access(args.keys, args.run)
    a.router_identity()
    return a


MAX_VEHICLES = 1000     # vehicle ids of one run (keys, agents, the world): 0 .. 999
MAX_SEEDS = 10_000      # runs of one `train --seeds`


def _rate(text: str) -> float:
    try:
        r = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not (r == 0.0 or 1e-3 <= r <= 1e3):
        raise argparse.ArgumentTypeError(f"{text!r}: give 0 (as fast as possible) or a rate "
                                         "from 0.001 to 1000")
    return r


def _span(a: int, b: int, limit: int, what: str) -> range:
    """range(a, b + 1), refused (one line) if it would hold more than `limit` values."""
    if b - a + 1 > limit:
        raise CliError(f"{what} {a}-{b} holds {b - a + 1} values (at most {limit})")
    return range(a, b + 1)


def _vehicles(text: str) -> list[int]:
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                a, b = part.split("-")
                out += list(_span(int(a), int(b), MAX_VEHICLES, "--vehicles"))
            elif part.strip():
                out.append(int(part))
    except ValueError:
        raise CliError(f"bad --vehicles {text!r} (use e.g. 0,1,2 or 0-5)") from None
    if not out or min(out) < 0:
        raise CliError(f"bad --vehicles {text!r}")
    if max(out) >= MAX_VEHICLES:
        raise CliError(f"--vehicles {text!r}: vehicle ids go up to {MAX_VEHICLES - 1}")
    return sorted(set(out))


def _check_policy(spec: str) -> None:
    from v2x_mass.policy import make_policy
    make_policy(spec)          # raises PolicyError with a clear line


def cmd_run(args) -> int:
    from tools import run as rt

    if args.mode not in ("lockstep", "realtime"):
        raise CliError(f"unknown --mode {args.mode!r}; choose lockstep or realtime")
    config = _config(args)
    if config.shield == "cs":
        raise CliError("--shield cs is a centralised supervisor; use it with `simulate`")
    if not 0 <= args.routers <= 16:
        raise CliError(f"--routers {args.routers}: from 0 to 16 relay routers")
    if args.router_topology not in rt.ROUTER_TOPOLOGIES:
        raise CliError(f"unknown --router-topology {args.router_topology!r}; choose star or line")
    _check_policy(args.policy)
    if args.policy == "best":
        from v2x_mass.policy import best_bundled
        args.policy = best_bundled()
    from v2x_mass.dynamics import TICKS_PER_EPISODE

    seeds = [args.seed + k for k in range(args.episodes)]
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


def degradations(rt: dict) -> list[str]:
    """What made a distributed run degraded, in words: anything the runtime had to work around
    (the shield's own fallbacks are not: they are the promise at work)."""
    out = []
    for key, what in (("dead_vehicle_ticks", "vehicle-ticks without a command"),
                      ("late_commands", "late commands"),
                      ("transport_faults", "transport faults"),
                      ("overruns", "late tick starts")):
        if rt.get(key):
            out.append(f"{rt[key]} {what}")
    bad = {k: n for k, n in rt.get("rejected", {}).items() if k not in STALE_REASONS}
    if bad:
        out.append(f"{sum(bad.values())} rejected messages")
    mis = rt.get("misbehaviour", {})
    if mis:
        out.append(f"{sum(mis.values())} misbehaviour reports ("
                   + ", ".join(f"{k} {n}" for k, n in mis.items()) + ")")
    for group, code in sorted(rt.get("agent_exits", {}).items()):
        out.append(f"the agent process of vehicles {group} exited with {code}")
    return out


# rejections of messages that are merely old (a replay, or an authentic one that came late):
# counted, dropped, harmless, and no degradation by themselves
STALE_REASONS = frozenset({"replay", "stale-seq"})


def _exit_code(rt: dict, args) -> int:
    """0, or EXIT_DEGRADED (said on stderr) unless --allow-degraded."""
    problems = rt["degraded"]
    if not problems:
        return 0
    print(f"v2x-mass: degraded run: {'; '.join(problems)}"
          + ("" if args.allow_degraded else " (exit 3; --allow-degraded accepts it)"),
          file=sys.stderr)
    return 0 if args.allow_degraded else EXIT_DEGRADED


def runtime_problems(rt: dict) -> str:
    """One line: what a distributed run had to work around, in words (or that nothing was)."""
    parts = []
    fb = rt.get("fallbacks", {})
    labels = {"infeasible:barrier": "the barrier", "infeasible:cbf": "only the paper CBF rows"}
    if fb:
        parts.append("strongest braking because no input met every row: " + ", ".join(
            f"{n} ticks ({labels.get(k, k)})" for k, n in sorted(fb.items())))
    for key, what in (("late_commands", "commands past the tick deadline (the vehicle braked)"),
                      ("dead_vehicle_ticks", "vehicle-ticks without a command (braked in lane)"),
                      ("transport_faults", "ticks the world waited past --timeout"),
                      ("overruns", "real-time ticks that started late")):
        if rt.get(key):
            parts.append(f"{rt[key]} {what}")
    if rt.get("rejected"):
        parts.append("rejected messages " + ", ".join(f"{k} {n}" for k, n in
                                                      sorted(rt["rejected"].items())))
    return "run problems: " + ("; ".join(parts) if parts else "none")


def _emit(doc: dict, args, title: str) -> None:
    if args.json:
        print(json.dumps(doc))
        return
    _print_table(doc, title)
    rt = doc.get("runtime")
    if rt:
        print(f"tick resolution latency: p50 {rt['tick_latency_p50_ms']:.2f} ms, "
              f"p99 {rt['tick_latency_p99_ms']:.2f} ms (commands in at the world: p99 "
              f"{rt['command_latency_p99_ms']:.2f} ms); security {rt.get('security', 'off')}, "
              f"access {rt.get('access', 'off')}")
        cpu = rt["cpu"]
        print(f"CPU per tick: agents {cpu['agents_ms_per_tick']:.1f} ms, world and its "
              f"router {cpu['world_ms_per_tick']:.1f} ms; {cpu['cores_busy']:.2f} of "
              f"{os.cpu_count()} cores busy over the ticks")
        print(runtime_problems(rt))


def cmd_spawn(args) -> int:
    from tools import run as rt

    return rt.agent_process(args.run, _vehicles(args.vehicles), args.connect, args.timeout,
                            args.keys)


def cmd_keys(args) -> int:
    from pathlib import Path

    from v2x_mass import security
    if args.keys_command == "create":
        if (Path(args.out) / "authority.key").exists() and not args.force:
            raise CliError(f"{args.out} already holds an authority key; certificates issued by "
                           "it would stop verifying. Use another --out, or --force to replace it")
        from v2x_mass import access
        vehicles = _vehicles(args.vehicles)
        groups = ([_vehicles(g) for g in args.groups.split(";") if g.strip()] if args.groups
                  else [[v] for v in vehicles])
        if sorted(v for g in groups for v in g) != vehicles:
            raise CliError(f"--groups {args.groups!r} must hold each of --vehicles "
                           f"{args.vehicles!r} exactly once")
        security.write_keys(Path(args.out), args.run, vehicles, args.validity)
        access.write_access(Path(args.out), args.run, groups)
        print(f"wrote the authority key, {len(vehicles)} vehicle keys and certificates and "
              f"{len(groups) + 2} Zenoh identities ({len(groups)} agent processes, the recorder, "
              f"the relay router) with their TLS certificates (and the world router's) to "
              f"{args.out}")
        return 0
    if args.keys_command == "inspect":
        docs = [security.describe(Path(f)) for f in args.files]
        print(json.dumps(docs) if args.json else "\n".join(
            ", ".join(f"{k}={v}" for k, v in d.items()) for d in docs))
        return 0
    raise CliError("v2x-mass keys: choose create or inspect")


def cmd_world(args) -> int:
    import asyncio

    from tools import run as rt

    config = _config(args)
    _check_policy(args.policy)
    seeds = [args.seed + k for k in range(args.episodes)]
    access = _access(args)
    doc = asyncio.run(rt.world_main(config, args.policy, seeds, args.run, args.listen,
                                    args.connect, _vehicles(args.vehicles), args.timeout,
                                    live=_live(args), access=access))
    doc["runtime"]["degraded"] = degradations(doc["runtime"])
    _emit(doc, args, f"world run={args.run}")
    return _exit_code(doc["runtime"], args)


def _seed_list(text: str) -> list[int]:
    """"0,2000,2024" or "0-4" -> seeds."""
    out = []
    try:
        for part in filter(None, text.split(",")):
            lo, sep, hi = part.partition("-")
            out += (list(_span(int(lo), int(hi), MAX_SEEDS, "--seeds")) if sep and lo
                    else [int(part)])
    except ValueError:
        raise CliError(f"bad --seeds {text!r}: give e.g. 0,2000,2024 or 0-4") from None
    if not out:
        raise CliError("--seeds is empty")
    if len(out) > MAX_SEEDS:
        raise CliError(f"--seeds lists {len(out)} seeds (at most {MAX_SEEDS})")
    return out


_RUN_FILES = ("checkpoint.pt", "actor-best.npz", "actor-best-reward.npz", "actor-last.npz",
              "metrics.csv", "eval.csv", "learning.png", "headway.png")


def cmd_train(args) -> int:
    from pathlib import Path

    from simulator import controllers
    from simulator.mappo import TrainConfig

    names = [n for n in args.controller.split(",") if n]
    for n in names:
        try:
            controllers.get(n)
        except ValueError as e:
            raise CliError(str(e)) from None
    seeds = _seed_list(args.seeds) if args.seeds else [args.seed]
    faults, rng = _awareness(args)
    profile = _profile(args)
    runs = [(TrainConfig(controller=n, seed=s, episodes=args.episodes, faults=faults.text,
                         sensing_range=rng, profile=profile),
             Path(args.out) / f"{n}-s{s}" if len(names) * len(seeds) > 1 and args.out
             else Path(args.out or f"runs/{n}-s{s}"))
            for n in names for s in seeds]
    t0 = time.perf_counter()
    if len(runs) > 1 and args.cluster:
        results = _train_on_cluster(runs, args)
    else:
        results = [_train_one(config, out, args) for config, out in runs]
    for r in results:
        r["wall_s"] = time.perf_counter() - t0 if len(results) > 1 else r["wall_s"]
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else {"runs": results}))
    else:
        for r in results:
            print(f"trained {r['controller']} seed {r['seed']} -> {r['best_actor']}\n"
                  f"wrote {', '.join(r['files'])}")
    return 0


def _run_result(config, out, best, wall_s, resumed_at) -> dict:
    files = [str(out / f) for f in _RUN_FILES if (out / f).exists()]
    return {"controller": config.controller, "seed": config.seed, "out": str(out),
            "best_actor": str(best), "wall_s": wall_s, "resumed_at_episode": resumed_at,
            "files": files}


def _train_one(config, out, args) -> dict:
    """One run here: its rollouts on --workers local processes, or on the cluster."""
    from simulator.mappo import train
    from tools import cluster

    pool = None
    if args.cluster:
        try:
            pool = cluster.RayExecutor(args.cluster)
        except cluster.ClusterError as e:
            raise CliError(str(e)) from None
    with _progress(config.episodes, f"train {config.controller}", True, "episodes") as prog:
        task = prog.add_task("train", total=config.episodes)

        def hook(done, row):
            prog.update(task, completed=done, description=(
                f"r {row['reward']:.1f} v {row['speed']:.1f} m/s merge {row['merge']:.0f}% "
                f"coll {row['collisions']}"))
        t0 = time.perf_counter()
        started = {}

        def on_start(tr):
            started["from"] = tr.state.episodes
            if tr.state.episodes and not args.json:
                how = (f", extending it from {tr.extended_from} to {config.episodes} episodes"
                       if tr.extended_from is not None else "")
                print(f"resuming {out} at episode {tr.state.episodes}{how}", file=sys.stderr)
        try:
            best = train(config, out, hook, on_start, workers=args.workers, pool=pool)
        finally:
            if pool is not None:
                pool.shutdown()
    return _run_result(config, out, best, time.perf_counter() - t0, started.get("from", 0))


def _train_on_cluster(runs, args) -> list[dict]:
    """One Ray task per run (`tools.cluster.train_remote`); each run's folder travels to the
    task and back, so it lands here and a partial run resumes."""
    from concurrent.futures import as_completed

    from simulator.mappo import CheckpointError, load_checkpoint
    from tools import cluster

    resumed = {}
    for config, out in runs:
        ck = out / "checkpoint.pt"
        try:
            resumed[out] = load_checkpoint(ck)["state"]["episodes"] if ck.exists() else 0
        except CheckpointError as e:
            raise CliError(str(e)) from None
    try:
        pool = cluster.RayExecutor(args.cluster)
    except cluster.ClusterError as e:
        raise CliError(str(e)) from None
    results = {}
    t0 = time.perf_counter()
    with pool, _progress(len(runs), "train (cluster)", True, "runs") as prog:
        task = prog.add_task("train", total=len(runs))
        futs = {pool.submit(cluster.train_remote, (config, cluster.folder_files(out))): (config, out)
                for config, out in runs}
        for fut in as_completed(futs):
            config, out = futs[fut]
            try:
                files = fut.result()
            except CheckpointError as e:
                raise CliError(str(e)) from None
            out.mkdir(parents=True, exist_ok=True)
            for name, data in files.items():
                tmp = out / (name + ".tmp")
                tmp.write_bytes(data)
                tmp.replace(out / name)
            results[out] = _run_result(config, out, out / "actor-best.npz",
                                       time.perf_counter() - t0, resumed[out])
            prog.advance(task)
    return [results[out] for _, out in runs]


def cmd_evaluate(args) -> int:
    from pathlib import Path

    from simulator import controllers
    from simulator.mappo import evaluate_actor
    from simulator.metrics import summarise

    if not args.checkpoint and not args.controller:
        raise CliError("give --controller NAME (bundled policy) or --checkpoint PATH")
    shield = "mass"
    if args.controller:
        try:
            shield = controllers.get(args.controller).shield
        except ValueError as e:
            raise CliError(str(e)) from None
    path = Path(args.checkpoint) if args.checkpoint else None
    if path is None:
        from v2x_mass.policy import bundled_path
        path = bundled_path(args.controller, 0)
    elif not path.exists():
        raise CliError(f"checkpoint {path} not found (a run folder of `train`, or an actor .npz)")
    if path.is_dir():
        if not (path / "actor-best.npz").exists():
            raise CliError(f"run folder {path} has no actor-best.npz yet (`train` writes it at "
                           "its first evaluation)")
        path = path / "actor-best.npz"
    faults, rng = _awareness(args)
    profile = _profile(args)
    from tools import cluster
    try:
        with cluster.executor(args.cluster, args.workers) as pool:
            ms = evaluate_actor(path, shield, args.episodes, args.seed, greedy=not args.sample,
                                faults=faults.text, sensing_range=rng, profile=profile,
                                pool=pool if args.cluster or args.workers > 1 else None)
    except cluster.ClusterError as e:
        raise CliError(str(e)) from None
    doc = {"episodes": [m.to_dict() for m in ms], "summary": summarise(ms),
           "actions": "sampled" if args.sample else "greedy", "actor": str(path), "shield": shield,
           "faults": faults.text, "sensing_range_m": rng, "profile": profile}
    if args.json:
        print(json.dumps(doc))
    else:
        _print_table(doc, f"evaluate {path} shield={shield} actions={doc['actions']} "
                          f"faults={faults.text or 'none'} sensing={rng:g} m profile={profile}")
    return 0


def cmd_table(args) -> int:
    from pathlib import Path

    from tools import table
    from v2x_mass.policy import BUNDLED_DIR

    if args.runs:
        actors = table.find_actors(Path(args.runs), args.checkpoint)
        if actors:
            table.plot_over_seeds(Path(args.runs))
    else:
        actors = []
        for p in sorted(BUNDLED_DIR.glob("*.npz")):
            name, _, seed = p.stem.rpartition("-s")
            if seed.isdigit():
                actors.append((name, int(seed), p))
    if not actors:
        raise CliError(f"no trained policies found in {args.runs or BUNDLED_DIR}")
    faults, rng = _awareness(args)
    from tools import cluster
    try:
        doc = table.build_table(actors, args.episodes, args.workers, faults.text, rng,
                                _profile(args), args.cluster, greedy=not args.sample)
    except cluster.ClusterError as e:
        raise CliError(str(e)) from None
    print(json.dumps(doc) if args.json else
          table.markdown(doc) + "\n\npaired by training seed (better - worse, SE):\n"
          + table.markdown_pairs(doc))
    return 0


def cmd_faults(args) -> int:
    from pathlib import Path

    from simulator import controllers
    from tools import faults
    from tools import run as rt
    from v2x_mass import channel

    shield, policy = args.shield, args.policy
    if args.controller:
        try:
            c = controllers.get(args.controller)
        except ValueError as e:
            raise CliError(str(e)) from None
        shield, policy = c.shield, args.controller
    _check_policy(policy)
    profile = _profile(args)
    try:
        axes = faults.parse_grid(args.grid)
        faults.cells_of(axes, profile)
    except (faults.GridError, channel.FaultSpecError, ValueError) as e:
        raise CliError(f"bad --grid: {e}") from None
    out = Path(args.out)
    with _progress(1, "faults", True, "episodes") as prog:
        task = prog.add_task("faults", total=1)
        from tools import cluster
        try:
            rows = faults.sweep(axes, shield, policy, args.episodes, args.seed, args.workers,
                                out, lambda done, total: prog.update(task, completed=done,
                                                                     total=total),
                                profile, args.cluster)
        except cluster.ClusterError as e:
            raise CliError(str(e)) from None
    checks = []
    for r in rows[: args.distributed]:
        from simulator.runner import EpisodeConfig
        from v2x_mass.observation import PERCEPTION_M
        config = EpisodeConfig(traffic=r.get("traffic", "dense"), shield=shield,
                               faults=channel.parse(r["faults"]),
                               sensing_range=float(r.get("sensing", PERCEPTION_M)),
                               profile=r.get("profile", profile))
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


def cmd_record(args) -> int:
    import asyncio
    from tools import run as rt
    identity = None
    if args.keys:
        from v2x_mass import access
        identity = access.load_identity(args.keys, access.RECORDER)
    n = asyncio.run(rt.record_main(args.run, args.connect, args.file, identity))
    print(f"recorded {n} messages to {args.file}")
    return 0


def cmd_replay(args) -> int:
    import asyncio
    from tools import record
    from tools import run as rt

    if args.verify:
        result = record.verify(args.file)
        if args.json:
            print(json.dumps(result))
        else:
            print(("identical" if result["identical"] else "DIFFERENT") +
                  f": {result['messages']} recorded V2V messages, {result['resimulated']} "
                  f"re-simulated; first mismatch {result['first_mismatch']}")
        return 0 if result["identical"] else 1
    if not args.listen and not args.connect:
        raise CliError("replay needs --listen ENDPOINT or --connect ENDPOINT (or --verify)")
    _, records, complete, _ = record.read(args.file)
    n = asyncio.run(rt.replay_main(records, args.listen, args.connect, args.rate, args.t_from,
                                   args.t_to, args.only))
    print(json.dumps({"published": n, "complete": complete}) if args.json else f"published {n} messages")
    return 0


def cmd_inspect(args) -> int:
    from tools import record
    doc = record.inspect(args.file)
    if args.json:
        print(json.dumps(doc))
        return 0
    print(f"{doc['file']}: {doc['messages']} messages over {doc['log_span_s']:.1f} s of virtual "
          f"time{'' if doc['complete'] else ' (INCOMPLETE: read up to the first bad chunk)'}")
    if doc["problem"]:
        print(f"problem:     {doc['problem']}")
    print("per kind:    " + ", ".join(f"{k} {v}" for k, v in sorted(doc["per_kind"].items())))
    print("per vehicle: " + ", ".join(f"{k} {v}" for k, v in sorted(doc["per_vehicle"].items(),
                                                                   key=lambda kv: int(kv[0]))))
    print(f"channel:     {doc['channel']}")
    ev = doc["events"]
    print(f"events:      fallbacks {ev['fallback_count']}, slack active {ev['slack_count']}, "
          f"headway below 0.5 s {ev['headway_below_tau_count']}, "
          f"undecodable messages {ev['undecodable_messages']}")
    return 0


def cmd_diff(args) -> int:
    from tools import record
    doc = record.diff(args.a, args.b)
    first = doc["first_divergence"]
    print(json.dumps(doc) if args.json else
          ("identical" if first is None else f"first divergent message: {first}") +
          f"; mean State speed delta {doc['mean_state_speed_delta_mps']:+.3f} m/s")
    return 0 if first is None else 1


def cmd_export(args) -> int:
    from tools import record
    n = record.export_json(args.file, args.out)
    print(f"wrote {n} JSON messages to {args.out}")
    return 0


def cmd_router(args) -> int:
    import asyncio

    from tools import run as rt
    access = None
    if args.keys:
        from v2x_mass import access as acc
        import dataclasses
        access = dataclasses.replace(acc.load_access(args.keys), relay=True)
        access.router_identity()           # present: fail here, in one line
    asyncio.run(rt.router_main(args.listen, args.connect, access))
    return 0


COMMANDS = {
    "simulate": cmd_simulate, "bench": cmd_bench, "run": cmd_run, "spawn": cmd_spawn,
    "world": cmd_world, "train": cmd_train, "evaluate": cmd_evaluate, "table": cmd_table,
    "keys": cmd_keys, "record": cmd_record, "replay": cmd_replay, "inspect": cmd_inspect,
    "diff": cmd_diff, "export": cmd_export, "faults": cmd_faults, "falsify": cmd_falsify,
    "compare": cmd_compare, "router": cmd_router,
}


def main(argv=None) -> int:
    def dispatch() -> int:
        ap = build_parser()           # inside: a Ctrl-C while it imports is an interruption
        args = ap.parse_args(argv)
        if args.command is None:
            ap.print_help()
            return 2
        return COMMANDS[args.command](args)
    return guarded(dispatch)


if __name__ == "__main__":
    sys.exit(main())
