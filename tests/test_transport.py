"""Both buses match keys the same way: Zenoh's own matching (two real sessions on loopback) is
the reference for the in-memory bus."""

import asyncio
import socket
import time

import pytest

from v2x_mass.transport import InMemoryBus, ZenohBus, key_matches

CASES = [
    ("v2x/r/*/state", "v2x/r/3/state", True),
    ("v2x/r/*/state", "v2x/r/3/x/state", False),     # `*` is one chunk, never a `/`
    ("v2x/r/*", "v2x/r", False),
    ("v2x/r/**", "v2x/r/3/state", True),
    ("v2x/r/**/state", "v2x/r/state", True),          # `**`: zero chunks too
    ("v2x/r/**/state", "v2x/r/a/b/state", True),
    ("v2x/*/alive/*", "v2x/run/alive/3", True),
    ("v2x/r/1/state", "v2x/r/10/state", False),
    ("v2x/r/world/command/*", "v2x/r/world/command/4", True),
]


@pytest.mark.parametrize("expr,key,expected", CASES)
def test_in_memory_bus_matches_like_zenoh(expr, key, expected):
    bus = InMemoryBus()
    got = []
    bus.subscribe(expr, lambda k, p: got.append(k))
    bus.publish(key, b"x")
    assert key_matches(expr, key) is expected
    assert bus.has_subscribers(key) is expected and (got == [key]) is expected


def test_zenoh_matches_the_same_cases():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"

    async def main():
        router = ZenohBus(listen=[ep], mode="router")
        client = ZenohBus(connect=[ep], mode="client")
        got: list[str] = []
        try:
            for n, (expr, _, _) in enumerate(CASES):
                router.subscribe(f"t{n}/{expr}", lambda k, p: got.append(k))
            want = {f"t{n}/{k}" for n, (_, k, e) in enumerate(CASES) if e}
            deadline = time.monotonic() + 30.0
            while not want <= set(got) and time.monotonic() < deadline:
                for k in want - set(got):     # until each subscription has reached the client
                    client.publish(k, b"x")
                await asyncio.sleep(0.1)
            seen = {}
            for n, (_, key, _) in enumerate(CASES):
                seen[n] = client.has_subscribers(f"t{n}/{key}")
                if f"t{n}/{key}" not in want:
                    client.publish(f"t{n}/{key}", b"x")
            for _ in range(3):               # a round trip for any wrong delivery to show
                client.publish(f"t0/{CASES[0][1]}", b"x")
                await asyncio.sleep(0.05)
            return seen, set(got)
        finally:
            client.close()
            router.close()

    seen, got = asyncio.run(main())
    for n, (expr, key, expected) in enumerate(CASES):
        assert (f"t{n}/{key}" in got) is expected, (expr, key)
        assert seen[n] is expected, (expr, key)       # the matching status agrees



def test_a_router_linked_to_another_reaches_its_clients():
    """A world router that connects to a shared router (as `v2x-mass world --connect` does)
    reaches a client of the shared router as soon as it sees that client's liveliness token:
    what it publishes then arrives. (Opened without Zenoh's scouting wait, such a router
    published into the void in about half the tries, for good: `transport.zenoh_config`.)"""
    ports = []
    for _ in range(5):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            ports.append(s.getsockname()[1])
    shared, worlds = f"tcp/127.0.0.1:{ports[0]}", [f"tcp/127.0.0.1:{p}" for p in ports[1:]]

    async def main():
        hub = ZenohBus(listen=[shared], mode="router")
        client = ZenohBus(connect=[shared], mode="client")
        got: list[str] = []
        client.subscribe("*/control", lambda key, p: got.append(key))
        client.liveliness("agent/alive")
        routers, seen = [], {}
        try:
            for k, ep in enumerate(worlds):
                r = ZenohBus(listen=[ep], connect=[shared], mode="router")
                r.watch_liveliness("agent/*", lambda key, alive, k=k: seen.setdefault(k, alive))
                routers.append(r)
            deadline = time.monotonic() + 30.0
            while len(seen) < len(worlds) and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            for k, r in enumerate(routers):
                r.publish(f"w{k}/control", b"start")
            while len(got) < len(worlds) and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            return seen, sorted(got)
        finally:
            for r in routers:
                r.close()
            client.close()
            hub.close()

    seen, got = asyncio.run(main())
    assert len(seen) == len(worlds), seen
    assert got == [f"w{k}/control" for k in range(len(worlds))]


_REPLIER = """
import asyncio, sys
from v2x_mass.transport import ZenohBus

async def main():
    bus = await ZenohBus.open(connect=[sys.argv[1]], mode="client")
    bus.subscribe("t/state", lambda k, p: bus.publish("t/reply/" + p.decode(), p))
    bus.liveliness("t/alive/replier")
    await asyncio.sleep(120)
asyncio.run(main())
"""


@pytest.mark.slow
def test_a_subscription_declared_before_a_publication_gets_the_answer_to_it(tmp_path):
    """What the bundles' routing relies on (`agent._listen_parents`, DESIGN §7): a client that
    declares a subscriber and then publishes gets every answer that another process sends only
    after it received that publication, through a router that (like the world) subscribes to
    everything — even when the answer's key is new to both. 300 rounds, each on a fresh key."""
    import subprocess
    import sys
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        ep = f"tcp/127.0.0.1:{s.getsockname()[1]}"

    async def main():
        router = await ZenohBus.open(listen=[ep], mode="router")
        router.subscribe("t/**", lambda k, p: None)
        replier = subprocess.Popen([sys.executable, "-c", _REPLIER, ep])
        a = await ZenohBus.open(connect=[ep], mode="client")
        up = asyncio.Event()
        a.watch_liveliness("t/alive/*", lambda k, alive: up.set())
        try:
            await asyncio.wait_for(up.wait(), 30)
            await asyncio.sleep(0.3)          # its subscription has reached the router
            missed = 0
            for i in range(300):
                got = asyncio.Event()
                h = a.subscribe(f"t/reply/{i}", lambda k, p, got=got: got.set())
                a.publish("t/state", str(i).encode())
                try:
                    await asyncio.wait_for(got.wait(), 2.0)
                except asyncio.TimeoutError:
                    missed += 1
                a.unsubscribe(h)
            return missed
        finally:
            replier.kill()
            replier.wait()
            a.close()
            router.close()

    assert asyncio.run(main()) == 0
