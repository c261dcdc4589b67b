"""`v2x-mass simulate`: episodes in one process, their metrics."""

from __future__ import annotations

import json
import sys

from v2x_mass.tools.cli.common import _add_world_args, _positive
from v2x_mass.tools.cli.options import _check_insiders, _config, _resolve_policy, _what
from v2x_mass.tools.cli.report import _print_table, _progress
from v2x_mass.tools.exits import EXIT_DEGRADED, EXIT_PROMISE_BROKEN, CliError


def add_parser(sub, name: str) -> None:
    sim = sub.add_parser(name, help="run episodes in one process and print their metrics",
                         description="Run episodes in-process; episode i uses seed S+i.")
    _add_world_args(sim, policy="best")
    sim.add_argument("--episodes", type=_positive, default=1, help="number of episodes (default 1)")
    sim.add_argument("--seed", type=int, default=0, help="seed of the first episode (default 0)")
    sim.add_argument("--json", action="store_true", help="one JSON document on stdout")
    sim.add_argument("--video", metavar="FILE", help="render the first episode to FILE.mp4|.gif")
    sim.add_argument("--batch", type=_positive, default=1, metavar="B",
                     help="run the episodes B at a time as arrays (the batched simulator: the "
                          "same JSON and digests, faster); it runs light/moderate/dense pure "
                          "CAV traffic, shields none/hss/mass, the provable profile, the perfect "
                          "channel, no insider, no --video (anything else: exit 2); default 1 "
                          "(one episode at a time)")


def main(args) -> int:
    from v2x_mass.simulator.render import Renderer, write_video
    from v2x_mass.dynamics import TICKS_PER_EPISODE
    from v2x_mass.simulator.runner import run_episode
    from v2x_mass.simulator.metrics import summarise
    from v2x_mass.policy import make_policy

    config = _config(args)
    _check_insiders(config, args.seed, args.episodes)
    _check_video(args.video)
    _check_batch(args, config)
    args.policy = _resolve_policy(args.policy, config)
    policy = make_policy(args.policy)
    episodes = []
    frames: list = []
    renderer = Renderer() if args.video else None
    total = args.episodes * TICKS_PER_EPISODE
    with _progress(total, "simulate", True, "ticks") as prog:
        task = prog.add_task("simulate", total=total)
        if args.batch > 1:
            from v2x_mass.simulator.batch import episodes as batch
            seeds = [args.seed + k for k in range(args.episodes)]
            episodes = batch.run(seeds, config, policy, args.batch,
                                 on_tick=lambda live: prog.advance(task, live))
        for k in range(args.episodes if args.batch == 1 else 0):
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
           "policy": args.policy, "profile": config.profile,
           "promise_offered": config.promise_offered,
           "files": [args.video] if args.video else []}
    if args.json:
        print(json.dumps(doc))
    else:
        _print_table(doc, f"simulate {_what(args)}")
        if args.video:
            print(f"wrote {args.video} ({len(frames)} frames, the first episode)")
    return _simulate_exit(doc["summary"], config)


def _check_batch(args, config) -> None:
    """--batch B > 1: a configuration the batched simulator runs (one line, exit 2)."""
    if args.batch == 1:
        return
    from v2x_mass.simulator.batch.episodes import unsupported
    why = unsupported(config) or ("--video (it renders one episode's cores)" if args.video
                                  else None)
    if why is not None:
        raise CliError(f"--batch {args.batch}: the batched simulator does not run {why}; "
                       f"use --batch 1")


VIDEO_SUFFIXES = (".mp4", ".gif")      # what `simulator.render.write_video` writes


def _check_video(path: str | None) -> None:
    """--video FILE: a format we write, in a folder that exists (one line, exit 2, before the
    episodes run)."""
    if path is None:
        return
    from pathlib import Path
    p = Path(path)
    if p.suffix.lower() not in VIDEO_SUFFIXES:
        raise CliError(f"--video {path}: the file must end in {' or '.join(VIDEO_SUFFIXES)}")
    if not p.parent.is_dir():
        raise CliError(f"--video {path}: no folder {p.parent}")


def _simulate_exit(s: dict, config) -> int:
    """0; EXIT_PROMISE_BROKEN when an offered promise broke; EXIT_DEGRADED when a CAV found
    misbehaviour (an insider's lie): each said on stderr."""
    if config.promise_offered and s.get("episodes") and (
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
