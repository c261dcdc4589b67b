"""Benchmarks behind `v2x-mass bench`: medians and p99s, never asserted in tests."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time

import numpy as np

from v2x_mass.config import parse_faults
from v2x_mass import keyspace


def reference_loop_ms(repeats: int = 3) -> float:
    """The machine's speed in the same run: the median wall time (ms) of a pure-Python loop of
    3,000,000 `s += i * i` (116-211 ms on 2026-12-24's EPYC; ~760 ms on 2026-12-22's slow
    afternoon). A coarse gauge: cache- and memory-bound work moves differently, so figures from
    two windows still compare best as ratios measured within each."""
    times = []
    for _ in range(repeats):
        t0, s = time.perf_counter(), 0
        for i in range(3_000_000):
            s += i * i
        times.append(time.perf_counter() - t0)
    return 1000.0 * float(np.median(times))


def bench_sim(config, policy_name: str, episodes: int, batch: int = 1) -> dict:
    """Decision steps per second of the in-process runner (dense, one process); with `batch`
    > 1 also of the batched simulator on the same episodes, and their ratio (same run)."""
    from v2x_mass.simulator.runner import run_episode
    from v2x_mass.policy import make_policy

    policy = make_policy(policy_name)
    rates, steps_total, t_total = [], 0, 0.0
    for k in range(episodes):
        t0 = time.perf_counter()
        m = run_episode(1000 + k, config, policy)
        dt = time.perf_counter() - t0
        steps = m.ticks / 3
        rates.append(steps / dt)
        steps_total += steps
        t_total += dt
    out = {"decision_steps_per_s": steps_total / t_total,
           "median_episode_steps_per_s": float(np.median(rates)),
           "episodes": episodes, "shield": config.shield, "policy": policy_name,
           "reference_loop_ms": reference_loop_ms()}
    if batch > 1:
        from v2x_mass.simulator.batch import episodes as batched
        t0 = time.perf_counter()
        ms = batched.run(list(range(1000, 1000 + episodes)), config, policy, batch)
        dt = time.perf_counter() - t0
        rate = sum(m.ticks / 3 for m in ms) / dt
        out.update(batch=batch, batched_decision_steps_per_s=rate,
                   batched_over_scalar=rate / out["decision_steps_per_s"])
    return out


def bench_batch(seeds: int = 200, batch: int = 32, shields=("none", "hss", "mass"),
                policies=("random", "rule"), first_seed: int = 1000, progress=None,
                profiles=("provable",)) -> dict:
    """The batched simulator against the scalar runner on the same episodes: for every
    (profile, shield, policy) the episodes whose every metric (digest included) is equal, the
    fields that differ where one is not, and both wall times and their ratio (same run)."""
    from v2x_mass.config import EpisodeConfig
    from v2x_mass.policy import make_policy, resolve
    from v2x_mass.simulator.batch import episodes as batched
    from v2x_mass.simulator.runner import run_episode

    rows = []
    for profile, shield, name in ((p, s, n) for p in profiles for s in shields
                                  for n in policies):
        config = EpisodeConfig(shield=shield, profile=profile)
        ids = list(range(first_seed, first_seed + seeds))
        t0 = time.perf_counter()
        name_here = resolve(name, config.profile.name)      # best: the profile's bundle
        scalar = [run_episode(s, config, make_policy(name_here)).to_dict() for s in ids]
        t1 = time.perf_counter()
        fast = [m.to_dict() for m in batched.run(ids, config, make_policy(name_here), batch)]
        t2 = time.perf_counter()
        differ = sorted({k for a, b in zip(scalar, fast) for k in a if a[k] != b[k]})
        equal = sum(a == b for a, b in zip(scalar, fast))
        rows.append({"profile": profile, "shield": shield, "policy": name_here, "episodes": seeds,
                     "equal": equal, "differing_fields": differ, "scalar_s": t1 - t0,
                     "batched_s": t2 - t1, "batched_over_scalar": (t1 - t0) / (t2 - t1)})
        if progress is not None:
            progress(rows[-1])
    return {"batch": batch, "first_seed": first_seed, "cases": rows,
            "all_equal": all(r["equal"] == r["episodes"] for r in rows)}


def _random_episodes(n_episodes: int, seed: int, shield_mode: str, on_tick) -> None:
    """Run random-policy episodes in-process, calling on_tick(episode) after every tick."""
    from v2x_mass.simulator.runner import Episode, EpisodeConfig
    from v2x_mass.policy import RandomPolicy

    for s in range(n_episodes):
        ep = Episode(seed + s, EpisodeConfig(shield=shield_mode))
        pols = {i: RandomPolicy() for i in ep.world.cav_ids}
        for i, p in pols.items():
            p.reset(seed + s, i)
        while not ep.done:
            ep.step_decision({i: pols[i].act(None) for i in ep.world.cav_ids}, on_tick)


def recorded_shield_calls(n_episodes: int = 3, shield_mode: str = "mass") -> list:
    """(ego, nominal accel, fronts) of every shield call in a few random-policy episodes."""
    calls = []

    def hook(ep):
        calls.extend(c.last_call[:3] for c in ep.cores.values() if c.last_call)
    _random_episodes(n_episodes, 500, shield_mode, hook)
    return calls


def _latency(fn, calls, n: int) -> np.ndarray:
    out = np.empty(n)
    pc = time.perf_counter_ns
    m = len(calls)
    for k in range(n):
        ego, a, fronts = calls[k % m]
        t0 = pc()
        fn(ego, a, fronts)
        out[k] = pc() - t0
    return out / 1000.0


def bench_shield(n_calls: int) -> dict:
    """Per-call latency of one shield call (rows + solve), closed form and Clarabel."""
    from v2x_mass import shield

    calls = recorded_shield_calls()
    closed = _latency(shield.safe_input, calls, n_calls)
    qp = shield.ClarabelQP()
    clar = _latency(lambda e, a, f: shield.safe_input(e, a, f, qp), calls, min(n_calls, 20_000))
    gap = mean_joint_gap(n_episodes=2)
    return {"p50_us": float(np.median(closed)), "p99_us": float(np.percentile(closed, 99)),
            "clarabel_p50_us": float(np.median(clar)),
            "clarabel_p99_us": float(np.percentile(clar, 99)),
            "clarabel_over_closed_p50": float(np.median(clar) / np.median(closed)),
            "calls": n_calls, "recorded_instances": len(calls), "joint_gap": gap,
            "reference_loop_ms": reference_loop_ms()}


def mean_joint_gap(n_episodes: int = 2, seed: int = 700) -> dict:
    """Joint-gap statistics over random-policy MASS episodes (every 5th tick)."""
    from v2x_mass.joint import tick_gap

    gaps, viol = [], []

    def hook(e):
        if e.tick % 5 == 0:
            r = tick_gap({i: c.last_call for i, c in e.cores.items() if c.last_call})
            if r is not None:
                gaps.append(r[0])
                viol.append(r[1])
    _random_episodes(n_episodes, seed, "mass", hook)
    return {"ticks": len(gaps), "mean": float(np.mean(gaps)) if gaps else 0.0,
            "max": float(np.max(gaps)) if gaps else 0.0,
            "max_decentralised_violation": float(np.max(viol)) if viol else 0.0}


def eleven_cav_seeds(n: int) -> list[int]:
    """The first `n` seeds whose dense scenario has 11 CAVs (the runtime benchmarks' seeds)."""
    from v2x_mass.simulator.scenario import generate
    return [s for s in range(2000) if len(generate("dense", s)) == 11][:n]


def topology_depths(seeds: list[int], config) -> list[int]:
    """Every tick's depth of the interaction topology (the longest chain of parents, in
    vehicles: 1 when no CAV waits for another), from the in-process runner with the rule policy
    on `seeds`: the same ticks as a lockstep run of the same seeds (equal digests)."""
    from v2x_mass.simulator.runner import run_episode
    from v2x_mass.policy import RulePolicy

    depths = []

    def hook(ep):
        parents = {i: (c.plan.parents if c.plan is not None else ()) for i, c in ep.cores.items()}
        memo: dict[int, int] = {}

        def depth(i: int, seen=()) -> int:
            if i not in memo:
                up = [p for p in parents.get(i, ()) if p not in seen]
                memo[i] = 1 + max((depth(p, (*seen, i)) for p in up), default=0)
            return memo[i]
        depths.append(max((depth(i) for i in parents), default=0))
    for s in seeds:
        run_episode(s, config, RulePolicy(), on_tick=hook)
    return depths


def latency_by_depth(latencies_ms: list[float], depths: list[int]) -> dict:
    """Tick latency p50 per topology depth, and the least-squares line through every tick
    (ms per hop: the cost of one more parent on the critical path)."""
    n = min(len(latencies_ms), len(depths))
    lat, dep = np.array(latencies_ms[:n]), np.array(depths[:n])
    per = {int(d): {"ticks": int((dep == d).sum()), "p50_ms": float(np.median(lat[dep == d]))}
           for d in np.unique(dep)}
    slope, intercept = (np.polyfit(dep, lat, 1) if len(np.unique(dep)) > 1
                        else (float("nan"), float(np.median(lat))))
    return {"per_depth": per, "ms_per_hop": float(slope), "ms_at_depth_0": float(intercept),
            "ticks": n}


def bench_runtime(episodes: int = 3, probe_rounds: int = 300,
                  concurrent=(1, 2, 4, 8)) -> dict:
    """11 agents. Real-time mode (15 Hz wall-clock ticks): tick resolution latency, from the
    tick's start until every CAV's safe input is published (`tick_latency_*`), and until every
    command is in at the world (`command_latency_*`, one transport leg more), over `episodes`
    episodes (300 ticks each, every tick counted, the first ones of a fresh Zenoh session
    included), with the agents in one process, in two (6 + 5: V2V crosses processes, so
    signatures are really made and checked), and one process per agent (1 episode), each plain
    (an open router, nothing signed), signed (an open router, signed V2V and world links) and
    secure (signed, and the router's access rules: the default of `run`). Lockstep: episode
    wall time against the in-process runner, same seeds, and (one process per agent) tick
    latency per depth of the interaction topology with the fitted cost per hop. Beside them,
    in the same run, the relay-chain probe (`tools.chain`: a token through 11 processes, no
    work), and the figures as ratios to it; `concurrent`: how many lockstep runs at once on
    one router (`concurrent_runs`). Also the cost of one signature and one verification."""
    from v2x_mass.simulator.runner import EpisodeConfig, run_episode
    from v2x_mass.tools import run as rt
    from v2x_mass.tools.chain import chain_probe
    from v2x_mass.policy import RulePolicy

    seeds = eleven_cav_seeds(episodes)
    config = EpisodeConfig(shield="mass")
    out = {"agents": 11, "episodes": episodes, "policy": "rule", "ticks_per_episode": 300}
    out["probe"] = chain_probe(11, probe_rounds)
    t0 = time.perf_counter()
    for s in seeds:
        run_episode(s, config, RulePolicy())
    inproc = (time.perf_counter() - t0) / len(seeds)
    out["inprocess_episode_s"] = inproc

    def once(processes, realtime, secure, run_seeds, access_control=True, per_tick=False):
        return rt.local_run(config, "rule", run_seeds, processes, secure=secure,
                            realtime=realtime, access_control=access_control,
                            per_tick=per_tick)["runtime"]

    keep = ("tick_latency_p50_ms", "tick_latency_p99_ms", "tick_latency_max_ms",
            "command_latency_p50_ms", "command_latency_p99_ms", "sense_published_p50_ms",
            "late_commands", "overruns", "transport_faults", "security", "access", "cpu")
    layouts = (("one_process", 1, seeds), ("two_processes", 2, seeds),
               ("process_per_agent", 11, seeds[:1]))
    # plain (open router, nothing signed); signed (open router); secure (signed, and the
    # router's access rules: the default)
    variants = (("", False, False), ("_signed", True, False), ("_secure", True, True))
    for label, processes, run_seeds in layouts:
        for suffix, secure, access_control in variants:
            r = once(processes, True, secure, run_seeds, access_control)
            out[f"realtime_{label}{suffix}"] = {"episodes": len(run_seeds),
                                                **{k: r[k] for k in keep}}
    depths = topology_depths(seeds, config)      # the same ticks in every lockstep run
    for label, processes, _ in layouts[::2]:
        for suffix, secure in (("", False), ("_secure", True)):
            r = once(processes, False, secure, seeds, per_tick=True)
            row = {"episode_s": r["wall_s"] / len(seeds),
                   "ratio_to_inprocess": r["wall_s"] / len(seeds) / inproc,
                   "tick_latency_p50_ms": r["tick_latency_p50_ms"],
                   "tick_latency_p99_ms": r["tick_latency_p99_ms"], "cpu": r["cpu"]}
            if processes > 1:
                row["by_depth"] = latency_by_depth(r["tick_latency_ms"], depths)
            out[f"lockstep_{label}{suffix}"] = row
    out["main_job"] = main_job()
    out["cpu_bound"] = cpu_bound(out["lockstep_process_per_agent_secure"], out["probe"],
                                 processes=out["agents"])
    out.update(crypto_costs())
    for k in ("tick_latency_p50_ms", "tick_latency_p99_ms", "command_latency_p99_ms"):
        out[k] = out["realtime_one_process"][k]
    for label, _, _ in layouts:
        base = out[f"realtime_{label}"]["tick_latency_p99_ms"]
        out[f"signed_over_plain_{label}_p99"] = (
            out[f"realtime_{label}_signed"]["tick_latency_p99_ms"] / base)
        out[f"access_over_signed_{label}_p99"] = (
            out[f"realtime_{label}_secure"]["tick_latency_p99_ms"]
            / out[f"realtime_{label}_signed"]["tick_latency_p99_ms"])
    probe = out["probe"]
    out["over_probe"] = {
        "process_per_agent_secure_p99": (out["realtime_process_per_agent_secure"]
                                         ["tick_latency_p99_ms"] / probe["chain_p99_ms"]),
        "process_per_agent_p99": (out["realtime_process_per_agent"]["tick_latency_p99_ms"]
                                  / probe["chain_p99_ms"]),
        "lockstep_ms_per_hop": (out["lockstep_process_per_agent"]["by_depth"]["ms_per_hop"]
                                / probe["per_hop_p50_ms"])}
    if concurrent:
        out["concurrent"] = concurrent_runs(concurrent)
    return out


def main_job(runs: int = 2) -> list[dict]:
    """The README's main job, `v2x-mass run --json` (one dense episode, the defaults: one agent
    process per CAV, signed, the router's access rules), as a user runs it: the command's wall
    time, start-up and exit included, and the episode's (`wall_s` of its document) [s]."""
    out = []
    for _ in range(runs):
        t0 = time.perf_counter()
        p = subprocess.run([sys.executable, "-m", "v2x_mass.tools.cli", "run", "--json"],
                           capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if p.returncode != 0:
            raise RuntimeError(f"the main job failed (exit {p.returncode}): "
                               f"{p.stderr.strip().splitlines()[-1:]}")
        rt = json.loads(p.stdout)["runtime"]
        out.append({"command_s": wall, "episode_s": rt["wall_s"],
                    "around_episode_s": wall - rt["wall_s"], "cpu": rt["cpu"]})
    return out


def cpu_bound(row: dict, probe: dict, processes: int) -> dict:
    """Whether a lockstep layout's ticks are bound by this machine's cores: the CPU time the
    processes spend per tick over the cores there are gives the fastest tick the machine can
    run, whatever the transport's latency; against the probe, the CPU an agent process spends
    per tick beside a relay's per round."""
    cores = os.cpu_count() or 1
    cpu = row["cpu"]
    per_tick = cpu["agents_ms_per_tick"] + cpu["world_ms_per_tick"]
    agent = cpu["agents_ms_per_tick"] / processes
    return {"cores": cores, "cpu_ms_per_tick": per_tick,
            "fastest_tick_ms": per_tick / cores, "tick_p50_ms": row["tick_latency_p50_ms"],
            "cores_busy": cpu["cores_busy"],
            "agent_process_cpu_ms_per_tick": agent,
            "relay_cpu_ms_per_round": probe["cpu_ms_per_relay_round"],
            "agent_over_relay": agent / probe["cpu_ms_per_relay_round"],
            "received_per_tick": cpu["received_per_tick"],
            "received_per_agent_tick": cpu["received_per_tick"] / processes,
            "verified_per_agent_tick": cpu["verified_per_tick"] / processes}


def concurrent_runs(counts=(1, 2, 4, 8)) -> dict:
    """`n` lockstep runs at once on one router, for each n in `counts`: distinct run ids, each
    a world process (`v2x-mass world`, a router of its own linked to the shared one) and two
    agent processes (6 + 5 CAVs) that are clients of the shared router (`v2x-mass router`), so
    every V2V message of every run crosses it; plain (`--insecure`: one open router serves
    every run; the access rules and signatures are one run's). Tick latency p50 / p99 (median
    over the runs) and the episode's wall time per n; every run's digest against the in-process
    runner's."""
    import json as _json
    import os
    import subprocess
    import sys

    from v2x_mass.simulator.runner import EpisodeConfig, run_episode
    from v2x_mass.tools.run import free_port
    from v2x_mass.policy import RulePolicy

    cli = [sys.executable, "-m", "v2x_mass.tools.cli"]
    seeds = eleven_cav_seeds(max(counts))
    config = EpisodeConfig(shield="mass")
    reference = {s: run_episode(s, config, RulePolicy()).digest for s in seeds}
    out = {"layout": "2 agent processes per run, one shared router", "policy": "rule"}
    central = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen(cli + ["router", "--listen", central, "--insecure"],
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        time.sleep(1.0)
        for n in counts:
            worlds, agents = [], []
            for k in range(n):
                run = f"{os.urandom(3).hex()}c{n}x{k}"
                worlds.append(subprocess.Popen(
                    cli + ["world", "--run", run, "--listen", f"tcp/127.0.0.1:{free_port()}",
                           "--connect", central, "--vehicles", "0-10", "--seed",
                           str(seeds[k]), "--policy", "rule", "--insecure",
                           "--json", "--allow-degraded"],
                    stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True))
                agents += [subprocess.Popen(
                    cli + ["spawn", "--run", run, "--connect", central, "--vehicles", g,
                           "--insecure"],
                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
                    for g in ("0-5", "6-10")]
            docs = [_json.loads(w.communicate(timeout=1800)[0]) for w in worlds]
            for a in agents:
                a.wait(timeout=60)
            rts = [d["runtime"] for d in docs]
            out[f"runs_{n}"] = {
                "tick_latency_p50_ms": float(np.median([r["tick_latency_p50_ms"] for r in rts])),
                "tick_latency_p99_ms": float(np.median([r["tick_latency_p99_ms"] for r in rts])),
                "episode_s": float(np.median([r["wall_s"] for r in rts])),
                "transport_faults": sum(r["transport_faults"] for r in rts),
                "rejected": sum(sum(r["rejected"].values()) for r in rts),
                "digests_equal": all(d["episodes"][0]["digest"] == reference[seeds[k]]
                                     for k, d in enumerate(docs))}
    finally:
        router.terminate()
        router.wait(timeout=10)
    return out


def bench_seek(hours: float = 1.0, seeks: int = 50, path: str = "runs/bench-seek.mcap") -> dict:
    """Seek latency in a recording of `hours` of virtual time. The recording is made in-process
    (and reused when it exists): dense episodes (MASS, random policy, seeds 0, 1, ...), every
    V2V message the cores emit written through the same Recorder as a live run."""
    from pathlib import Path

    from mcap.reader import make_reader

    from v2x_mass.dynamics import TICKS_PER_EPISODE, DT_S

    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    episodes = max(1, int(round(hours * 3600 / (TICKS_PER_EPISODE * DT_S))))
    stamp = p.with_suffix(".episodes")
    t0 = time.perf_counter()
    reused = p.is_file() and stamp.is_file() and stamp.read_text() == str(episodes)
    if not reused:
        _make_seek_recording(p, episodes)
        stamp.write_text(str(episodes))
    made_s = time.perf_counter() - t0
    span_ns = int(episodes * (TICKS_PER_EPISODE * DT_S + 1.0) * 1e9)
    rng = np.random.default_rng(0)
    lat, warm = [], []
    for t in rng.integers(0, span_ns, size=seeks):
        s0 = time.perf_counter()
        with p.open("rb") as fh:            # open the file, read its index, seek
            r = make_reader(fh)
            next(r.iter_messages(starting_at=int(t)), None)
        lat.append((time.perf_counter() - s0) * 1000.0)
    with p.open("rb") as fh:                # seeks in a recording already open (as replay does)
        r = make_reader(fh)
        messages = sum(s.message_count for s in [r.get_summary().statistics])
        for t in rng.integers(0, span_ns, size=seeks):
            s0 = time.perf_counter()
            next(r.iter_messages(starting_at=int(t)), None)
            warm.append((time.perf_counter() - s0) * 1000.0)
    lat, warm = np.array(lat), np.array(warm)
    return {"recording": str(p), "virtual_hours": episodes * TICKS_PER_EPISODE * DT_S / 3600,
            "episodes": episodes, "messages": messages, "reused": reused,
            "file_mb": p.stat().st_size / 1e6, "made_in_s": made_s, "seeks": seeks,
            "seek_p50_ms": float(np.median(lat)), "seek_p99_ms": float(np.percentile(lat, 99)),
            "seek_open_reader_p50_ms": float(np.median(warm)),
            "seek_open_reader_p99_ms": float(np.percentile(warm, 99))}


def _make_seek_recording(p, episodes: int) -> None:
    import json as _json

    from v2x_mass.config import to_builtins
    from v2x_mass.simulator.runner import Episode, EpisodeConfig
    from v2x_mass.tools.record import Recorder
    from v2x_mass import messages as m
    from v2x_mass.policy import RandomPolicy

    rec = Recorder(p, {"run": "bench", "seeds": _json.dumps(list(range(episodes))),
                       "shield": "mass", "policy": "random"})
    for e in range(episodes):
        ep = Episode(e, EpisodeConfig(shield="mass"))
        rec.on_sample(keyspace.control("bench"), m.encode(m.EpisodeStart(
            run="bench", episode=e, seed=e, cavs=list(ep.world.cav_ids), policy="random",
            config=to_builtins(ep.config))))
        ep.tap = lambda key, data: rec.on_sample(keyspace.key("bench", key), data)
        pols = {i: RandomPolicy() for i in ep.world.cav_ids}
        for i, pol in pols.items():
            pol.reset(e, i)
        while not ep.done:
            ep.step_decision({i: pols[i].act(None) for i in ep.world.cav_ids})
    rec.close()


def crypto_costs(n: int = 2000) -> dict:
    """Median cost of signing and verifying one V2V envelope (ECDSA P-256), and of Ed25519."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    from v2x_mass import messages as m
    from v2x_mass import security

    auth, k = security.new_key(), security.new_key()
    signer = security.Signer("b", k, security.issue(auth, "b", 1, k))
    ver = security.Verifier("b", auth.public_key())
    payload = m.encode(m.SafeInput(x=0.0, y=0.0, sender=1, tick=5, seq=9, send_time=0.3, accel=1.0,
                                   next_speed=20.0, steering=0.0))
    env = signer.wrap(0, payload)
    ver.unwrap(env, 0)

    def med(fn):
        ts = []
        for _ in range(n):
            t0 = time.perf_counter_ns()
            fn()
            ts.append(time.perf_counter_ns() - t0)
        return float(np.median(ts)) / 1000.0
    ed = Ed25519PrivateKey.generate()
    sig = ed.sign(payload)
    return {"sign_us": med(lambda: signer.wrap(0, payload)),
            "verify_us": med(lambda: ver.unwrap(env, 0)),
            "ed25519_sign_us": med(lambda: ed.sign(payload)),
            "ed25519_verify_us": med(lambda: ed.public_key().verify(sig, payload)),
            "envelope_bytes": len(env), "payload_bytes": len(payload)}


def bench_train(controller: str = "marl-mass", updates: int = 3, profile: str = "provable",
                target_episodes: int = 20_000, workers: int = 2, batch: int = 32) -> dict:
    """`_train_throughput` on the scalar path with `workers` rollout workers (the baseline) and
    batched (`batch` episodes at a time, in this process), in the same run: their episodes per
    second, the ratio `batched_over_scalar`, and the projections; plus the batched simulator's
    memory at B = 256."""
    scalar = _train_throughput(controller, updates, profile, target_episodes, workers, 1)
    out = {"scalar": scalar, "reference_loop_ms": reference_loop_ms()}
    if batch > 1:
        batched = _train_throughput(controller, updates, profile, target_episodes, workers,
                                    batch)
        out.update(batched=batched, batched_over_scalar=(
            scalar["wall_s_per_episode_with_evals"] / batched["wall_s_per_episode_with_evals"]),
            batched_memory=batch_memory(256),
            lockstep=_lockstep_throughput(updates, target_episodes, batch=max(batch, 40),
                                          workers=workers))
        out["lockstep_over_scalar"] = (scalar["wall_s_per_episode_with_evals"]
                                       / out["lockstep"]["wall_s_per_episode_with_evals"])
    return out


def _lockstep_throughput(updates: int, target_episodes: int, batch: int = 40,
                         controllers=("marl-mass", "marl-hss"), seeds=range(5),
                         workers: int = 2) -> dict:
    """The paper budget's shape: MARL-MASS and MARL-HSS x 5 seeds trained in lockstep
    (`mappo.train_lockstep`, the runs dealt over `workers` processes as `train` does): the
    median wall time of a round (every run's update: rollouts and learning, the processes at
    once), of an evaluation round (one process's share of the runs' `eval_episodes`, batched,
    in this process), and the projection for every run to `target_episodes`."""
    import shutil
    import tempfile
    from pathlib import Path

    from v2x_mass.simulator.mappo import TrainConfig, train_lockstep

    import csv

    from v2x_mass.config import EpisodeConfig
    from v2x_mass.policy import make_policy
    from v2x_mass.simulator.batch import episodes as batched
    from v2x_mass.simulator.rewards import REWARDS

    out = Path(tempfile.mkdtemp(prefix="v2x-mass-bench-lockstep-"))
    try:
        runs = [(TrainConfig(controller=c, seed=s, episodes=(updates + 1) * 4,
                             eval_every=10 ** 9), out / f"{c}-s{s}")
                for c in controllers for s in seeds]
        share = -(-len(runs) // workers)        # runs per process (the first's, the most)
        train_lockstep(runs, batch=batch, workers=workers)
        walls = []                              # a round's wall time: each process's rows
        for _, out_k in runs[:workers]:
            with (out_k / "metrics.csv").open(newline="") as f:
                walls += list(np.diff([float(r["wall_s"]) for r in csv.DictReader(f)]))
        round_s = float(np.median(walls))
    finally:
        shutil.rmtree(out, ignore_errors=True)
    c = TrainConfig()                          # an evaluation round: a process's episodes
    n = len(controllers) * len(seeds)
    t0 = time.perf_counter()
    batched.run(list(range(10_000_000, 10_000_000 + share * c.eval_episodes)),
                EpisodeConfig(shield="mass"), make_policy("best"), batch,
                reward=REWARDS["custom"],
                shields=["mass", "hss"] * (share * c.eval_episodes // 2)
                + ["mass"] * (share * c.eval_episodes % 2))
    eval_round_s = time.perf_counter() - t0
    per_episode = round_s / (c.episodes_per_update * n)
    evals = target_episodes // c.eval_every
    projected = target_episodes * n * per_episode + evals * max(eval_round_s, 0.0)
    return {"runs": n, "processes": workers, "batch": batch, "rounds": updates,
            "round_s": round_s,
            "run_episodes_per_s": 1.0 / per_episode,
            "eval_round_s": eval_round_s,
            "wall_s_per_episode_with_evals": projected / (target_episodes * n),
            "projected_hours_all_runs": projected / 3600.0, "projected_for_episodes": target_episodes}


def batch_memory(b: int) -> dict:
    """Peak memory [MB] numpy and Python allocate for `b` dense MASS episodes stepped
    together (tracemalloc; three decisions), and the peak resident size of this process."""
    import resource
    import tracemalloc

    from v2x_mass.config import EpisodeConfig
    from v2x_mass.policy import make_policy
    from v2x_mass.simulator.batch.episodes import Group
    from v2x_mass.simulator.world import World

    config = EpisodeConfig(shield="mass")
    tracemalloc.start()
    try:
        seeds = list(range(5000, 5000 + b))
        g = Group(seeds, config, [World("dense", s) for s in seeds], make_policy("random"), True)
        for _ in range(3):
            g.step_decision(np.ones(g.x.shape, dtype=np.int64))
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return {"episodes": b, "peak_traced_mb": peak / 1e6,
            "max_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1e3}


def _train_throughput(controller: str, updates: int, profile: str, target_episodes: int,
                      workers: int, batch: int = 1) -> dict:
    """Training throughput on this machine: decision steps per second in rollouts, updates per
    second, and the projected wall time of a `target_episodes` run (its evaluations included:
    `eval_episodes` greedy episodes every `eval_every`, timed here too). A throwaway run in a
    temporary folder; `updates` updates of `episodes_per_update` episodes each."""
    import shutil
    import tempfile
    from pathlib import Path

    from v2x_mass.simulator.mappo import Trainer, TrainConfig, evaluate_actor, export_actor

    config = TrainConfig(controller=controller, seed=0, episodes=updates * 4, profile=profile)
    out = Path(tempfile.mkdtemp(prefix="v2x-mass-bench-train-"))
    try:
        tr = Trainer(config, out, workers, batch=batch)
        if tr.batch == 1 and workers > 1:       # start the workers outside the timing
            list(tr.pool().map(abs, range(workers)))
        rows = []
        try:
            for _ in range(updates):
                t0 = time.perf_counter()
                tr.update()
                rows.append({**tr.timing, "wall_s": time.perf_counter() - t0})
            export_actor(tr.actor, out / "actor.npz")
            t0 = time.perf_counter()
            evaluate_actor(out / "actor.npz", config.shield, config.eval_episodes,
                           seed=10_000_000, profile=profile,
                           pool=tr.pool() if tr.batch == 1 else None, batch=tr.batch)
            eval_episode_s = (time.perf_counter() - t0) / config.eval_episodes
        finally:
            tr.close()
    finally:
        shutil.rmtree(out, ignore_errors=True)
    episodes = updates * config.episodes_per_update
    roll = sum(r["rollout_s"] for r in rows)
    learn = sum(r["learn_s"] for r in rows)
    wall = sum(r["wall_s"] for r in rows)
    steps = sum(r["decision_steps"] for r in rows)
    per_episode = wall / episodes
    evals = target_episodes // config.eval_every * config.eval_episodes
    projected = target_episodes * per_episode + evals * eval_episode_s
    return {"controller": controller, "profile": profile, "workers": workers,
            "batch": tr.batch, "updates": updates,
            "episodes": episodes, "episodes_per_update": config.episodes_per_update,
            "decision_steps_per_s": steps / roll,
            "agent_steps_per_s": sum(r["agent_steps"] for r in rows) / roll,
            "updates_per_s": updates / wall, "rollout_share": roll / wall,
            "update_share": learn / wall,
            "learn_s_per_update": learn / updates, "wall_s_per_episode": per_episode,
            "episodes_per_s": 1.0 / per_episode,
            "eval_s_per_episode": eval_episode_s,
            "wall_s_per_episode_with_evals": projected / target_episodes,
            "projected_hours": projected / 3600.0, "projected_minutes": projected / 60.0,
            "projected_for_episodes": target_episodes,
            "median_update_s": float(np.median([r["wall_s"] for r in rows]))}


def bench_scale(sizes=(11, 100, 1000), faults: str = "range=300m", episodes=None,
                distributed: int = 100, processes: int = 10, progress=None) -> dict:
    """The corridor as the fleet grows. In-process: decision steps per second and time per
    vehicle-tick [us] for each N (random policy, MASS, the barrier invariants on; episodes per
    N: 5 / 2 / 1 for N <= 11 / <= 100 / more unless `episodes` says), and the per-vehicle cost
    ratio of the largest N to the one before. Distributed (`distributed` CAVs in `processes`
    agent processes, lockstep, signed, access rules on; 0 skips it): the States each vehicle
    heard per tick (mean, max) against N - 1 (what all-to-all delivers), the samples each
    process received per vehicle-tick, and its digest against the in-process run's."""
    from v2x_mass.simulator.runner import EpisodeConfig, run_episode
    from v2x_mass.policy import make_policy

    spec = parse_faults(faults)
    policy = make_policy("random")
    out: dict = {"faults": faults, "policy": "random", "shield": "mass", "sizes": {}}
    for n in sizes:
        config = EpisodeConfig(traffic=f"corridor:{n}", shield="mass", faults=spec)
        k = episodes or (5 if n <= 11 else 2 if n <= 100 else 1)
        per_vt, steps, wall = [], 0.0, 0.0
        for e in range(k):
            t0 = time.perf_counter()
            m = run_episode(2000 + e, config, policy)
            dt = time.perf_counter() - t0
            per_vt.append(dt / (m.ticks * m.n_cavs) * 1e6)
            steps += m.ticks / 3
            wall += dt
            if progress is not None:
                progress(f"corridor:{n} episode {e + 1}/{k}: {dt:.1f} s")
        out["sizes"][str(n)] = {"episodes": k, "decision_steps_per_s": steps / wall,
                                "vehicle_tick_us_median": float(np.median(per_vt)),
                                "vehicle_tick_us": per_vt}
    if len(sizes) >= 2:
        a, b = out["sizes"][str(sizes[-2])], out["sizes"][str(sizes[-1])]
        out[f"per_vehicle_cost_ratio_{sizes[-1]}_to_{sizes[-2]}"] = (
            b["vehicle_tick_us_median"] / a["vehicle_tick_us_median"])
    if distributed:
        from v2x_mass.tools.run import local_run
        config = EpisodeConfig(traffic=f"corridor:{distributed}", shield="mass", faults=spec)
        t0 = time.perf_counter()
        doc = local_run(config, "random", [2000], processes=processes)
        wall = time.perf_counter() - t0
        inproc = run_episode(2000, config, policy).digest
        rt = doc["runtime"]
        load = rt["v2v_load"]
        out["distributed"] = {
            "cavs": distributed, "processes": rt["processes"], "mode": "lockstep",
            "security": rt["security"], "access": rt["access"], "wall_s": wall,
            "states_heard_per_vehicle_tick_mean": load["states_heard_per_vehicle_tick"],
            "states_heard_per_vehicle_tick_max": load["states_heard_max"],
            "all_to_all_per_vehicle_tick": distributed - 1,
            "samples_received_per_vehicle_tick": load["received_per_vehicle_tick"],
            "transport_faults": rt["transport_faults"],
            "digest": doc["episodes"][0]["digest"], "in_process_digest": inproc,
            "digests_equal": doc["episodes"][0]["digest"] == inproc}
    return out
