"""The asyncio shell around vehicle cores: one process hosts one or more CAV agents.

Lockstep protocol, per tick and vehicle (DESIGN §3):
1. wait for the world's sensing of this tick (all CAVs' in one `SenseBatch`); `core.sense` ->
   publish `State`;
2. wait until every expected CAV's State of this tick has physically arrived (or its agent is
   dead); the receiver-side channel (`Inbox`) decides which ones are usable;
3. on decision ticks the policy picks a meta-action from the core's own observation;
4. `core.prepare` -> parents; wait for each live parent's SafeInput and GParam of this tick;
   the channel admits them or not (lost / late by virtual time);
5. `core.resolve` -> publish SafeInput, GParam; the Command for the world goes out in one
   `CommandBatch` per process once every co-hosted CAV of the tick has resolved.

Transport is reliable and blocking; a message that never arrives within `timeout_s` is a counted
transport fault (the sender is then treated as dead: worst case), never a silent hang. Every
incoming message is decoded and validated; bad ones are rejected, counted by reason, logged once
and never stop the agent. A liveliness token per vehicle lets the others notice a dead agent.
"""

from __future__ import annotations

import asyncio
import copy
import gc
import logging
import time
from collections import Counter


from . import channel as chan
from . import messages as m
from .dynamics import DT_S, TICKS_PER_DECISION
from .policy import make_policy
from .security import TICK_WINDOW
from .vehicle import VehicleCore

