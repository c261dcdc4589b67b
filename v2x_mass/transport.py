"""Transports behind one small interface: a Zenoh bus and an in-memory bus.

`Bus.publish(key, payload)`, `Bus.has_subscribers(key)` (does any other process listen: a
sender can then skip signing what nobody receives), `Bus.prepare(keys)` (declare publishers
ahead, so that the first tick does not pay for it), `Bus.subscribe(keyexpr, handler)`,
`Bus.liveliness(token)`, `Bus.watch_liveliness(keyexpr, handler)`, `Bus.close()`. Handlers run
on the asyncio loop thread: the Zenoh callback only queues (key, bytes) and wakes the loop with
`call_soon_threadsafe` when no drain is due yet (calling Zenoh or blocking inside its callbacks
can deadlock). Every
session is closed, always: an unclosed session with a callback subscriber hangs interpreter exit.

Zenoh configuration: multicast scouting off, explicit loopback endpoints (`tcp/127.0.0.1:PORT`).
The world's session is a router listening on one endpoint; agents are clients connected to it
(in a peer mesh built by gossip, a peer never forwards between two others, and a pair that
failed to connect directly lost messages in our first runs). For several hosts, each host runs a
router (a world or a relay) and the routers connect to each other.
"""

from __future__ import annotations

import asyncio
import json
import time
from collections import deque
from functools import lru_cache
from typing import Callable, Protocol

Handler = Callable[[str, bytes], None]


class Bus(Protocol):
    """What the agents and the world need of a transport (both buses implement it)."""

    def prepare(self, keys) -> None: ...
    def publish(self, key: str, payload: bytes) -> None: ...
    def has_subscribers(self, key: str) -> bool: ...
    def subscribe(self, keyexpr: str, handler: Handler): ...
    def unsubscribe(self, handle) -> None: ...
    def liveliness(self, key: str) -> None: ...
    def watch_liveliness(self, keyexpr: str, handler: Callable[[str, bool], None]) -> None: ...
    def close(self) -> None: ...


@lru_cache(maxsize=4096)
def key_matches(keyexpr: str, key: str) -> bool:
    """Zenoh's key-expression matching of a concrete key: chunks between `/`; `*` is exactly one
    chunk, `**` zero or more chunks; any other chunk matches itself only."""
    e, k = keyexpr.split("/"), key.split("/")

    @lru_cache(maxsize=None)
    def match(i: int, j: int) -> bool:
        if i == len(e):
            return j == len(k)
        if e[i] == "**":
            return match(i + 1, j) or (j < len(k) and match(i, j + 1))
        return j < len(k) and (e[i] == "*" or e[i] == k[j]) and match(i + 1, j + 1)
    return match(0, 0)


def _session_error(mode: str, listen, connect, error, waited_s: float,
                   identity=None) -> str:
    """One line for a session that would not open (Zenoh's text without its Rust source path)."""
    if mode == "client":
        who = (f", or it refused the credentials of {identity.user!r} (another run's keys?)"
               if identity is not None else "")
        return (f"no Zenoh router reachable at {', '.join(connect) or '(no --connect)'} within "
                f"{waited_s:g} s (start the world or `v2x-mass router` first, or check "
                f"--connect{who})")
    why = str(error).split(" at /")[0].strip().rstrip("!")
    return f"cannot open a Zenoh {mode} session on {', '.join(listen) or '(no endpoint)'}: {why}"


ACCEPT_PENDING = 4096         # links a listening session keeps in handshake at once
ACCEPT_TIMEOUT_MS = 2000      # [ms] a link that has not finished its handshake by then is dropped


