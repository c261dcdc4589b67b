"""The validated messages of one run in one process, with the waits of its drivers.

Shared by the agents of one process and used by the world process: V2V samples are decoded,
validated (schema, sender, signature, sequence, replay window) and kept by (kind, sender, tick);
world messages (sensing, episode control) by their kind. Bad messages are rejected, counted by
reason and logged once; nothing here raises on bad input.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections import Counter

from . import keyspace
from . import messages as m
from .dynamics import TICKS_PER_EPISODE
from .security import TICK_WINDOW, WORLD, RejectedMessage
from .vehicle import DEFERRED_STATES
from .world_link import WorldLinkIntake

log = logging.getLogger("v2x_mass.mailbox")


WORLD_GRACE_S = 5.0     # the world's liveliness token gone this long: the world is lost
MAX_HELD = 4            # unverified messages held per (kind, sender, tick); more are verified
# copies of one (kind, sender, tick) that was taken; more are a flood, rejected (copies before
# one is taken are not counted: forged ones must not crowd out the real one, `MAX_HELD`)
MAX_COPIES = 3
STATE_KEEP_TICKS = 2 * DEFERRED_STATES   # States kept this long for a core that needs them later


def _signed_by_the_world(holder: int, _msg) -> str | None:
    return None if holder == WORLD else "not-the-world"


def _expire(fut: asyncio.Future) -> None:
    if not fut.done():
        fut.set_result(False)


class Mailbox:
    """Validated messages of one run, with waiters; shared by the agents of one process.

    Two kinds of waits: `wait_messages(keys)` for V2V messages (indexed by key: an arrival wakes
    only the waits that named it, so a tick costs O(messages), not O(messages x waits)), and
    `wait(predicate)` for anything else (re-checked on world messages and liveliness changes).
    """

    def __init__(self, run: str, local: frozenset[int] = frozenset(), verifier=None):
        self.run = run
        self.local = local       # vehicles hosted by this process: their messages come in-memory
        self.verifier = verifier  # security.Verifier, or None for an unauthenticated run
        self.episode = -1
        self.tick = 0            # newest tick the world has sensed for us
        self.v2v: dict[tuple[str, int, int], object] = {}   # (kind, sender, tick) -> msg
        self.received_at: dict[tuple[str, int, int], float] = {}   # wall time of receipt
        # from the world: this process's vehicles' sensing by (vehicle, tick), and episode
        # control (EpisodeStart, EpisodeEnd, Shutdown) in order of arrival, the last one first
        self.senses: dict[tuple[int, int], m.Sensed] = {}
        self.controls: list = []
        self.control = None
        self.dead: set[int] = set()
        self.rejected: Counter = Counter()
        self.verified = 0        # signatures checked (V2V and world), for the load figures
        self._last_seq: dict[tuple[str, int], int] = {}
        self._logged: set[str] = set()
        self._waiters: list[tuple] = []
        self._by_key: dict[tuple[str, int, int], list] = {}   # key -> [(pending keys, future)]
        # signed runs, verify on demand: the keys a wait has named (verified on arrival), and
        # what came for the others, unverified: key -> [(msg, envelope, wall time received)]
        self._wanted: set[tuple[str, int, int]] = set()
        self._held: dict[tuple[str, int, int], list] = {}
        self._copies: dict[tuple[str, int, int], int] = {}   # copies of each taken message
        self.cavs: frozenset[int] = frozenset()   # this episode's CAVs (EpisodeStart.cavs)
        # an episode start's problem in words, or None (the agents' check: shield, faults,
        # profile, policy); a start with a problem is rejected, not obeyed
        self.start_problem = None
        self._intake = WorldLinkIntake(verifier, self.reject, self._count_verified)
        self.world_seen = False   # the world's liveliness token was seen ...
        self._world_gone_since = None   # ... and went away then (monotonic s)

    def _count_verified(self) -> None:
        self.verified += 1

    def reject(self, reason: str, detail: str = "") -> None:
        self.rejected[reason] += 1
        if reason not in self._logged:
            self._logged.add(reason)
            log.warning("rejected message (%s) %s", reason, detail)

    def on_bus(self, key: str, payload: bytes) -> None:
        """A V2V sample from the bus; our own vehicles' messages are handed over in memory.
        Signed runs: the cheap checks (envelope, episode, key, sender, tick window, sequence)
        before the certificate and the signature, which are the costly ones; and those only for
        what a local core will use (verify on demand, IEEE 1609.2 practice): a message that no
        wait has named yet is held unverified (`_held`) and verified when one names it
        (`wait_messages`), else dropped with its tick. Nothing unverified reaches `v2v`."""
        v2v = keyspace.v2v_parts(key)
        if v2v is not None and v2v[0] in self.local:
            return
        if self.verifier is None:
            return self.on_v2v(key, payload)
        try:
            env = self.verifier.envelope(payload)
        except RejectedMessage as e:
            return self.reject(e.reason, key)
        if env.episode != self.episode:
            return self.reject("replay", key)
        checked = self._checked(key, env.payload)
        if checked is None:
            return
        kind, msg = checked
        k = (kind, msg.sender, msg.tick)
        if self._taken(kind, msg.sender, msg.tick):
            return self.reject("duplicate", key)
        held = self._held.get(k, ())
        if k in self._wanted or len(held) >= MAX_HELD:     # used, or suspicious: verify now
            self._verify(k, msg, env, time.time())
            return
        self._held.setdefault(k, []).append((msg, env, time.time()))
        self._arrived(k)           # it came (a wait that must have it verified has claimed it)

    def _verify(self, k: tuple, msg, env, received: float) -> bool:
        """Check a held or arriving message's certificate and signature: accepted into `v2v`
        (True) or rejected and counted (False)."""
        self.verified += 1
        try:
            certified = self.verifier.check(env)
        except RejectedMessage as e:
            self.reject(e.reason, f"{k[0]} of {k[1]}")
            return False
        if certified != msg.sender:
            self.reject("sender-not-certified", f"{k[0]} of {k[1]}")
            return False
        self._last_seq[(k[0], msg.sender)] = max(msg.seq, self._last_seq.get((k[0], msg.sender), -1))
        self.store(msg, received)
        return True

    def _claim(self, k: tuple) -> None:
        """A wait names `k`: verify what is held for it (a parent's SafeInput or GParam: for
        its bundle), in arrival order, until one passes; from now on a message for `k` is
        verified as it arrives."""
        keys = (k, (m.BUNDLE, k[1], k[2])) if k[0] in m.PARENT_KINDS else (k,)
        for wk in keys:
            self._wanted.add(wk)
            for msg, env, received in self._held.pop(wk, ()):
                if self._verify(wk, msg, env, received):
                    break

    def on_v2v(self, key: str, payload: bytes) -> None:
        """An unsigned V2V message (an unauthenticated run)."""
        checked = self._checked(key, payload)
        if checked is not None:
            self._accept(*checked)

    def _taken(self, kind: str, sender: int, tick: int) -> bool:
        """Whether a message of `kind` (a bundle: its SafeInput) from `sender` at `tick` is in."""
        return (m.PARENT_KINDS[0] if kind == m.BUNDLE else kind, sender, tick) in self.v2v

    def _checked(self, key: str, payload: bytes):
        """(kind, message) if the message passes the cheap checks, else None (rejected)."""
        v2v = keyspace.v2v_parts(key)
        cls = None if v2v is None else m.KEY_KINDS.get(v2v[1])
        if cls is None:
            return self.reject("bad-key", key)
        sender, kind = v2v
        try:
            msg = m.decode(payload)
        except m.MessageError as e:
            return self.reject(e.reason, key)
        if not isinstance(msg, cls):
            return self.reject("kind-mismatch", key)
        if msg.sender != sender:
            return self.reject("sender-mismatch", key)
        if self.cavs and sender not in self.cavs:     # no CAV of this episode (a Sybil ghost)
            return self.reject("not-in-episode", key)
        k = (kind, sender, msg.tick)
        if self._taken(kind, sender, msg.tick):
            # a copy of one taken: retransmissions are few, a flood is cut
            n = self._copies[k] = self._copies.get(k, 1) + 1        # (the taken one counts)
            if n > MAX_COPIES:
                return self.reject("flood", key)
        if keyspace.v2v_cell_parts(key)[0] != keyspace.cell_of(msg.x):   # said from elsewhere
            return self.reject("cell-mismatch", key)
        if self.verifier is not None and msg.tick < self.tick - TICK_WINDOW:
            return self.reject("replay", key)
        if msg.tick > self.tick + TICKS_PER_EPISODE:    # beyond any lag of this process
            return self.reject("tick-ahead", key)
        if msg.seq <= self._last_seq.get((kind, sender), -1):
            return self.reject("stale-seq", key)
        return kind, msg

    def _accept(self, kind: str, msg) -> None:
        self._last_seq[(kind, msg.sender)] = msg.seq
        self.store(msg)

    def store(self, msg, received: float | None = None) -> None:
        """Keep a valid V2V message (a co-hosted vehicle's comes here directly; a bundle as its
        two messages) and wake the waits that named it; `received`: the wall time it
        physically arrived (default now)."""
        at = time.time() if received is None else received
        for part in m.unbundled(msg):
            k = (type(part).__struct_config__.tag, part.sender, part.tick)
            self.v2v[k] = part
            self.received_at[k] = at
            self._arrived(k)

    def _arrived(self, k: tuple) -> None:
        for pending, fut in self._by_key.pop(k, ()):
            pending.discard(k)
            if not pending and not fut.done():
                fut.set_result(True)

    def on_world(self, key: str, payload: bytes) -> None:
        """Sensing and episode control; in a signed run only what the world's certificate
        signed, checked after the cheap checks on the content (`_stale_world`)."""
        msg = self._intake.accept(key, payload, self._stale_world, _signed_by_the_world)
        if msg is None:
            return
        if isinstance(msg, m.SenseBatch):
            self.tick = msg.tick
            for sense in m.senses_of(msg, self.local):
                self.senses[(sense.vehicle, sense.tick)] = sense
        elif isinstance(msg, (m.EpisodeStart, m.EpisodeEnd, m.Shutdown)):
            problem = (self.start_problem(msg) if isinstance(msg, m.EpisodeStart)
                       and self.start_problem is not None else None)
            if problem is not None:
                return self.reject("bad-episode", f"{key}: {problem}")
            if isinstance(msg, m.EpisodeStart):    # a new episode: ticks and seqs restart
                self.episode = msg.episode
                self.tick = 0
                self._last_seq.clear()
                self.v2v.clear()
                self._by_key.clear()
                self._held.clear()
                self._copies.clear()
                self.cavs = frozenset(msg.cavs)
                self._wanted.clear()
                self.senses.clear()
            self.control = msg
            self.controls.append(msg)
        self.notify()

    def _stale_world(self, msg) -> str | None:
        """The cheap checks of a world message: why it cannot be this run's next one, or None.
        The world senses tick after tick: a batch from far ahead would age every message out of
        the replay window, one from the past or another episode is a replay; episodes only move
        forward."""
        if isinstance(msg, m.SenseBatch):
            if msg.episode != self.episode or msg.tick < self.tick:
                return "replay"
            if msg.tick > self.tick + 1:
                return "tick-ahead"
        elif isinstance(msg, m.EpisodeStart):
            if msg.run != self.run:
                return "wrong-run"
            if msg.episode <= self.episode:
                return "replay"
        elif isinstance(msg, m.EpisodeEnd) and msg.episode != self.episode:
            return "replay"
        return None

    def on_liveliness(self, key: str, alive: bool) -> None:
        if keyspace.last_chunk(key) == keyspace.WORLD:     # the world's token
            self.world_seen = self.world_seen or alive
            self._world_gone_since = None if alive else time.monotonic()
            if not alive:            # a session that lapsed (a pause) gets it back at once
                try:
                    asyncio.get_running_loop().call_later(WORLD_GRACE_S + 0.01, self.notify)
                except RuntimeError:
                    pass
            return self.notify()
        vid = keyspace.vehicle_of_token(key)
        if vid is None:
            return
        if alive:
            self.dead.discard(vid)
        else:
            self.dead.add(vid)
            for k in [k for k in self._by_key if k[1] == vid]:    # a dead sender: wait no more
                self._arrived(k)
        self.notify()

    @property
    def world_lost(self) -> bool:
        """The world's token has been gone for WORLD_GRACE_S: its process or the router is."""
        since = self._world_gone_since
        return self.world_seen and since is not None and time.monotonic() - since >= WORLD_GRACE_S

    def notify(self) -> None:
        """Re-check the predicate waits (after a change they may depend on)."""
        still = []
        for pred, fut in self._waiters:
            if fut.done():
                continue
            if pred():
                fut.set_result(True)
            else:
                still.append((pred, fut))
        self._waiters = still

    @staticmethod
    async def _within(fut: asyncio.Future, timeout: float) -> bool:
        handle = asyncio.get_running_loop().call_later(timeout, _expire, fut)
        try:
            return await fut
        finally:
            handle.cancel()

    async def wait(self, pred, timeout: float) -> bool:
        """Until `pred()` holds (True) or `timeout` seconds passed (False)."""
        if pred():
            return True
        fut = asyncio.get_running_loop().create_future()
        self._waiters.append((pred, fut))
        return await self._within(fut, timeout)

    async def wait_messages(self, keys, timeout: float, verify=None) -> bool:
        """Until every V2V message `(kind, sender, tick)` in `keys` is in, or its sender is dead
        (True), or `timeout` seconds passed (False). `verify`: the keys that must be in
        verified (default: all); for the others a message that came and is held unverified
        is enough (it came: the sender had sent all it sent before it, `agent._listen_parents`)."""
        verify = set(keys if verify is None else verify)
        if self.verifier is not None:
            for k in verify:
                if k not in self.v2v:
                    self._claim(k)
        pending = {k for k in keys if k not in self.v2v and k[1] not in self.dead
                   and (k in verify or k not in self._held)}
        if not pending:
            return True
        fut = asyncio.get_running_loop().create_future()
        entry = (pending, fut)
        for k in pending:
            self._by_key.setdefault(k, []).append(entry)
        return await self._within(fut, timeout)

    def state(self, sender: int, tick: int):
        """The State of `sender` at `tick`, verified (a held one is verified now), or None if
        none came or none passed: for a core that needs a sender it had not needed before
        (`VehicleCore.state_needs`)."""
        k = ("state", sender, tick)
        msg = self.v2v.get(k)
        if msg is None and self.verifier is not None:
            for held, env, received in self._held.pop(k, ()):
                if self._verify(k, held, env, received):
                    return self.v2v[k]
        return msg

    def has(self, k: tuple) -> bool:
        """Whether a message for `k` physically came (verified or held)."""
        return k in self.v2v or k in self._held

    def forget_before(self, tick: int) -> None:
        """Drop what no wait can name any more: messages older than the last tick, except
        States, kept `STATE_KEEP_TICKS` longer and the newest of each sender for good (a core
        may need a sender later: `state`)."""
        newest: dict[int, int] = {}
        for store in (self.v2v, self._held):
            for kind, sender, t in store:
                if kind == "state" and t > newest.get(sender, -1):
                    newest[sender] = t

        def keep(k) -> bool:
            if k[2] >= tick - 1:
                return True
            return k[0] == "state" and (k[2] >= tick - STATE_KEEP_TICKS
                                        or newest.get(k[1]) == k[2])
        self.v2v = {k: v for k, v in self.v2v.items() if keep(k)}
        self.received_at = {k: v for k, v in self.received_at.items() if keep(k)}
        self._by_key = {k: v for k, v in self._by_key.items() if k[2] >= tick - 1}
        self._held = {k: v for k, v in self._held.items() if keep(k)}
        self._wanted = {k for k in self._wanted if k[2] >= tick - 1}
        self._copies = {k: n for k, n in self._copies.items() if k[2] >= tick - 1}
        self.senses = {k: v for k, v in self.senses.items() if k[1] >= tick}
