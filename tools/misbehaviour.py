"""`v2x-mass bench misbehaviour`: every insider attack against the promise and the detectors.

For each attack of `v2x_mass.insider.IN_PROCESS` x seeds x three liar positions (the first, middle
and second-to-last CAV of the scene, by id) x awareness (sensing on, V2V-only), one in-process
MASS episode (provable profile, random policy, perfect channel): whether a report named the
liar (detection), the first tick of a report, collisions, the honest CAVs' smallest headway per
tick and braking-barrier margin (ground truth), and announce mismatches the world's observer
saw. Then the false positives: honest episodes on a lossy, late channel, every report counted.
Episodes run on worker processes; every figure is a function of the seeds alone.
"""

from __future__ import annotations

from concurrent.futures import ProcessPoolExecutor

import numpy as np

FALSE_POSITIVE_FAULTS = "drop=0.3,latency=40ms"


def _attacked(job) -> dict:
    from v2x_mass.simulator.runner import Episode, EpisodeConfig
    from v2x_mass import channel
    from v2x_mass.policy import make_policy

    attack, seed, liar, sensing = job
    config = EpisodeConfig("dense", "mass", False, channel.FaultSpec(), sensing, "provable",
                           f"{liar}:{attack}")
    ep = Episode(seed, config)
    pols = {}
    for i in ep.world.cav_ids:
        pols[i] = make_policy("random")
        pols[i].reset(seed, i)
    first = None
    while not ep.done:
        obs = ep.observations()
        ep.step_decision({i: pols[i].act(obs[k]) for k, i in enumerate(ep.world.cav_ids)})
        if first is None and any(c.distrust.get(liar) is not None for c in ep.cores.values()):
            first = min(c.distrust[liar] for c in ep.cores.values() if liar in c.distrust)
    m = ep.finish()
    named = any(liar in c.distrust for c in ep.cores.values())
    return {"attack": attack, "seed": seed, "liar": liar, "sensing_m": sensing,
            "detected": named, "first_report_tick": first, "collisions": m.collisions,
            "min_headway_tick_s": m.min_headway_tick_s, "min_barrier_m": m.min_barrier_m,
            "announce_mismatches": m.announce_mismatches,
            "by_reason": m.misbehaviour_by_reason}


def _honest(job) -> dict:
    from v2x_mass.simulator.runner import EpisodeConfig, run_episode
    from v2x_mass.policy import make_policy

    seed, shield, profile = job
    m = run_episode(seed, EpisodeConfig("dense", shield, False,
                                        FALSE_POSITIVE_FAULTS, 180.0, profile),
                    make_policy("random"))
    return {"seed": seed, "shield": shield, "profile": profile,
            "reports": m.misbehaviour_reports, "by_reason": m.misbehaviour_by_reason}


