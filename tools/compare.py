"""`v2x-mass compare`: two shields on the same seeds, paired differences with standard errors.

Cooperation is a measured figure: MASS - HSS per seed (same scene, same policy stream, same
faults), mean and standard error of the paired differences, plus each side's safety figures
and shield counters. In-process; episodes are spread over worker processes.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

import numpy as np

from v2x_mass.observation import PERCEPTION_M


def _episode(args) -> dict:
    from v2x_mass.simulator.runner import run_episode
    from v2x_mass.policy import make_policy

    config, policy, seed = args           # the configuration, parsed once in `compare`
    counters: dict[str, int] = {}

    def count(ep):
        for c in ep.cores.values():
            for k, v in c.diagnostics.counts().items():
                counters[k] = counters.get(k, 0) + v
    m = run_episode(seed, config, make_policy(policy), count)
    d = m.to_dict()
    d["counters"] = counters
    return d


def _paired(a: list[float], b: list[float]) -> dict:
    from v2x_mass.simulator.metrics import standard_error

    d = np.asarray(b, dtype=float) - np.asarray(a, dtype=float)
    return {"mean": float(d.mean()), "se": standard_error(d) if len(d) > 1 else None}


def compare(a: str, b: str, policy: str, seeds: list[int], faults: str = "",
            sensing_range: float = PERCEPTION_M, traffic: str = "dense", workers: int = 2,
            progress=None, profile: str = "provable", insider: tuple = ()) -> dict:
    """Run shields `a` and `b` (of `profile`) on every seed, with the same `insider` attacks
    (parsed `v2x_mass.insider.Attack`s); the paired differences b - a."""
    from v2x_mass.simulator.runner import EpisodeConfig

    configs = {sh: EpisodeConfig(traffic=traffic, shield=sh, faults=faults,
                                 sensing_range=sensing_range, profile=profile, insider=insider)
               for sh in (a, b)}
    jobs = [(configs[sh], policy, s) for s in seeds for sh in (a, b)]
    results: dict[tuple[str, int], dict] = {}
    with ProcessPoolExecutor(workers) as pool:
        for job, r in zip(jobs, pool.map(_episode, jobs, chunksize=2)):
            results[(job[0].shield, job[2])] = r
            if progress is not None:
                progress()
    side = {}
    for sh in (a, b):
        eps = [results[(sh, s)] for s in seeds]
        counters: dict[str, int] = {}
        for e in eps:
            for k, v in e["counters"].items():
                counters[k] = counters.get(k, 0) + v
        side[sh] = {"mean_speed_mps": float(np.mean([e["mean_speed_mps"] for e in eps])),
                    "merge_percent": float(np.mean([e["merge_percent"] for e in eps])),
                    "collisions": sum(e["collisions"] for e in eps),
                    "min_headway_tick_s": min(e["min_headway_tick_s"] for e in eps),
                    "mean_min_headway_tick_s": float(np.mean([e["min_headway_tick_s"]
                                                              for e in eps])),
                    "min_barrier_m": min(e["min_barrier_m"] for e in eps
                                         if e["min_barrier_m"] is not None),
                    "barrier_violations": sum(e["barrier_violations"] for e in eps),
                    "misbehaviour_reports": sum(e["misbehaviour_reports"] for e in eps),
                    "counters": counters}
    diff = {k: _paired([results[(a, s)][k] for s in seeds], [results[(b, s)][k] for s in seeds])
            for k in ("mean_speed_mps", "merge_percent", "min_headway_tick_s")}
    return {"a": a, "b": b, "policy": policy, "faults": configs[a].faults.text,
            "sensing_range": sensing_range,
            "profile": profile, "insider": configs[a].insider_text,
            "episodes": len(seeds), "seeds": [seeds[0], seeds[-1]], "shields": side,
            "paired_b_minus_a": diff}
