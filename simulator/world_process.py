"""The world as a process: the simulated world (`simulator.world`) behind a per-tick barrier
over a bus.

Per tick it publishes each agent process's CAVs' sensing (own state, sensed vehicles, the list
of live CAVs, and with finite radios each CAV's radio reach) in one `SenseBatch` on that
process's key (no observation: each CAV computes its own from what it knows), waits until
every live CAV's `Command` of the tick has arrived (in one `CommandBatch` per agent process),
and integrates. The same `Episode` code as the in-process runner does the sensing, stepping and
metrics, so both modes give the same digest.

In real-time mode ticks start every 1/15 s of wall time; Sense carries the tick's wall deadline
(start + the fault spec's deadline, 50 ms by default); a command not in by then is late and the
vehicle gets the fail-safe command for that tick.

A dead vehicle (its agent's liveliness token is gone, or its command is missing after the
timeout) follows the documented fail-safe rule: it brakes at the maximum (-12.5 m/s^2) and keeps
its current lane. The episode goes on.
"""

from __future__ import annotations

import asyncio
import gc
import time
from collections import Counter
from pathlib import Path

import numpy as np

from v2x_mass import control
from v2x_mass.config import to_builtins
from v2x_mass import keyspace
from v2x_mass import messages as m
from v2x_mass.dynamics import A_MIN_MPS2, DT_S
from v2x_mass.mailbox import Mailbox
from v2x_mass.world_link import DROP, WorldLinkIntake

from .invariants import reported_exception
from .runner import Episode, EpisodeConfig, radio_reach


def _v2v_load(load: Counter, heard_max: int) -> dict:
    """Per vehicle and tick: the V2V samples its agent process received from the bus (shared
    among the process's vehicles), the States in its radio's reach that came (mean, max; its
    core hears only those it needs: `VehicleCore.state_needs`), the signatures its process
    checked."""
    vt = max(load.get("vehicle_ticks", 0), 1)
    return {"vehicle_ticks": load.get("vehicle_ticks", 0),
            "received_per_vehicle_tick": load.get("received", 0) / vt,
            "states_heard_per_vehicle_tick": load.get("heard", 0) / vt,
            "states_heard_max": heard_max,
            # signatures its agent process checked (V2V and the world's), per vehicle-tick
            "verified_per_vehicle_tick": load.get("verified", 0) / vt,
            # parents a core named that its process did not listen to (a candidate rule's miss)
            "parents_not_listened": load.get("parents_not_listened", 0)}


class _Gone:
    """Vehicles without a live agent: dead (liveliness lost) or never hosted by any agent. A
    vehicle that died stays gone for the rest of its episode (an agent that comes back, e.g.
    after a pause longer than the session lease, rejoins at the next episode: its core cannot
    skip the ticks it missed)."""

    def __init__(self, server):
        self.server = server
        self.this_episode: set[int] = set()       # died during the current episode

    def __contains__(self, vid: int) -> bool:
        s = self.server
        if vid in self.this_episode:
            return True
        if vid in s.mail.dead or vid not in s.alive:
            if s.current is not None and not s.current.done:
                self.this_episode.add(vid)
            return True
        return False


def dead_vehicle_command(world, i: int) -> tuple[float, float]:
    """Fail-safe of a vehicle whose agent is gone: full braking, keep the current lane."""
    lane = int(world.lane[i])
    return A_MIN_MPS2, control.steering_control(lane, float(world.x[i]), float(world.y[i]),
                                                float(world.heading[i]), float(world.speed[i]),
                                                world.paper_steering)


def _signed_by_its_sender(holder: int, msg) -> str | None:
    return None if holder == msg.sender else "sender-not-certified"