log = logging.getLogger("v2x_mass.agent")
V2V_KINDS = {"state": m.State, "safe_input": m.SafeInput, "gparam": m.GParam}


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
        self.world: dict[tuple, object] = {}
        self.dead: set[int] = set()
        self.rejected: Counter = Counter()
        self._last_seq: dict[tuple[str, int], int] = {}
        self._logged: set[str] = set()
        self._waiters: list[tuple] = []
        self._by_key: dict[tuple[str, int, int], list] = {}   # key -> [(pending keys, future)]

    def reject(self, reason: str, detail: str = "") -> None:
        self.rejected[reason] += 1
        if reason not in self._logged:
            self._logged.add(reason)
            log.warning("rejected message (%s) %s", reason, detail)

    def on_bus(self, key: str, payload: bytes) -> None:
        """A V2V sample from the bus; our own vehicles' messages are handed over in memory."""
        parts = key.split("/")
        if len(parts) == 4 and parts[2].isdigit() and int(parts[2]) in self.local:
            return
        certified = None
        if self.verifier is not None:
            from .security import RejectedMessage
            try:
                certified, payload = self.verifier.unwrap(payload, self.episode)
            except RejectedMessage as e:
                return self.reject(e.reason, key)
        self.on_v2v(key, payload, certified)

    def on_v2v(self, key: str, payload: bytes, certified: int | None = None) -> None:
        parts = key.split("/")
        try:
            sender, kind = int(parts[2]), parts[3]
            cls = V2V_KINDS[kind]
        except (IndexError, ValueError, KeyError):
            return self.reject("bad-key", key)
        try:
            msg = m.decode(payload)
        except m.MessageError as e:
            return self.reject(e.reason, key)
        if not isinstance(msg, cls):
            return self.reject("kind-mismatch", key)
        if msg.sender != sender:
            return self.reject("sender-mismatch", key)
        if certified is not None and certified != msg.sender:
            return self.reject("sender-not-certified", key)
        if self.verifier is not None and msg.tick < self.tick - TICK_WINDOW:
            return self.reject("replay", key)
        last = self._last_seq.get((kind, sender), -1)
        if msg.seq <= last:
            return self.reject("stale-seq", key)
        self._last_seq[(kind, sender)] = msg.seq
        self.store(kind, msg)

    def store(self, kind: str, msg) -> None:
        """Keep a valid V2V message (a co-hosted vehicle's comes here directly) and wake the
        waits that named it."""
        k = (kind, msg.sender, msg.tick)
        self.v2v[k] = msg
        self.received_at[k] = time.time()
        self._arrived(k)

    def _arrived(self, k: tuple) -> None:
        for pending, fut in self._by_key.pop(k, ()):
            pending.discard(k)
            if not pending and not fut.done():
                fut.set_result(True)

    def on_world(self, key: str, payload: bytes) -> None:
        try:
            msg = m.decode_world(payload)
        except m.MessageError as e:
            return self.reject(e.reason, key)
        if isinstance(msg, m.SenseBatch):
            self.tick = max(self.tick, msg.tick)
            for sense in m.senses_of(msg, self.local):
                self.world[("sense", sense.vehicle, sense.tick)] = sense
        elif isinstance(msg, (m.EpisodeStart, m.EpisodeEnd, m.Shutdown)):
            if isinstance(msg, m.EpisodeStart):    # a new episode: ticks and seqs restart
                self.episode = msg.episode
                self.tick = 0
                self._last_seq.clear()
                self.v2v.clear()
                self._by_key.clear()
                self.world = {k: v for k, v in self.world.items() if k[0] != "sense"}
            self.world[("control",)] = msg
            self.world.setdefault(("controls",), []).append(msg)
        self._notify()

    def on_liveliness(self, key: str, alive: bool) -> None:
        try:
            vid = int(key.rsplit("/", 1)[1])
        except ValueError:
            return
        if alive:
            self.dead.discard(vid)
        else:
            self.dead.add(vid)
            for k in [k for k in self._by_key if k[1] == vid]:    # a dead sender: wait no more
                self._arrived(k)
        self._notify()

    def _notify(self) -> None:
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

    async def wait_messages(self, keys, timeout: float) -> bool:
        """Until every V2V message `(kind, sender, tick)` in `keys` is in, or its sender is dead
        (True), or `timeout` seconds passed (False)."""
        pending = {k for k in keys if k not in self.v2v and k[1] not in self.dead}
        if not pending:
            return True
        fut = asyncio.get_running_loop().create_future()
        entry = (pending, fut)
        for k in pending:
            self._by_key.setdefault(k, []).append(entry)
        return await self._within(fut, timeout)

    def forget_before(self, tick: int) -> None:
        self.v2v = {k: v for k, v in self.v2v.items() if k[2] >= tick - 1}
        self.received_at = {k: v for k, v in self.received_at.items() if k[2] >= tick - 1}
        self._by_key = {k: v for k, v in self._by_key.items() if k[2] >= tick - 1}
        self.world = {k: v for k, v in self.world.items() if k[0] != "sense" or k[2] >= tick}


