"""`v2x-mass train`: MAPPO lane-change policies, trained (resumable; one run or several, here
or on a Ray cluster)."""

from __future__ import annotations

import json
import sys
import time

from v2x_mass.tools.cli.common import _add_awareness_args, _add_cluster_arg, _positive, _seed_list
from v2x_mass.tools.cli.options import _awareness, _profile
from v2x_mass.tools.cli.report import _progress
from v2x_mass.tools.exits import CliError


def add_parser(sub, name: str) -> None:
    tr = sub.add_parser(name, help="train a MAPPO lane-change policy (resumable)",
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
                    help="processes collecting each update's episodes and the evaluations; "
                         "runs trained in lockstep are dealt over this many processes instead, "
                         "each stepping its share (the trained weights depend on neither); "
                         "default 2")
    tr.add_argument("--batch", type=_positive, default=32, metavar="B",
                    help="run the rollouts and evaluations as arrays, B episodes at a time, on "
                         "this machine (the batched simulator; the same weights, faster), where "
                         "the controller's configuration allows (marl-cs, V2V faults, an insider and "
                         "the paper's env switches use --workers processes instead); several runs (--seeds, "
                         "several controllers) are then trained in lockstep, their episodes in "
                         "shared batches (the shielded runs together, the unshielded ones "
                         "together, one group after the other); 1: always --workers; default 32")
    tr.add_argument("--json", action="store_true")


_RUN_FILES = ("checkpoint.pt", "actor-best.npz", "actor-best-reward.npz", "actor-last.npz",
              "metrics.csv", "eval.csv", "learning.png", "headway.png")


def main(args) -> int:
    from pathlib import Path

    from v2x_mass.simulator import controllers
    from v2x_mass.simulator.mappo import TrainConfig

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
    elif len(runs) > 1 and args.batch > 1:
        results = [None] * len(runs)
        for group in _lockstep_groups(runs):
            sub = [runs[k] for k in group]
            done = (_train_lockstep(sub, args) if len(sub) > 1
                    else [_train_one(*sub[0], args)])
            for k, r in zip(group, done):
                results[k] = r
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
    from v2x_mass.simulator.mappo import train
    from v2x_mass.tools import cluster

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
            best = train(config, out, hook, on_start, workers=args.workers, pool=pool,
                         batch=args.batch)
        finally:
            if pool is not None:
                pool.shutdown()
    return _run_result(config, out, best, time.perf_counter() - t0, started.get("from", 0))


def _lockstep_groups(runs) -> list[list[int]]:
    """The runs' indices in the groups trained one after another, in the order of their first
    run: the runs the batched simulator steps together (their episodes differ only in the
    shield, hss or mass, and the reward: the shielded runs, and the unshielded ones), each
    group in lockstep; every run it cannot step (MARL-CS, V2V faults, ...) on its own, on
    --workers processes."""
    from v2x_mass.simulator.batch.rollouts import supported

    groups: dict = {}
    for k, (c, _) in enumerate(runs):
        key = ((c.shield != "none", c.faults, c.sensing_range, c.profile) if supported(c)
               else ("alone", k))
        groups.setdefault(key, []).append(k)
    return list(groups.values())


def _train_lockstep(runs, args) -> list[dict]:
    """Several runs stepped together (`mappo.train_lockstep`): their rollouts and evaluations
    share batches; each run's result equals its training alone."""
    from v2x_mass.simulator.mappo import CheckpointError, train_lockstep

    total = sum(c.episodes for c, _ in runs)
    started: dict = {}
    done = [0] * len(runs)
    t0 = time.perf_counter()
    with _progress(total, f"train {len(runs)} runs in lockstep", True, "episodes") as prog:
        task = prog.add_task("train", total=total)

        def on_start(k, episodes):
            started[runs[k][1]] = episodes
            if episodes and not args.json:
                print(f"resuming {runs[k][1]} at episode {episodes}", file=sys.stderr)

        def hook(k, episodes, row):
            done[k] = episodes
            prog.update(task, completed=sum(d or started.get(out, 0)
                                            for d, (_, out) in zip(done, runs)),
                description=f"{runs[k][0].controller} s{runs[k][0].seed}: r {row['reward']:.1f} "
                            f"v {row['speed']:.1f} m/s merge {row['merge']:.0f}%")
        try:
            bests = train_lockstep(runs, hook, args.batch, on_start, args.workers)
        except CheckpointError as e:
            raise CliError(str(e)) from None
    wall = time.perf_counter() - t0
    return [_run_result(c, out, best, wall, started.get(out, 0))
            for (c, out), best in zip(runs, bests)]


def _train_on_cluster(runs, args) -> list[dict]:
    """One Ray task per run (`tools.cluster.train_remote`); each run's folder travels to the
    task and back, so it lands here and a partial run resumes."""
    from concurrent.futures import as_completed

    from v2x_mass.simulator.mappo import CheckpointError, load_checkpoint
    from v2x_mass.tools import cluster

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