def zenoh_config(listen=(), connect=(), mode: str = "peer", identity=None, access=None):
    """A session's configuration; `identity` (`access.Identity`): the credentials it presents;
    `access` (`access.Access`): a router's dictionary and the run's access rules."""
    import zenoh
    from .access import zenoh_auth

    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("scouting/multicast/enabled", "false")
    if mode == "router" and not connect:
        # a router that connects to nothing otherwise waits 500 ms in `open` for scouting
        # replies that, with multicast off, never come (measured: opened in 0.50 s, with this
        # in 0.005 s). One that connects keeps the wait: without it, a world router linked to
        # a shared one saw the shared router's clients (their liveliness) but never their
        # subscriptions, and published into the void (every vehicle of a run sat out in 2 of 4
        # concurrent runs of `bench runtime`; tests/test_transport.py)
        c.insert_json5("scouting/delay", "0")
    c.insert_json5("scouting/gossip/enabled", "true")
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen:
        # idle TCP connections must not starve the handshakes of the run's own identities:
        # Zenoh keeps at most `accept_pending` links in handshake (default 100), each until it
        # completes or `accept_timeout` ends it (default 10 s), so 400 idle connections held
        # open kept every agent out (issue #27). Room for 4,096 pending links, and 2 s to
        # finish a handshake (a loopback one takes ~3 ms; across hosts, a few round trips)
        c.insert_json5("transport/unicast/accept_pending", str(ACCEPT_PENDING))
        c.insert_json5("transport/unicast/accept_timeout", str(ACCEPT_TIMEOUT_MS))
    zenoh_auth(c, identity, access, listen, connect)
    return c


class ZenohBus:
    """A Zenoh session bridged to one asyncio loop."""

    def __init__(self, listen=(), connect=(), mode: str = "peer", express: bool = False,
                 connect_timeout_s: float = 30.0, identity=None, access=None):
        """`identity`, `access`: as `zenoh_config` (None: an unauthenticated session)."""
        import zenoh

        self._zenoh = zenoh
        self.loop = asyncio.get_running_loop()
        deadline = time.monotonic() + connect_timeout_s
        while True:               # a client fails at once while its router is not up yet
            try:
                self.session = zenoh.open(zenoh_config(listen, connect, mode, identity, access))
                break
            except zenoh.ZError as e:
                if mode != "client" or time.monotonic() > deadline:
                    raise ConnectionError(_session_error(mode, listen, connect, e,
                                                         connect_timeout_s, identity)) from None
                time.sleep(0.2)
        self._pubs: dict[str, object] = {}
        self.express = express          # False: Zenoh batches (measured: less CPU a tick)
        self._entities: list = []
        self._closed = False
        self._inbox: deque = deque()     # (handler, key, payload) from Zenoh's threads
        self._drain_due = False          # a drain is scheduled on the loop

    @classmethod
    async def open(cls, listen=(), connect=(), mode: str = "peer",
                   connect_timeout_s: float = 30.0, **kwargs) -> "ZenohBus":
        """A session opened without blocking the event loop: a client retries while its router
        is not up, sleeping on the loop, so that Ctrl-C (asyncio's cancellation) stops it."""
        deadline = time.monotonic() + connect_timeout_s
        while True:
            try:
                return cls(listen, connect, mode, connect_timeout_s=0.0, **kwargs)
            except ConnectionError:
                if mode != "client":
                    raise                      # a router or peer: Zenoh's reason, no retry
                if time.monotonic() > deadline:
                    raise ConnectionError(_session_error(mode, listen, connect, None,
                                                         connect_timeout_s,
                                                         kwargs.get("identity"))) from None
                await asyncio.sleep(0.2)

    def _publisher(self, key: str):
        pub = self._pubs.get(key)
        if pub is None:
            z = self._zenoh
            # REMOTE: a process's own subscribers get its messages in memory (the agent shell
            # hands them over directly); a local Zenoh echo would only cost a callback each
            pub = self.session.declare_publisher(key, congestion_control=z.CongestionControl.BLOCK,
                                                 reliability=z.Reliability.RELIABLE,
                                                 express=self.express,
                                                 allowed_destination=z.Locality.REMOTE)
            self._pubs[key] = pub
        return pub

    def prepare(self, keys) -> None:
        for key in keys:
            self._publisher(key)

    def publish(self, key: str, payload: bytes) -> None:
        self._publisher(key).put(payload)

    def has_subscribers(self, key: str) -> bool:
        """Whether a subscriber in another session matches (Zenoh's matching status)."""
        return self._publisher(key).matching_status.matching

    def _bridge(self, handler: Handler):
        """Zenoh's callback for `handler`: the sample joins this session's queue, and the loop is
        woken only when no drain is due yet (one wake-up for a burst of samples, not one each:
        a tick's States arrive together)."""
        inbox, loop = self._inbox, self.loop

        def on_sample(sample):          # zenoh's thread: hand over, nothing else
            inbox.append((handler, str(sample.key_expr), sample.payload.to_bytes()))
            if self._drain_due:
                return
            self._drain_due = True
            if loop.is_closed():
                return
            try:
                loop.call_soon_threadsafe(self._drain)
            except RuntimeError:
                pass
        return on_sample

    def _drain(self) -> None:
        """On the loop: every queued sample to its handler, in arrival order. The flag is cleared
        first, so a sample queued while this runs schedules another drain."""
        self._drain_due = False
        inbox = self._inbox
        while inbox:
            handler, key, payload = inbox.popleft()
            try:
                handler(key, payload)
            except Exception as e:      # noqa: BLE001 - as the loop would for a callback
                self.loop.call_exception_handler({"message": f"handler of {key}", "exception": e})

    def subscribe(self, keyexpr: str, handler: Handler):
        """Declare a subscriber; returns a handle for `unsubscribe`."""
        sub = self.session.declare_subscriber(keyexpr, self._bridge(handler))
        self._entities.append(sub)
        return sub

    def unsubscribe(self, handle) -> None:
        """Undeclare a subscriber `subscribe` returned."""
        self._entities.remove(handle)
        handle.undeclare()

    def liveliness(self, key: str) -> None:
        self._entities.append(self.session.liveliness().declare_token(key))

    def watch_liveliness(self, keyexpr: str, handler: Callable[[str, bool], None]) -> None:
        loop = self.loop
        z = self._zenoh

        def on_sample(sample):
            if loop.is_closed():
                return
            alive = sample.kind == z.SampleKind.PUT
            try:
                loop.call_soon_threadsafe(handler, str(sample.key_expr), alive)
            except RuntimeError:
                pass
        self._entities.append(self.session.liveliness().declare_subscriber(
            keyexpr, on_sample, history=True))

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for e in reversed(self._entities):
            try:
                e.undeclare()
            except Exception:   # noqa: BLE001 - closing must go on
                pass
        for p in self._pubs.values():
            try:
                p.undeclare()
            except Exception:   # noqa: BLE001
                pass
        self._entities.clear()
        self._pubs.clear()
        self.session.close()


