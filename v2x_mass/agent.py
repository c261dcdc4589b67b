"""The asyncio shell around vehicle cores: one process hosts one or more CAV agents.

A thin driver of the vehicle core's tick protocol (`vehicle.VehicleCore`), per tick and vehicle:
1. wait for the world's sensing of this tick (this process's CAVs' in one `SenseBatch`);
   `core.sense` -> publish `State` on the road cell of its position (and listen to new cells
   when the vehicle entered one: `_listen`);
2. wait until every expected CAV's State of this tick has physically arrived — the live CAVs
   within the radio's reach (`Sense.hears`), all live CAVs with unlimited radios — (or its
   agent is dead), verifying only those its core needs (`core.state_needs`, `core.audited`;
   the others are kept and caught up when needed: `core.hear_deferred`); `core.hear` each
   (lockstep: the core's channel decides in virtual time) or, in real-time mode, admit by the
   wall clock (`Inbox.admit_realtime`); `core.states_in`. Before its State goes out it listens
   for the bundles of its core's parent candidates (`core.parent_candidates`);
3. on decision ticks the policy picks a meta-action from the core's own observation;
4. `core.prepare` -> parents; wait for each live parent's SafeInput and GParam of this tick
   and hand them over the same two ways;
5. `core.resolve` -> publish SafeInput and GParam (in one `ParentInputs` sample); the Command
   for the world goes out in one `CommandBatch` per process once every co-hosted CAV of the
   tick has resolved.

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
from collections import Counter, deque


import msgspec

from . import channel as chan
from . import config, insider, keyspace
from . import messages as m
from .dynamics import DT_S
from .mailbox import Mailbox
from .policy import make_policy
from .shield import ShieldInputError
from .vehicle import DEFERRED_STATES, VehicleCore

log = logging.getLogger("v2x_mass.agent")


def start_problem(start: m.EpisodeStart) -> str | None:
    """What an EpisodeStart asks that the agents cannot do, in words (None: nothing)."""
    from .policy import PolicyError
    from .vehicle import SHIELDS
    try:
        cfg = episode_config(start)
        make_policy(start.policy)
    except (ValueError, PolicyError) as e:   # ConfigDecodeError, ProfileError, PolicyError
        return str(e)
    if cfg.shield not in SHIELDS:
        return f"unknown shield {cfg.shield!r}"
    return None


def episode_config(start: m.EpisodeStart) -> config.EpisodeConfig:
    """The run configuration an EpisodeStart carries, checked by its schema (this process's
    edge; nothing is parsed again)."""
    return config.from_builtins(start.config)


# lockstep: a V2V message is waited for at most this share of the run's timeout, the world's
# wait for commands, so a silent or misrouted sender (an insider's `wrong-cell`, `delayed`)
# costs its receivers one wait in an episode (it is then not waited for again), never their
# commands
V2V_WAIT_SHARE = 0.5


class WorldLost(ConnectionError):
    """The world's liveliness token went away: the world process or the router is gone."""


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
        self.mail.start_problem = start_problem
        self.transport_faults = 0
        self._channel_counts: Counter = Counter()
        self._fallbacks: Counter = Counter()
        self._misbehaviour: list = []     # this episode's MisbehaviourReports (its vehicles')
        self._silent: set[int] = set()    # senders whose messages timed out this episode
        self._outbox: dict[int, list[m.Command]] = {}     # tick -> resolved commands
        self._wire_liars: dict[int, insider.Liar] = {}    # own insiders with a transport attack
        self._cells: dict[object, list] = {}      # road cell ("*": all) -> its subscribers
        self._radio: float | None = None          # this episode's radio range [m]
        self._at: dict[int, float] = {}           # own vehicle -> its x [m] at its last tick
        self._load: Counter = Counter()           # received, heard, vehicle_ticks, heard_max
        self._cavs: frozenset[int] = frozenset()  # this episode's CAVs
        self._bundles: dict[int, object] = {}     # remote CAV -> subscription to its bundles
        self._named: dict[int, int] = {}          # remote CAV -> last tick one of ours named it
        # own vehicle -> sender -> (tick, deadline, start) of States its core did not need yet
        self._deferred: dict[int, dict[int, deque]] = {}
        bus.subscribe(keyspace.control(run), self.mail.on_world)
        bus.subscribe(keyspace.world(run, "sense", vehicles[0]), self.mail.on_world)
        bus.watch_liveliness(keyspace.alive(run, keyspace.ANY), self.mail.on_liveliness)
        self._keys: dict[tuple, str] = {}         # (vehicle, kind, cell) -> key
        self._command_key = keyspace.world(run, "command", vehicles[0])
        bus.prepare([self._command_key] + [keyspace.world(run, "ready", vid) for vid in vehicles])
        for vid in vehicles:
            bus.liveliness(keyspace.alive(run, vid))

    async def serve(self) -> None:
        """Run episodes until the world says Shutdown (or goes quiet for long)."""
        seen = 0
        while True:
            ok = await self.mail.wait(lambda: len(self.mail.controls) > seen
                                      or self.mail.world_lost, timeout=max(self.timeout_s, 60.0))
            if self.mail.world_lost:
                raise WorldLost(f"lost the world of run {self.run!r} (its process or the "
                                "router is gone); vehicles " + ",".join(map(str, self.vehicles))
                                + " stop")
            if not ok:
                log.error("no word from the world for %.0f s; exiting", max(self.timeout_s, 60.0))
                return
            msg = self.mail.controls[seen]
            seen += 1
            if isinstance(msg, m.Shutdown):
                return
            if isinstance(msg, m.EpisodeStart):
                self._channel_counts, self._fallbacks, self._load = Counter(), Counter(), Counter()
                self._silent = set()
                self._outbox.clear()
                ours = [v for v in self.vehicles if v in msg.cavs]
                self._cavs = frozenset(msg.cavs)
                self._deferred.clear()
                self._named.clear()
                self._forget_parents(-1)
                self._radio = msg.radio_range
                starts = dict(zip(msg.cavs, msg.start_x))
                self._at = {v: starts[v] for v in ours if v in starts}
                self._listen()        # before Ready: the first tick's States find us
                gc.collect()
                gc.disable()      # no collector pauses inside a tick; collect between episodes
                cpu0 = time.process_time()
                try:
                    await asyncio.gather(*(self.drive(v, msg) for v in ours))
                finally:
                    gc.enable()
                report = self._report(msg.episode, time.process_time() - cpu0)
                self.bus.publish(keyspace.world(self.run, "report", self.vehicles[0]),
                                 self._signed(self.vehicles[0], m.encode(report)))

    # -- the radio: which road cells this process listens to ------------------------------
    CELL_MARGIN_M = keyspace.CELL_M   # subscribe this far beyond the range (>90 ticks ahead)

    def _wanted(self, margin_m: float) -> set | None:
        if self._radio is None:
            return None
        out: set[int] = set()
        for x in self._at.values():
            out.update(keyspace.cells_within(x, self._radio + margin_m))
        return out

    def _listen(self) -> None:
        """Subscribe to the road cells our vehicles' radios reach (plus a margin, so that a
        cell is listened to long before a vehicle needs it), drop those out of reach by two
        margins; every cell with unlimited range."""
        need = self._wanted(self.CELL_MARGIN_M)
        if need is None:
            need = {keyspace.ANY}
            keep = need
        else:
            keep = self._wanted(2 * self.CELL_MARGIN_M)
        for cell in [c for c in self._cells if c not in keep]:
            for h in self._cells.pop(cell):
                self.bus.unsubscribe(h)
        for cell in need:
            if cell not in self._cells:
                self._cells[cell] = [self.bus.subscribe(
                    keyspace.v2v(self.run, keyspace.ANY, "state", cell), self._on_v2v)]

    # -- bundles: only from the CAVs that may be our vehicles' parents -------------------------
    PARENT_LINGER_TICKS = 15    # keep listening this long after a CAV was last a candidate

    def _listen_parents(self, candidates, tick: int) -> None:
        """Listen for the bundles of a vehicle's parent candidates of this tick (its core's
        `parent_candidates`) before its State goes out: a parent resolves only after every
        State of the tick in its reach has come (verified or not), so the subscription
        reaches the router ahead of the bundle it is for (the Zenoh link is ordered;
        tests/test_transport.py). Co-hosted parents' bundles come in memory."""
        named, local = self._named, self.mail.local
        for p in candidates:
            if p in local:
                continue
            named[p] = tick
            if p not in self._bundles:
                self._bundles[p] = self.bus.subscribe(keyspace.v2v(self.run, p, m.BUNDLE),
                                                      self._on_v2v)

    def _forget_parents(self, tick: int) -> None:
        """Stop listening for the bundles of CAVs none of ours named for a while (all: -1)."""
        for p in [p for p in self._bundles
                  if tick < 0 or tick - self._named.get(p, -10 ** 9) > self.PARENT_LINGER_TICKS]:
            self.bus.unsubscribe(self._bundles.pop(p))
            self._named.pop(p, None)

    def _on_v2v(self, key: str, payload: bytes) -> None:
        self._load["received"] += 1
        self.mail.on_bus(key, payload)

    def _signed(self, vid: int, payload: bytes) -> bytes:
        """A world-link message signed by vehicle `vid`'s key (signed runs)."""
        return self.signers[vid].wrap(self.mail.episode, payload) if self.signers else payload

    def _publish_v2v(self, kind: str, msg) -> None:
        """Straight into our own mailbox (co-hosted vehicles share a process: no encoding, no
        network hop), and onto the bus (signed when the run is authenticated) only when a
        subscriber in another process matches: nobody else, nothing to encode or sign. An
        insider's transport attack decides what goes on the wire (`insider.Liar.wire`)."""
        liar = self._wire_liars.get(msg.sender)
        if liar is None:
            self.mail.store(msg)
            return self._put(kind, msg, msg.x)
        if liar.attack.name not in insider.UNHEARD:     # its co-hosted vehicles take it once
            self.mail.store(msg)
        for wmsg, key_x in liar.wire(kind, msg, msg.tick):
            self._put(kind, wmsg, key_x, msg.sender)

    def _put(self, kind: str, msg, key_x: float, signer: int | None = None) -> None:
        """Publish `msg` on the key of the road cell of `key_x` [m], signed by `signer`
        (default: its sender; a Sybil ghost's is signed by its liar)."""
        cell = keyspace.cell_of(key_x)
        key = self._keys.get((msg.sender, kind, cell))
        if key is None:           # a new cell: its matching status may not be known yet
            key = self._keys[(msg.sender, kind, cell)] = keyspace.v2v(self.run, msg.sender, kind,
                                                                      cell)
        elif not self.bus.has_subscribers(key):
            return
        payload = m.encode(msg)
        if self.signers:
            payload = self.signers[msg.sender if signer is None else signer].wrap(
                self.mail.episode, payload)
        self.bus.publish(key, payload)

    def _send_command(self, command: m.Command, sense: m.Sense) -> None:
        """Queue a resolved Command; publish the tick's batch when every co-hosted CAV that the
        world sensed this tick has resolved (all of them wait on the same deadline)."""
        batch = self._outbox.setdefault(command.tick, [])
        batch.append(command)
        if len(batch) == sum(1 for j in sense.live if j in self.mail.local):
            del self._outbox[command.tick]
            self.bus.publish(self._command_key, self._signed(self.vehicles[0], m.encode(
                m.CommandBatch(sender=self.vehicles[0], tick=command.tick, commands=batch,
                               published_unix=time.time(), episode=self.mail.episode))))
            if command.tick % 30 == 0:      # housekeeping once per process, after the tick's work
                self.mail.forget_before(command.tick)
            if command.tick % 5 == 0:
                self._forget_parents(command.tick)

    async def _realtime_usable(self, inbox, kind: str, senders, tick: int, sense) -> list:
        """Real-time mode: this tick's messages of `kind` from `senders` that the channel admits
        by the wall deadline (`Inbox.admit_realtime`), each handed over only once its time has
        come. Returns [(msg, virtual arrival)]."""
        out = []
        v2v, received_at = self.mail.v2v, self.mail.received_at
        for j in sorted(senders):
            k = (kind, j, tick)
            msg = v2v.get(k)
            if msg is None:
                continue
            admitted = inbox.admit_realtime(msg, received_at[k], tick, sense.deadline_unix,
                                            sense.tick_start_unix)
            if admitted is None:
                continue
            at, arrival = admitted
            wait = at - time.time()
            if wait > 0:
                await asyncio.sleep(wait)
            out.append((msg, arrival))
        return out

    def _report(self, episode: int, cpu_s: float) -> m.Report:
        """This episode's counters (rejections since the last report included); `cpu_s`: this
        process's CPU time over the episode [s]."""
        self._load["verified"] += self.mail.verified      # this episode's signature checks
        self.mail.verified = 0
        r = m.Report(sender=self.vehicles[0], episode=episode, vehicles=list(self.vehicles),
                     security=self.security,
                     rejected=dict(self.mail.rejected), channel=dict(self._channel_counts),
                     fallbacks=dict(self._fallbacks), transport_faults=self.transport_faults,
                     v2v=dict(self._load), cpu_s=cpu_s,
                     misbehaviour=self._misbehaviour[:m.MAX_REPORTS])
        self._misbehaviour = []
        self.mail.rejected.clear()
        self.transport_faults = 0
        return r

    async def drive(self, vid: int, start: m.EpisodeStart) -> None:
        """One vehicle through one episode."""
        cfg = episode_config(start)
        spec = cfg.faults
        core = VehicleCore(vid, cfg.shield, compute_s=spec.compute,
                           inbox=chan.Inbox(chan.Channel(spec, start.seed), vid, DT_S),
                           profile=cfg.profile)
        policy = copy.copy(make_policy(start.policy))
        policy.reset(start.seed, vid)
        liar = next((insider.Liar(a, start.seed) for a in cfg.insider if a.vehicle == vid),
                    None)
        if liar is not None and liar.attack.name in insider.TRANSPORT:
            self._wire_liars[vid] = liar
        else:
            self._wire_liars.pop(vid, None)
        mail, run, to = self.mail, self.run, self.timeout_s
        self.bus.publish(keyspace.world(run, "ready", vid), self._signed(vid, m.encode(
            m.Ready(sender=vid, episode=start.episode, process=self.vehicles[0]))))
        tick = 0
        while True:
            got = await mail.wait(lambda: (vid, tick) in mail.senses or mail.world_lost
                                  or mail.episode != start.episode
                                  or isinstance(mail.control, (m.EpisodeEnd, m.Shutdown)),
                                  timeout=to * 3)
            # a newer episode began (this process fell behind, e.g. paused): this one is over
            sense = (mail.senses.get((vid, tick)) if mail.episode == start.episode
                     else None)
            if sense is None:
                if not got:
                    self.transport_faults += 1
                break
            try:
                await self._tick(core, policy, vid, tick, sense, liar)
            except ShieldInputError as e:      # this vehicle brakes in lane; the agent lives
                log.error("vehicle %d, tick %d: %s; braking in lane", vid, tick, e)
                accel, steer = core.fail_safe("bad-input")
                self._fallbacks["bad-input"] += 1
                self._send_command(m.Command(sender=vid, tick=tick, accel=accel, steering=steer,
                                             fallback="bad-input"), sense)
            tick += 1
        self._channel_counts.update(core.inbox.counts)

    async def _tick(self, core, policy, vid: int, tick: int, sense, liar=None) -> None:
        """One vehicle through one tick (the core's events in order, messages in between)."""
        mail, to = self.mail, self.timeout_s
        state = core.sense(tick, sense.own, sense.seen)
        self._listen_parents(core.parent_candidates(self._cavs), tick)
        needs = core.state_needs(self._cavs)
        audit = core.audited(self._cavs)
        self._publish_v2v("state", state if liar is None else liar.state(state))
        if self._radio is not None:
            old = self._at.get(vid)
            self._at[vid] = sense.own.x
            if old is None or keyspace.cell_of(old) != keyspace.cell_of(sense.own.x):
                self._listen()
        live = set(sense.live)          # a CAV without a live agent sends nothing
        if sense.hears is not None:     # the radio's reach: only these States will come
            live &= set(sense.hears) | {vid}
        silent = self._silent            # timed out once this episode: treated as dead
        others = [j for j in sense.live if j != vid and j in live and j not in silent]
        load = self._load
        load["vehicle_ticks"] += 1
        realtime = sense.deadline_unix > 0.0
        # the States its core needs (verified, handed over); the others' are kept, unverified
        deferred = self._deferred.setdefault(vid, {})
        wanted = []
        for j in others:
            if j in needs or j == audit:
                wanted.append(j)
            else:
                q = deferred.get(j)
                if q is None:
                    q = deferred[j] = deque(maxlen=DEFERRED_STATES)
                q.append((tick, sense.deadline_unix, sense.tick_start_unix))
        # every State in reach must have come (its sender's subscriptions went out before it:
        # no bundle of ours can then pass them by), the needed ones verified
        wait_s = max(0.0, sense.deadline_unix - time.time()) if realtime else to * V2V_WAIT_SHARE
        if not await mail.wait_messages([("state", j, tick) for j in others], wait_s,
                                        verify=[("state", j, tick) for j in wanted]) \
                and not realtime:
            self.transport_faults += 1
            missing = [j for j in others if not mail.has(("state", j, tick))
                       and j not in mail.dead]
            silent.update(missing)       # (the design's rule: a sender that timed out is dead)
            for j in missing:            # nor are its older States caught up
                deferred.pop(j, None)
            log.error("vehicle %d: State of tick %d missing from %s; not waited for again "
                      "this episode", vid, tick, missing)
        for j in [j for j in deferred if j in needs]:   # needed now: what it did not hear
            kept = reversed(deferred.pop(j))
            if not realtime:     # each verified only as the core takes it
                core.hear_deferred(st for t, _, _ in kept if (st := mail.state(j, t)))
                continue
            for t, deadline, start in kept:
                st = mail.state(j, t)
                admitted = None if st is None else core.inbox.admit_realtime(
                    st, mail.received_at[("state", j, t)], t, deadline, start)
                if admitted is not None:
                    core.on_message(st, admitted[1])
                    break
        if realtime:
            for st, arrival in await self._realtime_usable(core.inbox, "state", wanted, tick,
                                                           sense):
                core.on_message(st, arrival)
        else:
            for j in wanted:
                st = mail.v2v.get(("state", j, tick))
                if st is not None:
                    core.hear(st)
            heard = sum(1 for j in others if mail.has(("state", j, tick)))
            load["heard"] += heard
            load["heard_max"] = max(load["heard_max"], heard)
        core.states_in()
        if core.decision_due:
            core.decide(policy.act(core.observation()))
        parents = core.prepare()
        unheard = [p for p in parents if p in live and p not in mail.local
                   and p not in self._bundles]
        if unheard:          # not a candidate at `sense` (a bug, or a lie): worst case for it
            load["parents_not_listened"] += len(unheard)
            log.error("vehicle %d, tick %d: parents %s were not candidates; taken as missing",
                      vid, tick, unheard)
        wait_s = max(0.0, sense.deadline_unix - time.time()) if realtime else to * V2V_WAIT_SHARE
        if parents and not await mail.wait_messages(
                [(kind, p, tick) for p in parents if p in live and p not in silent
                 and p not in unheard for kind in m.PARENT_KINDS], wait_s) and not realtime:
            self.transport_faults += 1
            missing = [p for p in parents if p in live and any(
                (kind, p, tick) not in mail.v2v for kind in m.PARENT_KINDS)]
            silent.update(missing)
            for p in missing:
                deferred.pop(p, None)
            log.error("vehicle %d: parent inputs of tick %d missing from %s; not waited for "
                      "again this episode", vid, tick, missing)
        for kind in m.PARENT_KINDS:
            if realtime:
                for msg, arrival in await self._realtime_usable(core.inbox, kind, parents,
                                                                tick, sense):
                    core.on_message(msg, arrival)
                continue
            for p in parents:
                msg = mail.v2v.get((kind, p, tick))
                if msg is not None:
                    core.hear(msg)
        (accel, steer), si, gp = core.resolve()
        self._misbehaviour.extend(core.take_reports())
        if liar is not None:         # an insider: it broadcasts a lie, commands what it applies
            bsi, bgp = liar.inputs(si, gp, core.own.speed)
            accel, steer = liar.command((accel, steer))
            si = msgspec.structs.replace(si, accel=accel, next_speed=max(
                0.0, core.own.speed + accel * DT_S))
            self._publish_v2v(m.BUNDLE, m.ParentInputs(safe_input=bsi, gparam=bgp))
        else:
            self._publish_v2v(m.BUNDLE, m.ParentInputs(safe_input=si, gparam=gp))
        d = core.diagnostics
        if d.fallback:
            self._fallbacks[d.fallback] += 1
        self._send_command(m.Command(sender=vid, tick=tick, accel=accel, steering=steer,
                                     fallback=d.fallback, slack=d.slack,
                                     next_speed=si.next_speed if core.shield != "none"
                                     else None), sense)
