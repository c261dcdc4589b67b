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