class InMemoryBus:
    """Synchronous in-process delivery with Zenoh's `*` / `**` key matching (`key_matches`)."""

    def __init__(self):
        self._subs: list[tuple[str, Handler]] = []
        self._alive: set[str] = set()
        self._watchers: list[tuple[str, Callable[[str, bool], None]]] = []

    @staticmethod
    def matches(keyexpr: str, key: str) -> bool:
        return key_matches(keyexpr, key)

    def publish(self, key: str, payload: bytes) -> None:
        for expr, handler in list(self._subs):
            if self.matches(expr, key):
                handler(key, payload)

    def has_subscribers(self, key: str) -> bool:
        return any(self.matches(expr, key) for expr, _ in self._subs)

    def prepare(self, keys) -> None:
        pass

    def subscribe(self, keyexpr: str, handler: Handler):
        entry = (keyexpr, handler)
        self._subs.append(entry)
        return entry

    def unsubscribe(self, handle) -> None:
        self._subs.remove(handle)

    def liveliness(self, key: str) -> None:
        self._alive.add(key)
        for expr, h in self._watchers:
            if self.matches(expr, key):
                h(key, True)

    def watch_liveliness(self, keyexpr: str, handler: Callable[[str, bool], None]) -> None:
        self._watchers.append((keyexpr, handler))
        for k in self._alive:
            if self.matches(keyexpr, k):
                handler(k, True)

    def close(self) -> None:
        self._subs.clear()
        self._watchers.clear()
