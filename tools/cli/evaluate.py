"""`v2x-mass evaluate`, `table`: trained policies, evaluated (the paper's Table)."""

from __future__ import annotations

import json

from v2x_mass.config import promise_offered
from v2x_mass.tools.cli.common import _add_awareness_args, _add_cluster_arg, _positive, command_group
from v2x_mass.tools.cli.options import _awareness, _profile
from v2x_mass.tools.cli.report import _print_table
from v2x_mass.tools.exits import CliError


def _add_evaluate(sub) -> None:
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


def _add_table(sub) -> None:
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
    from v2x_mass.simulator.controllers import CHECKPOINTS
    tb.add_argument("--checkpoint", choices=tuple(CHECKPOINTS), default="best",
                    help="which actor of each run: best (the best evaluation score, speed/30 + "
                         "merge/100 - 10 collisions; default), best-reward (the best mean "
                         "evaluation reward, the reference's choice) or last")
    tb.add_argument("--workers", type=_positive, default=2)
    tb.add_argument("--bundle", metavar="DIR", default=None,
                    help="with --runs: copy each controller's best seed's actor (the highest "
                         "evaluation score in this Table) to DIR/<controller>.npz, with "
                         "DIR/<controller>.json naming its run and evaluation (the bundled "
                         "20,000-episode policies are made so: v2x_mass/policies/20000/"
                         "<profile>); default: none")
    _add_awareness_args(tb)
    _add_cluster_arg(tb, "one Ray task per trained actor")
    tb.add_argument("--json", action="store_true")


def cmd_evaluate(args) -> int:
    from pathlib import Path

    from v2x_mass.simulator import controllers
    from v2x_mass.simulator.mappo import evaluate_actor
    from v2x_mass.simulator.metrics import summarise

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
    from v2x_mass.tools import cluster
    try:
        with cluster.executor(args.cluster, args.workers) as pool:
            ms = evaluate_actor(path, shield, args.episodes, args.seed, greedy=not args.sample,
                                faults=faults.text, sensing_range=rng, profile=profile,
                                pool=pool if args.cluster or args.workers > 1 else None)
    except cluster.ClusterError as e:
        raise CliError(str(e)) from None
    doc = {"episodes": [m.to_dict() for m in ms], "summary": summarise(ms),
           "actions": "sampled" if args.sample else "greedy", "actor": str(path), "shield": shield,
           "faults": faults.text, "sensing_range_m": rng, "profile": profile,
           "promise_offered": promise_offered(shield, profile, rng)}
    if args.json:
        print(json.dumps(doc))
    else:
        _print_table(doc, f"evaluate {path} shield={shield} actions={doc['actions']} "
                          f"faults={faults.text or 'none'} sensing={rng:g} m profile={profile}")
    return 0


def cmd_table(args) -> int:
    from pathlib import Path

    from v2x_mass.tools import table
    from v2x_mass.policy import BUNDLED_DIR

    plots = []
    if args.bundle and not args.runs:
        raise CliError("--bundle takes the best seeds of --runs RUNS; give --runs")
    if args.runs:
        actors = table.find_actors(Path(args.runs), args.checkpoint)
        if actors:
            plots = table.plot_over_seeds(Path(args.runs))
    else:
        actors = []
        for p in sorted(BUNDLED_DIR.glob("*.npz")):
            name, _, seed = p.stem.rpartition("-s")
            if seed.isdigit():
                actors.append((name, int(seed), p))
    if not actors:
        raise CliError(f"no trained policies found in {args.runs or BUNDLED_DIR}")
    faults, rng = _awareness(args)
    from v2x_mass.tools import cluster
    try:
        doc = table.build_table(actors, args.episodes, args.workers, faults.text, rng,
                                _profile(args), args.cluster, greedy=not args.sample)
    except cluster.ClusterError as e:
        raise CliError(str(e)) from None
    if args.bundle:
        try:
            plots += table.bundle(doc, actors, Path(args.bundle))
        except OSError as e:
            raise CliError(f"--bundle {args.bundle}: cannot write there "
                           f"({e.strerror or e})") from None
    doc["files"] = [str(p) for p in plots]
    print(json.dumps(doc) if args.json else
          table.markdown(doc) + "\n\npaired by training seed (better - worse, SE):\n"
          + table.markdown_pairs(doc)
          + "".join(f"\nwrote {p}" for p in plots))
    return 0


# command -> (its parser, its main)
add_parser, main = command_group({
    "evaluate": (_add_evaluate, cmd_evaluate),
    "table": (_add_table, cmd_table),
})