def _liars(seed: int) -> tuple[int, int, int]:
    from v2x_mass.simulator.world import World
    ids = World("dense", seed).cav_ids
    return ids[0], ids[len(ids) // 2], ids[-2]


def bench_misbehaviour(seeds: list[int], honest: int, workers: int = 2, progress=None) -> dict:
    """The table (per attack and awareness) and the false positives over `honest` episodes."""
    from v2x_mass import insider

    jobs = [(a, s, liar, sensing) for sensing in (180.0, 0.0) for a in insider.IN_PROCESS
            for s in seeds for liar in _liars(s)]
    hjobs = [(4000 + k, ("mass", "hss")[k % 2], "provable") for k in range(honest)]
    rows, fps = [], []
    with ProcessPoolExecutor(workers) as pool:
        for r in pool.map(_attacked, jobs, chunksize=2):
            rows.append(r)
            if progress is not None:
                progress(len(rows) + len(fps), len(jobs) + len(hjobs))
        for r in pool.map(_honest, hjobs, chunksize=2):
            fps.append(r)
            if progress is not None:
                progress(len(rows) + len(fps), len(jobs) + len(hjobs))
    table = []
    for sensing in (180.0, 0.0):
        for a in insider.IN_PROCESS:
            rs = [r for r in rows if r["attack"] == a and r["sensing_m"] == sensing]
            ticks = [r["first_report_tick"] for r in rs if r["first_report_tick"] is not None]
            barriers = [r["min_barrier_m"] for r in rs if r["min_barrier_m"] is not None]
            table.append({
                "attack": a, "sensing_m": sensing, "episodes": len(rs),
                "detection_rate": sum(r["detected"] for r in rs) / len(rs),
                "median_first_report_tick": float(np.median(ticks)) if ticks else None,
                "collisions": sum(r["collisions"] for r in rs),
                "min_headway_tick_s": min(r["min_headway_tick_s"] for r in rs),
                "min_barrier_m": min(barriers) if barriers else None,
                "observer_mismatch_episodes": sum(1 for r in rs if r["announce_mismatches"])})
    return {"seeds": seeds, "liar_positions": "first, middle, second-to-last CAV id",
            "policy": "random", "shield": "mass", "profile": "provable",
            "table": table,
            "false_positives": {"episodes": len(fps), "faults": FALSE_POSITIVE_FAULTS,
                                "reports": sum(r["reports"] for r in fps)}}


def bench_distributed(seed: int = 0, liar: int = 3, processes: int = 10, progress=None,
                      attacks=None) -> dict:
    """Every attack (`v2x_mass.insider.ATTACKS`, transport ones included) as the only insider
    of a live distributed run (`tools.run.local_run`: the world here, one agent process per
    CAV over a loopback router, signed and access-controlled; the liar the real agent process
    of vehicle `liar`, with its keys): per attack its exit code as `run` gives it, why it was
    degraded, the honest CAVs' promise figures, and what exposed the liar (misbehaviour
    reports by reason, rejected messages by reason), and whether its digest equals the
    in-process runner's with the same attack (`simulate`; transport attacks as their effect)
    and the honest run's (an attack refused before anyone used it leaves it equal)."""
    import msgspec

    from v2x_mass import insider
    from v2x_mass.config import EpisodeConfig
    from v2x_mass.policy import make_policy
    from v2x_mass.simulator.runner import run_episode
    from v2x_mass.tools import run as rt
    from v2x_mass.tools.exits import EXIT_DEGRADED
    from v2x_mass.tools.run import STALE_REASONS, degradations

    base = EpisodeConfig(shield="mass")
    names = list(insider.ATTACKS) if attacks is None else list(attacks)
    honest = rt.local_run(base, "best", [seed], processes)
    rows = []
    for k, a in enumerate(names):
        config = msgspec.structs.replace(base, insider=f"{liar}:{a}")
        doc = rt.local_run(config, "best", [seed], processes)
        rtm = doc["runtime"]
        problems = degradations(rtm)
        s, e = doc["summary"], doc["episodes"][0]
        rejected = rtm.get("rejected", {})
        rows.append({
            "attack": a, "exit": EXIT_DEGRADED if problems else 0, "degraded": problems,
            "collisions": s["collisions"], "min_headway_tick_s": s["min_headway_tick_s"],
            "min_barrier_m": s["min_barrier_m"], "misbehaviour": rtm.get("misbehaviour", {}),
            "rejected": rejected,
            "stale_rejected": sum(n for r, n in rejected.items() if r in STALE_REASONS),
            "transport_faults": rtm.get("transport_faults", 0),
            "digest_equals_honest": e["digest"] == honest["episodes"][0]["digest"],
            "digest_equals_simulate":
                e["digest"] == run_episode(seed, config, make_policy("best")).digest,
            "wall_s": rtm["wall_s"]})
        if progress is not None:
            progress(k + 1, len(names))
    return {"seed": seed, "liar": liar, "processes": processes, "policy": "best",
            "shield": "mass", "profile": "provable", "security": "ecdsa-p256, access control",
            "honest_digest": honest["episodes"][0]["digest"], "attacks": rows}
