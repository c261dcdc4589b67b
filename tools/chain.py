"""The physical-limit probe beside `bench runtime`: a token relayed through N agent-like processes.

Each relay process is a Zenoh client of one router on loopback, using the project's own
transport (`v2x_mass.transport.ZenohBus`: the same session configuration, the same bridge into
asyncio) and nothing else: on a sample of `probe/<run>/<i>` it publishes the same bytes on
`probe/<run>/<i+1>`. The driver (a client in this process, beside the router) sends a 200-byte
token at 15 Hz and times its return: N + 1 client -> router -> client hops, one per tick, as a
tick's critical path through a chain of parents would take with no work at all. What the
runtime costs beyond this is overhead (DESIGN: the speed of the wire).
"""

from __future__ import annotations

import asyncio
import multiprocessing as mp
import os
import time

import numpy as np

TOKEN_BYTES = 200
RATE_HZ = 15.0
WARMUP_ROUNDS = 20


def _relay(i: int, endpoint: str, run: str, ready, cpu) -> None:
    """One relay process (spawned): forward probe/<run>/<i> to probe/<run>/<i+1> until 'stop';
    `cpu` (a shared double): the process's CPU time from ready to stop [s], every thread."""
    from v2x_mass.transport import ZenohBus

    async def main():
        bus = await ZenohBus.open(connect=[endpoint], mode="client")
        out = f"probe/{run}/{i + 1}"
        bus.prepare([out])
        done = asyncio.Event()

        def on(_key: str, payload: bytes) -> None:
            bus.publish(out, payload)
            if payload == b"stop":
                done.set()
        bus.subscribe(f"probe/{run}/{i}", on)
        cpu0 = time.process_time()
        ready.set()
        try:
            await done.wait()
        finally:
            cpu.value = time.process_time() - cpu0
            bus.close()
    asyncio.run(main())


def chain_probe(processes: int = 11, rounds: int = 300) -> dict:
    """One-way time of the token through `processes` relays (p50/p99 ms, per hop)."""
    return asyncio.run(_probe(processes, rounds))


async def _probe(processes: int, rounds: int) -> dict:
    from v2x_mass.tools.run import free_port
    from v2x_mass.transport import ZenohBus

    run = os.urandom(4).hex()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = ZenohBus(listen=[endpoint], mode="router")
    ctx = mp.get_context("spawn")
    ready = [ctx.Event() for _ in range(processes)]
    cpu = [ctx.Value("d", 0.0) for _ in range(processes)]
    procs = [ctx.Process(target=_relay, args=(i, endpoint, run, ready[i], cpu[i]), daemon=True)
             for i in range(processes)]
    driver = None
    try:
        for p in procs:
            p.start()
        for e in ready:
            if not await asyncio.to_thread(e.wait, 60.0):
                raise RuntimeError("a relay of the chain probe did not come up within 60 s")
        driver = await ZenohBus.open(connect=[endpoint], mode="client")
        back: asyncio.Queue = asyncio.Queue()
        driver.subscribe(f"probe/{run}/{processes}", lambda _k, p: back.put_nowait(p))
        first = f"probe/{run}/0"
        driver.prepare([first])
        await asyncio.sleep(0.5)          # the subscriptions reach the router
        token, out = b"x" * TOKEN_BYTES, []
        for r in range(rounds + WARMUP_ROUNDS):
            t0 = time.perf_counter()
            driver.publish(first, token)
            await asyncio.wait_for(back.get(), 10.0)
            if r >= WARMUP_ROUNDS:
                out.append((time.perf_counter() - t0) * 1000.0)
            await asyncio.sleep(1.0 / RATE_HZ)
        driver.publish(first, b"stop")
        await asyncio.wait_for(back.get(), 10.0)
    finally:
        if driver is not None:
            driver.close()
        for p in procs:
            p.join(10)
            if p.is_alive():
                p.kill()
        router.close()
    v = np.array(out)
    hops = processes + 1
    p50 = float(np.median(v))
    relayed = (rounds + WARMUP_ROUNDS + 1) * processes        # every relay, every round, stop
    return {"processes": processes, "hops": hops, "rounds": rounds,
            "chain_p50_ms": p50, "chain_p99_ms": float(np.percentile(v, 99)),
            "per_hop_p50_ms": p50 / hops,
            # a relay process's CPU time per round: one message in, one out, and its session's
            # and loop's upkeep between rounds (every thread) [ms]
            "cpu_ms_per_relay_round": sum(c.value for c in cpu) / relayed * 1e3}