class WorldServer:
    def __init__(self, bus, run: str, config: EpisodeConfig, policy: str, timeout_s: float = 10.0,
                 realtime: bool = False, access=None, keys=None):
        """`access` (`v2x_mass.access.Access`): which vehicles each agent identity may command
        (None: any; an unauthenticated run). `keys`: the run's key folder; the world then signs
        its sensing and episode control with world.key and takes only agents' messages signed
        by the vehicle they name (None: unsigned world links)."""
        self.access = access
        self.signer = self.verifier = None
        if keys is not None:
            from v2x_mass import security
            self.signer = security.load_signer(keys, run, security.WORLD)
            self.verifier = security.Verifier(
                run, security.load_authority_public(Path(keys) / "authority.pub"))
        self.on_tick = None      # optional callable after every tick (progress)
        self.current = None      # the episode being run
        self.index = -1          # and its index
        self.bus = bus
        self.run = run
        self.config = config
        self._start_config = to_builtins(config)     # what every EpisodeStart carries
        self.policy = policy
        self.timeout_s = timeout_s
        self.mail = Mailbox(run)
        self._intake = WorldLinkIntake(self.verifier, self.mail.reject)
        self.gone = _Gone(self)
        self.commands: dict[tuple[int, int], m.Command] = {}    # (tick, vehicle) -> command
        self.ready: set[tuple[int, int]] = set()
        self.reports: dict[int, list] = {}
        self.alive: set[int] = set()
        # tick start -> every live CAV's safe input published (by the agents' wall clocks: one
        # host, or synchronised clocks as real-time mode assumes anyway)
        self.tick_latency_ms: list[float] = []
        self.command_latency_ms: list[float] = []   # tick start -> every command in, here
        self.sense_latency_ms: list[float] = []     # tick start -> the SenseBatch published
        self.published: dict[int, float] = {}       # tick -> newest batch publication [unix s]
        self.transport_faults = 0
        self.dead_rule_ticks = 0
        self.realtime = realtime          # wall-clock 15 Hz ticks with wall deadlines
        self.late_commands = 0
        self.overruns = 0
        # per episode: (ticks, their wall time [s], this process's CPU time over them [s]: the
        # world and the router it hosts)
        self.tick_costs: dict[int, tuple[int, float, float]] = {}
        bus.subscribe(keyspace.world(run, "command", keyspace.ANY), self._on_world)
        bus.subscribe(keyspace.world(run, "ready", keyspace.ANY), self._on_world)
        bus.subscribe(keyspace.world(run, "report", keyspace.ANY), self._on_world)
        # the observer checks what each CAV broadcast (its SafeInput as its children got it,
        # its State's yield commitment), not only its Command
        self.broadcast: dict[tuple[int, int], float] = {}    # (tick, vehicle) -> next speed
        self.caps: dict[tuple[int, int], float] = {}         # (tick, vehicle) -> speed cap
        for kind in ("state", m.BUNDLE):
            bus.subscribe(keyspace.v2v(run, keyspace.ANY, kind), self._on_broadcast)
        bus.watch_liveliness(keyspace.alive(run, keyspace.ANY), self._on_alive)
        bus.liveliness(keyspace.alive(run, keyspace.WORLD))    # its loss ends the agents
        self.process_of: dict[int, int] = {}       # vehicle -> its agent process (first vehicle)
        bus.prepare([keyspace.control(run)])

    def _on_alive(self, key: str, alive: bool) -> None:
        vid = keyspace.vehicle_of_token(key)
        if vid is None:
            return
        (self.alive.add if alive else self.alive.discard)(vid)
        self.mail.on_liveliness(key, alive)

    def _on_world(self, key: str, payload: bytes) -> None:
        """An agent's ready, command batch or report: the cheap checks on its content first,
        then (signed runs) its certificate and signature (`world_link`)."""
        sender = keyspace.last_chunk(key)
        msg = self._intake.accept(key, payload, lambda msg: self._agent_content(sender, msg),
                                  _signed_by_its_sender)
        if msg is None:
            return
        if isinstance(msg, m.CommandBatch):
            for c in msg.commands:
                self.commands[(c.tick, c.sender)] = c
            self.published[msg.tick] = max(self.published.get(msg.tick, 0.0), msg.published_unix)
        elif isinstance(msg, m.Ready):
            self.ready.add((msg.episode, msg.sender))
            self.process_of[msg.sender] = msg.sender if msg.process is None else msg.process
        elif isinstance(msg, m.Report):
            self.reports.setdefault(msg.episode, []).append(msg)
        self.mail.notify()

    def _agent_content(self, sender: str, msg) -> str | None:
        """The cheap checks of an agent's message (`world_link.ContentCheck`)."""
        if getattr(msg, "sender", None) is None or str(msg.sender) != sender:
            return "sender-mismatch"
        hosted = None if self.access is None else self.access.hosts(msg.sender)
        if isinstance(msg, m.CommandBatch):
            if hosted is not None and any(c.sender not in hosted for c in msg.commands):
                return "not-hosted"            # speaks for another's vehicle
            if msg.episode != self.index:      # late, of an episode that is over
                return DROP
            now = self.current.world.tick if self.current is not None else 0
            if msg.tick > now + 1:        # no agent is ahead of the world's sensing
                return "tick-ahead"
            if msg.tick < now:            # late: its tick has been integrated
                return DROP
        elif isinstance(msg, m.Report):
            if hosted is not None and not set(msg.vehicles) <= set(hosted):
                return "not-hosted"
            if not self.index - 1 <= msg.episode <= self.index:    # bounded: this run's last two
                return "report-episode"
            if any(r.sender == msg.sender for r in self.reports.get(msg.episode, [])):
                return "duplicate-report"
        return None

    def _on_broadcast(self, key: str, payload: bytes) -> None:
        """A CAV's State or bundle as its neighbours receive it: kept for the observer (the
        envelope is opened, not verified: the router's access rules let only the vehicle's own
        agent publish on its keys; content the receivers reject is still what was broadcast)."""
        if self.verifier is not None:
            from v2x_mass.security import RejectedMessage
            try:
                payload = self.verifier.envelope(payload).payload
            except RejectedMessage:
                return
        try:
            msg = m.decode(payload)
        except m.MessageError:
            return
        now = self.current.world.tick if self.current is not None else 0
        if not now <= msg.tick <= now + 1:     # only the ticks being integrated (bounded)
            return
        if isinstance(msg, m.ParentInputs):
            self.broadcast[(msg.tick, msg.sender)] = msg.safe_input.next_speed
        elif isinstance(msg, m.State) and msg.speed_cap is not None:
            self.caps[(msg.tick, msg.sender)] = msg.speed_cap

    async def wait_for_agents(self, vehicles: list[int], timeout: float) -> bool:
        return await self.mail.wait(lambda: all(v in self.alive for v in vehicles), timeout)

    def _signed(self, payload: bytes) -> bytes:
        return payload if self.signer is None else self.signer.wrap(self.index, payload)

    def _control(self, msg) -> None:
        self.bus.publish(keyspace.control(self.run), self._signed(m.encode(msg)))

    async def episode(self, index: int, seed: int):
        ep = self.current = Episode(seed, self.config, cores=False)
        self.index = index
        self.gone.this_episode.clear()
        w = ep.world
        spec = self.config.faults
        self.commands.clear()         # late ones of the last episode
        self.published.clear()
        self.broadcast.clear()
        self.caps.clear()
        self._control(m.EpisodeStart(run=self.run, episode=index, seed=seed, cavs=list(w.cav_ids),
                                     policy=self.policy, config=self._start_config,
                                     radio_range=ep.channel.spec.range_m,
                                     start_x=[float(w.x[i]) for i in w.cav_ids]))
        await self.mail.wait(lambda: all((index, i) in self.ready or i in self.gone
                                         for i in w.cav_ids), self.timeout_s)
        # an agent that did not say ready (still busy with an episode it fell behind in) sits
        # this one out: its vehicles brake, and it rejoins at the next
        self.gone.this_episode.update(i for i in w.cav_ids if (index, i) not in self.ready)
        gc.collect()
        gc.disable()          # no collector pauses inside a tick; collect between episodes
        wall0, cpu0 = time.perf_counter(), time.process_time()
        try:
            await self._ticks(ep, spec, time.time())
        finally:
            gc.enable()
        self.tick_costs[index] = (w.tick, time.perf_counter() - wall0, time.process_time() - cpu0)
        self._control(m.EpisodeEnd(episode=index))

        def reported():
            done = {v for r in self.reports.get(index, []) for v in r.vehicles}
            return all(i in done or i in self.gone for i in w.cav_ids)
        await self.mail.wait(reported, self.timeout_s)
        metrics = ep.finish()
        found = Counter(x.reason for r in self.reports.get(index, []) for x in r.misbehaviour)
        metrics.misbehaviour_reports = sum(found.values())
        metrics.misbehaviour_by_reason = dict(sorted(found.items()))
        return metrics

    def _hears(self, ep, live: list[int]) -> dict[int, list[int]] | None:
        """The radio medium: for each live CAV, the live CAVs within radio range along x this
        tick (the in-process runner's candidates exactly); None with unlimited range."""
        radio = ep.channel.spec.range_m
        if radio is None:
            return None
        reach = radio_reach(ep.world.x[live], radio)
        return {i: [live[j] for j in heard] for i, heard in zip(live, reach)}

    def _sense_batch(self, ep, t0: float, deadline: float) -> tuple[list, list[int]]:
        """The encoded SenseBatches of the world's current tick, one per agent process with only
        its vehicles' sensing, as [(key, bytes)], and the live CAVs."""
        w = ep.world
        sensed = ep.begin_tick()
        live = [i for i in w.cav_ids if i not in self.gone]
        hears = self._hears(ep, live)
        groups: dict[int, list[int]] = {}
        for i in live:
            groups.setdefault(self.process_of.get(i, i), []).append(i)
        out = []
        for process, vehicles in groups.items():
            table: list = []
            index: dict[tuple[int, int], int] = {}

            def at(o) -> int:          # every vehicle's state once (all sensed ones are exact;
                key = (o.id, o.lane)   # the obstacle of each zone is one more, by its lane)
                k = index.get(key)
                if k is None:
                    k = index[key] = len(table)
                    table.append(o)
                return k
            senses = [m.Sensed(i, at(w.observed(i)), [at(s) for s in sensed[i]],
                               None if hears is None else hears[i]) for i in vehicles]
            out.append((keyspace.world(self.run, "sense", process),
                        m.encode(m.SenseBatch(tick=w.tick, episode=self.index, vehicles=table,
                                              senses=senses, live=live, deadline_unix=deadline,
                                              tick_start_unix=t0 if self.realtime else 0.0))))
        return out, live

    async def _until(self, t: float) -> None:
        """Sleep until wall time t: the loop's timers wake up to ~1 ms late, so sleep short,
        then spin to the boundary so that the tick really starts on time."""
        delay = t - time.time()
        if delay > 0.002:
            await asyncio.sleep(delay - 0.002)
        while time.time() < t:
            pass

    async def _ticks(self, ep, spec, next_start: float) -> None:
        w = ep.world
        while not ep.done:
            tick = w.tick
            t0 = next_start if self.realtime else time.time()
            deadline = t0 + spec.deadline if self.realtime else 0.0
            # the simulated world does not move between ticks: in real-time mode it is sensed
            # (and the batch encoded) before the tick's start, and published at the start
            batch, live = self._sense_batch(ep, t0, deadline)
            if self.realtime:
                await self._until(t0)
                if live != [i for i in w.cav_ids if i not in self.gone]:    # an agent died
                    batch, live = self._sense_batch(ep, t0, deadline)
            for key, payload in batch:
                self.bus.publish(key, self._signed(payload))
            self.sense_latency_ms.append((time.time() - t0) * 1000.0)
            wait_s = max(0.0, deadline - time.time()) if self.realtime else self.timeout_s
            ok = await self.mail.wait(lambda: all((tick, i) in self.commands or i in self.gone
                                                  for i in live), wait_s)
            published = self.published.pop(tick, 0.0)
            if ok:
                self.command_latency_ms.append((time.time() - t0) * 1000.0)
                self.tick_latency_ms.append((max(published, t0) - t0) * 1000.0)
            elif self.realtime:
                self.late_commands += sum(1 for i in live if (tick, i) not in self.commands)
            else:
                self.transport_faults += 1
            commands, announced, explained = {}, {}, set()
            for i in w.cav_ids:
                c = self.commands.pop((tick, i), None)
                if c is None:
                    self.dead_rule_ticks += 1
                    commands[i] = dead_vehicle_command(w, i)
                else:
                    commands[i] = (c.accel, c.steering)
                    if c.next_speed is not None:      # the broadcast if it came, else its word
                        announced[i] = self.broadcast.pop((tick, i), c.next_speed)
                    if reported_exception(c.slack, c.fallback):
                        explained.add(i)
            caps = {i: self.caps.pop((tick, i)) for i in w.cav_ids if (tick, i) in self.caps}
            for k in [k for k in self.broadcast if k[0] <= tick]:
                del self.broadcast[k]
            ep.end_tick(commands, announced, explained, caps)
            if self.on_tick is not None:
                self.on_tick()
            if self.realtime:
                next_start = t0 + DT_S
                if time.time() > next_start:
                    self.overruns += 1
                    next_start = time.time()

    def runtime_summary(self, episodes: list[int]) -> dict:
        rej, chan, fb, load = Counter(self.mail.rejected), Counter(), Counter(), Counter()
        mis = Counter()
        heard_max, agents_cpu = 0, 0.0
        faults = self.transport_faults
        security = sorted({r.security for e in episodes for r in self.reports.get(e, [])})
        for e in episodes:
            for r in self.reports.get(e, []):
                rej.update(r.rejected)
                chan.update(r.channel)
                fb.update(r.fallbacks)
                faults += r.transport_faults
                heard_max = max(heard_max, r.v2v.get("heard_max", 0))
                mis.update(x.reason for x in r.misbehaviour)
                agents_cpu += r.cpu_s
                load.update({k: v for k, v in r.v2v.items() if k != "heard_max"})

        def stats(name, values):
            v = np.array(values) if values else np.zeros(1)
            return {f"{name}_p50_ms": float(np.median(v)), f"{name}_p99_ms": float(np.percentile(v, 99)),
                    f"{name}_max_ms": float(v.max())}
        return {**stats("tick_latency", self.tick_latency_ms),
                **stats("command_latency", self.command_latency_ms),
                **stats("sense_published", self.sense_latency_ms),
                "fallbacks": dict(fb), "rejected": dict(rej), "channel": dict(chan),
                "misbehaviour": dict(sorted(mis.items())),
                "v2v_load": _v2v_load(load, heard_max),
                "cpu": self._cpu(episodes, agents_cpu, load),
                "transport_faults": faults, "dead_vehicle_ticks": self.dead_rule_ticks,
                "late_commands": self.late_commands, "overruns": self.overruns,
                "security": security[0] if len(security) == 1 else security,
                "access": "off" if self.access is None else self.access.mechanism}

    def _cpu(self, episodes: list[int], agents_cpu_s: float, load: Counter) -> dict:
        """What the ticks cost in CPU time, per tick [ms]: the agent processes (every thread,
        Zenoh's included, from their reports) and this process (the world and its router;
        relay routers and recorders in processes of their own are not counted); `cores_busy`:
        both over the ticks' wall time (at the machine's core count the ticks are CPU-bound);
        `received_per_tick`: V2V samples delivered to agent processes per tick;
        `verified_per_tick`: signatures they checked per tick; `agents_ms_per_vehicle_tick`:
        the agents' CPU per CAV and tick (comparable across traffic sizes and layouts)."""
        costs = [self.tick_costs[e] for e in episodes if e in self.tick_costs]
        ticks = max(sum(c[0] for c in costs), 1)
        wall, world = sum(c[1] for c in costs), sum(c[2] for c in costs)
        return {"agents_ms_per_tick": agents_cpu_s / ticks * 1e3,
                "world_ms_per_tick": world / ticks * 1e3,
                "cores_busy": (agents_cpu_s + world) / wall if wall > 0 else 0.0,
                "received_per_tick": load.get("received", 0) / ticks,
                "verified_per_tick": load.get("verified", 0) / ticks,
                "agents_ms_per_vehicle_tick": agents_cpu_s / max(load.get("vehicle_ticks", 0), 1)
                * 1e3}

    def shutdown(self, reason: str = "done") -> None:
        self._control(m.Shutdown(reason=reason))
