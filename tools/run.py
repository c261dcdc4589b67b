"""`v2x-mass run | spawn | world`: the distributed runtime from the command line.

`run` starts the world in this process and one agent process per CAV (or K CAVs per process),
all on loopback Zenoh, runs the episodes in lockstep and prints the same document as
`simulate` plus the runtime's counters. `spawn` starts only agents and `world` only the world,
against given endpoints, so that one run can span hosts.
"""

from __future__ import annotations

import asyncio
import os
import socket
import subprocess
import sys
import time

from simulator.metrics import summarise


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def groups_of(vehicles: list[int], processes: int | None, per_process: int | None) -> list[list[int]]:
    if per_process:
        return [vehicles[i:i + per_process] for i in range(0, len(vehicles), per_process)]
    n = processes or len(vehicles)
    n = max(1, min(n, len(vehicles)))
    return [vehicles[k::n] for k in range(n)]


def max_cavs(config, seeds: list[int]) -> int:
    from simulator.scenario import generate
    return max(sum(s.is_cav for s in generate(config.traffic, seed, config.mixed)) for seed in seeds)


async def world_main(config, policy: str, seeds: list[int], run_id: str, listen: list[str],
                     connect: list[str], vehicles: list[int], timeout_s: float,
                     start_agents=None, progress=None, realtime: bool = False) -> dict:
    from simulator.world_process import WorldServer
    from v2x_mass.transport import ZenohBus

    bus = ZenohBus(listen=listen, connect=connect, mode="router")
    procs = []
    try:
        server = WorldServer(bus, run_id, config, policy, timeout_s, realtime)
        if start_agents is not None:
            procs = start_agents()
        if not await server.wait_for_agents(vehicles, 60.0):
            missing = [v for v in vehicles if v not in server.alive]
            raise RuntimeError(f"agents for vehicles {missing} did not come up within 60 s")
        t0 = time.perf_counter()
        episodes = []
        for k, seed in enumerate(seeds):
            episodes.append(await server.episode(k, seed))
            if progress is not None:
                progress()
        wall = time.perf_counter() - t0
        server.shutdown()
        doc = {"episodes": [e.to_dict() for e in episodes], "summary": summarise(episodes),
               "runtime": {"mode": "realtime" if realtime else "lockstep", "run": run_id, "agents": len(vehicles),
                           "processes": len(procs) if procs else None,
                           "wall_s": wall, "faults": config.faults.text,
                           **server.runtime_summary(list(range(len(seeds))))}}
        await asyncio.sleep(0.05)
        return doc
    finally:
        _reap(procs)
        bus.close()


def _reap(procs) -> None:
    deadline = time.monotonic() + 10.0
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def spawn_agents(run_id: str, connect: str, groups: list[list[int]], timeout_s: float) -> list:
    env = dict(os.environ)
    return [subprocess.Popen(
        [sys.executable, "-m", "tools.cli", "spawn", "--run", run_id, "--connect", connect,
         "--vehicles", ",".join(map(str, g)), "--timeout", str(timeout_s)],
        env=env, stdin=subprocess.DEVNULL) for g in groups]


async def agents_main(run_id: str, vehicles: list[int], listen: list[str], connect: list[str],
                      timeout_s: float) -> None:
    from v2x_mass.agent import AgentProcess
    from v2x_mass.transport import ZenohBus

    bus = ZenohBus(listen=listen, connect=connect, mode="client")
    try:
        await AgentProcess(bus, run_id, vehicles, timeout_s).serve()
    finally:
        bus.close()


async def router_main(listen: list[str], connect: list[str]) -> None:
    """A plain Zenoh router (one per host) until SIGINT/SIGTERM."""
    import signal

    from v2x_mass.transport import ZenohBus

    bus = ZenohBus(listen=listen, connect=connect, mode="router")
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        bus.close()
