"""`v2x-mass`: the command line. Every failure is one line on stderr and exit code 2."""

from __future__ import annotations

import argparse
import json
import sys
import time


class CliError(Exception):
    """A user-facing error: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, no usage dump
        raise CliError(f"{self.prog}: {message}")


def _positive(text: str) -> int:
    try:
        v = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be positive, got {v}")
    return v


def _add_world_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--traffic", default="dense",
                   help="light | moderate | dense (7-11 CAVs, the paper's setting); default dense")
    p.add_argument("--shield", default="mass", help="none | hss | mass | cs; default mass")
    p.add_argument("--policy", default="random",
                   help="idle | random | PATH.npz (a trained actor); default random")
    p.add_argument("--mixed", action="store_true", help="keep HDVs (IDM) instead of all-CAV traffic")
    p.add_argument("--faults", default="", metavar="SPEC",
                   help="V2V fault spec, e.g. 'drop=0.2,latency=10ms,jitter=5ms' or 'ge=0.05:0.5' "
                        "(grammar: python -c 'import v2x_mass.channel as c; help(c)')")
    p.add_argument("--sensing-range", type=float, default=180.0, metavar="M",
                   help="onboard sensor range in m (default 180); 0 = V2V-only awareness")


def build_parser() -> argparse.ArgumentParser:
    ap = _Parser(prog="v2x-mass", description=(
        "Cooperative, provably safe CAV lane changes on a congested on-ramp merge (MARL-MASS). "
        "Simulate episodes in-process, benchmark the world and the shields."))
    sub = ap.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    sim = sub.add_parser("simulate", help="run episodes in one process and print their metrics",
                         description="Run episodes in-process; episode i uses seed S+i.")
    _add_world_args(sim)
    sim.add_argument("--episodes", type=_positive, default=1, help="number of episodes (default 1)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    sim.add_argument("--json", action="store_true", help="one JSON document on stdout")
    sim.add_argument("--video", metavar="FILE", help="render the first episode to FILE.mp4|.gif")

    bench = sub.add_parser("bench", help="benchmarks (medians, p99s)",
                           description="Benchmarks. Speed is measured here, never in tests.")
    bsub = bench.add_subparsers(dest="bench", metavar="WHAT", parser_class=_Parser)
    bs = bsub.add_parser("sim", help="decision steps per second, dense traffic, one process")
    bs.add_argument("--shield", default="none", help="none | hss | mass | cs (default none)")
    bs.add_argument("--policy", default="idle", help="idle | random (default idle)")
    bs.add_argument("--episodes", type=_positive, default=10)
    bs.add_argument("--json", action="store_true")
    bh = bsub.add_parser("shield", help="latency of one shield call (constraints + solve)")
    bh.add_argument("--calls", type=_positive, default=100_000)
    bh.add_argument("--json", action="store_true")
    return ap


def _progress(total: int, label: str, enabled: bool):
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn
    from rich.console import Console

    return Progress(TextColumn(label), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                    TimeRemainingColumn(), console=Console(stderr=True), disable=not enabled,
                    transient=True)


def cmd_simulate(args) -> int:
    from simulator.render import Renderer, write_video
    from simulator.runner import EpisodeConfig, run_episode
    from simulator.metrics import summarise
    from v2x_mass.policy import make_policy

    config = _config(args)
    policy = make_policy(args.policy)
    episodes = []
    show = args.episodes > 3 and sys.stderr.isatty()
    frames: list = []
    renderer = Renderer() if args.video else None
    with _progress(args.episodes, "simulate", show) as prog:
        task = prog.add_task("simulate", total=args.episodes)
        for k in range(args.episodes):
            hook = None
            if renderer is not None and k == 0:
                hook = lambda ep: frames.append(renderer.frame(ep.world))  # noqa: E731
            episodes.append(run_episode(args.seed + k, config, policy, hook))
            prog.advance(task)
    if renderer is not None:
        write_video(args.video, frames)
        renderer.close()
    doc = {"episodes": [e.to_dict() for e in episodes], "summary": summarise(episodes)}
    if args.json:
        print(json.dumps(doc))
    else:
        _print_table(doc, f"shield={args.shield} policy={args.policy} traffic={args.traffic}")
    return 0


def _config(args):
    from simulator.runner import SHIELDS, EpisodeConfig
    from simulator.scenario import TRAFFIC

    if args.traffic not in TRAFFIC:
        raise CliError(f"unknown traffic {args.traffic!r}; choose one of {', '.join(TRAFFIC)}")
    if args.shield not in SHIELDS:
        raise CliError(f"unknown shield {args.shield!r}; choose one of {', '.join(SHIELDS)}")
    from v2x_mass import channel
    try:
        faults = channel.parse(getattr(args, "faults", ""))
    except channel.FaultSpecError as e:
        raise CliError(f"bad --faults: {e}") from None
    rng = getattr(args, "sensing_range", 180.0)
    if not rng >= 0:
        raise CliError(f"--sensing-range must be >= 0, got {rng}")
    return EpisodeConfig(traffic=args.traffic, shield=args.shield, mixed=args.mixed,
                         faults=faults, sensing_range=rng)


def _print_table(doc: dict, title: str) -> None:
    from rich.console import Console
    from rich.table import Table

    t = Table(title=title)
    for col in ("seed", "CAVs", "ramp", "collisions", "min headway s", "min headway/tick s",
                "speed m/s", "merge %", "ticks"):
        t.add_column(col, justify="right")
    for e in doc["episodes"]:
        t.add_row(str(e["seed"]), str(e["n_cavs"]), str(e["n_ramp_cavs"]), str(e["collisions"]),
                  f"{e['min_headway_s']:.3f}", f"{e['min_headway_tick_s']:.3f}",
                  f"{e['mean_speed_mps']:.2f}", f"{e['merge_percent']:.1f}", str(e["ticks"]))
    s = doc["summary"]
    t.add_row("all", "", "", str(s["collisions"]), f"{s['min_headway_s']:.3f}",
              f"{s['min_headway_tick_s']:.3f}", f"{s['mean_speed_mps']:.2f}",
              f"{s['merge_percent']:.1f}", "", style="bold")
    Console().print(t)


def cmd_bench(args) -> int:
    from tools import bench

    if args.bench == "sim":
        args.traffic, args.mixed = "dense", False
        result = bench.bench_sim(_config(args), args.policy, args.episodes)
    elif args.bench == "shield":
        result = bench.bench_shield(args.calls)
    else:
        raise CliError("v2x-mass bench: choose what to benchmark: sim | shield")
    if args.json:
        print(json.dumps(result))
    else:
        for k, v in result.items():
            print(f"{k:>28}: {v}")
    return 0


def main(argv=None) -> int:
    from simulator.runner import ConfigError
    from simulator.scenario import ScenarioError
    from v2x_mass.policy import PolicyError

    ap = build_parser()
    try:
        args = ap.parse_args(argv)
        if args.command is None:
            ap.print_help()
            return 2
        if args.command == "simulate":
            return cmd_simulate(args)
        if args.command == "bench":
            return cmd_bench(args)
        raise CliError(f"unknown command {args.command}")
    except (CliError, PolicyError, ConfigError, ScenarioError) as e:
        print(f"v2x-mass: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("v2x-mass: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