class AgentProcess:
    """The agents of one OS process: one Zenoh session, one loop, the given vehicle ids."""

    def __init__(self, bus, run: str, vehicles: list[int], timeout_s: float = 10.0,
                 keys=None):
        """`keys`: a folder from `v2x-mass keys create` (authority.pub, vehicle-<id>.key/.cert),
        or None for an unauthenticated run."""
        self.bus = bus
        self.run = run
        self.vehicles = vehicles
        self.timeout_s = timeout_s
        self.signers = {}
        verifier = None
        if keys is not None:
            from pathlib import Path

            from . import security
            keys = Path(keys)
            verifier = security.Verifier(run, security.load_authority_public(keys / "authority.pub"))
            self.signers = {v: security.load_signer(keys, run, v) for v in vehicles}
        self.security = "ecdsa-p256" if keys is not None else "off"
        self.mail = Mailbox(run, frozenset(vehicles), verifier)
        self.transport_faults = 0
        self._channel_counts: Counter = Counter()
        self._fallbacks: Counter = Counter()
        self._outbox: dict[int, list[m.Command]] = {}     # tick -> resolved commands
        for kind in V2V_KINDS:
            bus.subscribe(m.key(run, "*", kind), self.mail.on_bus)
        bus.subscribe(m.key(run, "world", "control"), self.mail.on_world)
        bus.subscribe(m.key(run, "world", "sense"), self.mail.on_world)
        bus.watch_liveliness(m.key(run, "alive", "*"), self.mail.on_liveliness)
        self._keys = {(vid, kind): m.key(run, vid, kind) for vid in vehicles for kind in V2V_KINDS}
        self._command_key = m.key(run, "world", "command", vehicles[0])
        bus.prepare([*self._keys.values(), self._command_key]
                    + [m.key(run, "world", "ready", vid) for vid in vehicles])
        for vid in vehicles:
            bus.liveliness(m.key(run, "alive", vid))

    async def serve(self) -> None:
        """Run episodes until the world says Shutdown (or goes quiet for long)."""
        seen = 0
        while True:
            ok = await self.mail.wait(lambda: len(self.mail.world.get(("controls",), [])) > seen,
                                      timeout=max(self.timeout_s, 60.0))
            if not ok:
                log.error("no word from the world for %.0f s; exiting", max(self.timeout_s, 60.0))
                return
            msg = self.mail.world[("controls",)][seen]
            seen += 1
            if isinstance(msg, m.Shutdown):
                return
            if isinstance(msg, m.EpisodeStart):
                self._channel_counts, self._fallbacks = Counter(), Counter()
                self._outbox.clear()
                ours = [v for v in self.vehicles if v in msg.cavs]
                gc.collect()
                gc.disable()      # no collector pauses inside a tick; collect between episodes
                try:
                    await asyncio.gather(*(self.drive(v, msg) for v in ours))
                finally:
                    gc.enable()
                self.bus.publish(m.key(self.run, "world", "report", self.vehicles[0]),
                                 m.encode(self._report(msg.episode)))

    def _publish_v2v(self, kind: str, msg) -> None:
        """Straight into our own mailbox (co-hosted vehicles share a process: no encoding, no
        network hop), and onto the bus (signed when the run is authenticated) only when a
        subscriber in another process matches: nobody else, nothing to encode or sign."""
        self.mail.store(kind, msg)
        key = self._keys[(msg.sender, kind)]
        if not self.bus.has_subscribers(key):
            return
        payload = m.encode(msg)
        if self.signers:
            payload = self.signers[msg.sender].wrap(self.mail.episode, payload)
        self.bus.publish(key, payload)

    def _send_command(self, command: m.Command, sense: m.Sense) -> None:
        """Queue a resolved Command; publish the tick's batch when every co-hosted CAV that the
        world sensed this tick has resolved (all of them wait on the same deadline)."""
        batch = self._outbox.setdefault(command.tick, [])
        batch.append(command)
        if len(batch) == sum(1 for j in sense.live if j in self.mail.local):
            del self._outbox[command.tick]
            self.bus.publish(self._command_key, m.encode(
                m.CommandBatch(sender=self.vehicles[0], tick=command.tick, commands=batch,
                               published_unix=time.time())))
            if command.tick % 30 == 0:      # housekeeping once per process, after the tick's work
                self.mail.forget_before(command.tick)

    async def _realtime_usable(self, inbox, kind: str, senders, tick: int, sense) -> list:
        """Real-time mode: the channel really delays or withholds. A message is usable if its
        receipt time plus the channel's latency is before the wall deadline; it is handed over
        only once that time has come. Returns [(msg, virtual arrival)]."""
        out = []
        decide, me, counts = inbox.channel.decide, inbox.receiver, inbox.counts
        v2v, received_at = self.mail.v2v, self.mail.received_at
        now = time.time()
        for j in sorted(senders):
            k = (kind, j, tick)
            msg = v2v.get(k)
            if msg is None:
                continue
            lat = decide(j, me, kind, tick)
            if lat is None:
                counts["lost"] += 1
                continue
            at = received_at[k] + lat
            if at > sense.deadline_unix:
                counts["late"] += 1
                continue
            if at > now:
                await asyncio.sleep(at - now)
                now = time.time()
            counts["used"] += 1
            out.append((msg, tick * DT_S + max(0.0, at - sense.tick_start_unix)))
        return out

    def _report(self, episode: int) -> m.Report:
        """This episode's counters (rejections since the last report included)."""
        r = m.Report(sender=self.vehicles[0], episode=episode, vehicles=list(self.vehicles),
                     security=self.security,
                     rejected=dict(self.mail.rejected), channel=dict(self._channel_counts),
                     fallbacks=dict(self._fallbacks), transport_faults=self.transport_faults)
        self.mail.rejected.clear()
        self.transport_faults = 0
        return r

    async def drive(self, vid: int, start: m.EpisodeStart) -> None:
        """One vehicle through one episode."""
        spec = chan.parse(start.faults)
        core = VehicleCore(vid, start.shield, compute_s=spec.compute)
        inbox = chan.Inbox(chan.Channel(spec, start.seed), vid, DT_S)
        policy = copy.copy(make_policy(start.policy))
        policy.reset(start.seed, vid)
        mail, run, to = self.mail, self.run, self.timeout_s
        self.bus.publish(m.key(run, "world", "ready", vid),
                         m.encode(m.Ready(sender=vid, episode=start.episode)))
        tick = 0
        while True:
            got = await mail.wait(lambda: ("sense", vid, tick) in mail.world
                                  or isinstance(mail.world.get(("control",)), (m.EpisodeEnd, m.Shutdown)),
                                  timeout=to * 3)
            sense = mail.world.get(("sense", vid, tick))
            if sense is None:
                if not got:
                    self.transport_faults += 1
                break
            state = core.sense(tick, sense.own, sense.seen)
            self._publish_v2v("state", state)
            live = set(sense.live)          # a CAV without a live agent sends nothing
            others = [j for j in sense.live if j != vid]
            realtime = sense.deadline_unix > 0.0
            wait_s = max(0.0, sense.deadline_unix - time.time()) if realtime else to
            if not await mail.wait_messages([("state", j, tick) for j in others], wait_s) \
                    and not realtime:
                self.transport_faults += 1
                missing = [j for j in others if ("state", j, tick) not in mail.v2v
                           and j not in mail.dead]
                log.error("vehicle %d: State of tick %d missing from %s", vid, tick, missing)
            if realtime:
                for st, arrival in await self._realtime_usable(inbox, "state", others, tick, sense):
                    core.on_message(st, arrival)
            else:
                for j in others:
                    st = mail.v2v.get(("state", j, tick))
                    if st is not None:
                        inbox.receive_state(st)
                for arrival, st in inbox.states_due(tick):
                    core.on_message(st, arrival)
            if tick % TICKS_PER_DECISION == 0:
                core.decide(policy.act(core.observation()))
            parents = core.prepare()
            wait_s = max(0.0, sense.deadline_unix - time.time()) if realtime else to
            if parents and not await mail.wait_messages(
                    [(kind, p, tick) for p in parents if p in live for kind in ("safe_input", "gparam")],
                    wait_s) and not realtime:
                self.transport_faults += 1
                log.error("vehicle %d: parent inputs of tick %d missing", vid, tick)
            for kind in ("safe_input", "gparam"):
                if realtime:
                    for msg, arrival in await self._realtime_usable(inbox, kind, parents, tick, sense):
                        core.on_message(msg, arrival)
                    continue
                for p in parents:
                    msg = mail.v2v.get((kind, p, tick))
                    if msg is not None:
                        arrival = inbox.admit(msg, tick)
                        if arrival is not None:
                            core.on_message(msg, arrival)
            (accel, steer), si, gp = core.resolve()
            self._publish_v2v("safe_input", si)
            self._publish_v2v("gparam", gp)
            d = core.diagnostics
            if d.fallback:
                self._fallbacks[d.fallback] += 1
            self._send_command(m.Command(sender=vid, tick=tick, accel=accel, steering=steer,
                                         fallback=d.fallback, slack=d.slack,
                                         next_speed=si.next_speed if core.shield != "none"
                                         else None), sense)
            tick += 1
        self._channel_counts.update(inbox.counts)
