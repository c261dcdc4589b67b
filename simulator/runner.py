"""The in-process runner: one loop drives the world and every vehicle core, tick by tick.

Each tick: sense -> every CAV publishes State, received through the channel (`FaultSpec`: loss,
latency, deadline in virtual time) -> (decision ticks) each CAV's policy picks a meta-action from
its core's own observation -> cores prepare and resolve in topological order (front to rear),
each receiving its parents' SafeInput/GParam of this tick through the channel -> the world
integrates the commands. An episode is 100 decisions = 300 ticks (the reference simulates only
one tick of its last decision; we simulate all three) and ends early when a CAV crashes.
"""

from __future__ import annotations

import copy
from collections import deque

import msgspec
import numpy as np

from v2x_mass import channel as chan
from v2x_mass.config import EpisodeConfig  # noqa: F401 - one home; re-exported here
from v2x_mass import insider as ins
from v2x_mass import keyspace, topology
from v2x_mass.geometry import pairs_within_x
from v2x_mass.dynamics import DT_S, TICKS_PER_DECISION, TICKS_PER_EPISODE
from v2x_mass.messages import BUNDLE, ParentInputs, encode
from v2x_mass.vehicle import DEFERRED_STATES, VehicleCore

from .invariants import reported_exception
from .metrics import EpisodeMetrics, MetricsRecorder
from .scenario import radio_range_m
from .world import World
from v2x_mass.errors import UserError

SHIELDS = ("none", "hss", "mass", "cs")


class ConfigError(UserError, ValueError):
    """A bad run configuration (unknown shield, traffic, ...)."""


def radio_reach(x_m, range_m: float) -> list[list[int]]:
    """The radio medium of finite range: for each transmitter position x [m] (index k), the
    indices of the others within `range_m` along x, ascending — the candidates a receiver's
    radio physically gets (its inbox then decides by the exact distance), in O(N log N + pairs).
    The in-process runner hears these; the world process tells each agent the same."""
    rec, snd = pairs_within_x(np.asarray(x_m, dtype=float), range_m)
    bounds = np.searchsorted(rec, np.arange(len(x_m) + 1))
    snd = snd.tolist()
    return [snd[bounds[k]:bounds[k + 1]] for k in range(len(x_m))]


class Episode:
    """One episode, advanced one decision (3 ticks) at a time."""

    def __init__(self, seed: int, config: EpisodeConfig, world: World | None = None,
                 invariants: bool = True, cores: bool = True):
        """`invariants=False` skips the per-tick barrier invariants (training rollouts);
        `cores=False` builds no vehicle cores (the world process: its CAVs' cores run in the
        agent processes; it drives the episode by `begin_tick`/`end_tick` only)."""
        if config.shield not in SHIELDS:
            raise ConfigError(f"unknown shield {config.shield!r}; choose one of {', '.join(SHIELDS)}")
        self.profile = config.profile.name
        self.config = config
        self.seed = seed
        self.world = world if world is not None else World(config.traffic, seed, config.mixed)
        self.world.paper_steering = config.profile.switches.paper_steering
        core_shield = "none" if config.shield == "cs" else config.shield
        spec = config.faults
        radio = radio_range_m(config.traffic, spec.range_m)
        if radio != spec.range_m:
            spec = msgspec.structs.replace(spec, range_m=radio)
        self.channel = chan.Channel(spec, seed)
        self.cores = {i: VehicleCore(i, core_shield, compute_s=spec.compute,
                                     inbox=chan.Inbox(self.channel, i, DT_S),
                                     profile=config.profile)
                      for i in (self.world.cav_ids if cores else ())}
        self.liars = {}
        self.unheard: set[int] = set()   # insiders whose V2V no receiver takes (`insider.UNHEARD`)
        for a in config.insider:
            if a.vehicle not in self.world.cav_ids:
                raise ConfigError(f"--insider: vehicle {a.vehicle} is no CAV of this episode "
                                  f"(its CAVs: {', '.join(map(str, self.world.cav_ids))})")
            if cores and a.name in ins.UNHEARD:     # its effect: no receiver takes its V2V
                self.unheard.add(a.vehicle)
            elif cores and a.name not in ins.TRANSPORT:
                self.liars[a.vehicle] = ins.Liar(a, seed)
        self.metrics = MetricsRecorder(self.world, invariants,
                                       exclude={a.vehicle for a in config.insider})
        self.supervisor = None
        if config.shield == "cs":
            from .supervisor import PrioritySupervisor
            self.supervisor = PrioritySupervisor()
        self.done = False
        self._sensed_tick = -1   # the tick whose sensing and States the cores have
        self._caps: dict[int, float] = {}   # the yield commitments broadcast this tick
        # receiver -> sender -> the States it did not need yet (`VehicleCore.state_needs`)
        self._deferred: dict[int, dict[int, deque]] = {i: {} for i in self.world.cav_ids}
        self.tap = None          # optional (key tail, wire bytes) hook for every V2V message

    @property
    def tick(self) -> int:
        return self.world.tick

    def observations(self) -> np.ndarray:
        """(n_cavs, 30) policy observations of the current tick in `world.cav_ids` order, each
        from its own core's knowledge (sensing and States of this tick are taken first)."""
        self._sense_tick()
        return np.stack([self.cores[i].observation() for i in self.world.cav_ids])

    def step_decision(self, actions: dict[int, int], on_tick=None) -> None:
        """Apply one meta-action per CAV and simulate the decision's ticks."""
        if self.supervisor is not None:
            actions = self.supervisor.filter(self.world, self.cores, actions)
        for k in range(TICKS_PER_DECISION):
            self._tick(actions if k == 0 else None)
            if on_tick is not None:
                on_tick(self)
            if self.done:
                return

    def begin_tick(self) -> dict:
        """Sensing for every CAV at the start of a tick: {cav id: [Observed]}."""
        return self.world.sense_all(self.config.sensing_range)

    def end_tick(self, commands: dict[int, tuple[float, float]],
                 announced: dict[int, float] | None = None,
                 explained: set[int] | None = None, caps: dict[int, float] | None = None,
                 reports=()) -> None:
        """Integrate the CAVs' commands, record metrics, detect the episode's end.

        `announced`: each shielded CAV's announced next speed, `explained`: the CAVs whose shield
        reported slack or a fallback (the invariants check the world applied the announcements
        and count the barrier exceptions the shields did not report; ignored without a shield);
        `caps`: the yield commitments broadcast this tick; `reports`: this tick's
        MisbehaviourReports."""
        if self.config.shield not in ("hss", "mass"):
            announced = explained = caps = None
        elif self.profile == "paper":     # no braking barrier to explain exceptions of
            explained = None
        w = self.world
        w.step(commands)
        self.metrics.after_tick(w.tick % TICKS_PER_DECISION == 0, explained, announced, caps,
                                reports)
        if w.any_cav_crashed or w.tick >= TICKS_PER_EPISODE:
            self.done = True

    def _sense_tick(self) -> None:
        """Sensing, State publication and State reception of the current tick (once)."""
        w = self.world
        tick = w.tick
        if self._sensed_tick == tick:
            return
        self._sensed_tick = tick
        sensed = self.begin_tick()
        cores = self.cores
        states = [cores[i].sense(tick, w.observed(i), sensed[i]) for i in w.cav_ids]
        liars = self.liars
        if liars:
            states = [liars[st.sender].state(st) if st.sender in liars else st for st in states]
        self._caps = {st.sender: st.speed_cap for st in states if st.speed_cap is not None}
        if self.tap is not None:
            for st in states:
                self.tap(keyspace.v2v_rel(st.sender, "state", st.x), encode(st))
        cavs, unheard = frozenset(w.cav_ids), self.unheard
        needs = {r: cores[r].state_needs(cavs) for r in w.cav_ids}
        audits = {r: cores[r].audited(cavs) for r in w.cav_ids}
        if self.channel.spec.range_m is None:        # every radio hears every other
            reach = [[k for k, st in enumerate(states) if st.sender != r] for r in w.cav_ids]
        else:
            reach = radio_reach([st.x for st in states], self.channel.spec.range_m)
        for r, heard in zip(w.cav_ids, reach):
            core, need, deferred, audit = cores[r], needs[r], self._deferred[r], audits[r]
            for j in [j for j in deferred if j in need]:   # needed now: what it did not hear
                core.hear_deferred(reversed(deferred.pop(j)))
            for k in heard:
                st = states[k]
                if st.sender in unheard:
                    continue
                if st.sender in need or st.sender == audit:
                    core.hear(st)
                else:
                    q = deferred.get(st.sender)
                    if q is None:
                        q = deferred[st.sender] = deque(maxlen=DEFERRED_STATES)
                    q.append(st)
            core.states_in()

    def _tick(self, actions: dict[int, int] | None) -> None:
        self._sense_tick()
        w, cores = self.world, self.cores
        if actions is not None:
            for i, a in actions.items():
                cores[i].decide(a)
        published: dict[int, tuple] = {}
        commands = {}
        announced = {}
        for i in topology.topological_order((i, w.x[i]) for i in w.cav_ids):
            core = cores[i]
            for p in core.prepare():
                for msg in published.get(p, ()):
                    core.hear(msg)
            cmd, si, gp = core.resolve()
            liar = self.liars.get(i)
            if liar is not None:
                si, gp = liar.inputs(si, gp, core.own.speed)
                cmd = liar.command(cmd)
            if self.tap is not None:          # as an agent publishes them
                self.tap(keyspace.v2v_rel(i, BUNDLE, si.x),
                         encode(ParentInputs(safe_input=si, gparam=gp)))
            if i not in self.unheard:
                published[i] = (si, gp)
            commands[i] = cmd
            announced[i] = si.next_speed
        explained = {i for i, c in cores.items()
                     if reported_exception(c.diagnostics.slack, c.diagnostics.fallback)}
        reports = [r for i in w.cav_ids for r in cores[i].take_reports()]
        self.end_tick(commands, announced, explained, self._caps, reports)

    def finish(self) -> EpisodeMetrics:
        return self.metrics.finish()


def run_episode(seed: int, config: EpisodeConfig, policy, on_tick=None,
                reward=None, world: World | None = None) -> EpisodeMetrics:
    """Run one episode with `policy` (a policy object; each CAV gets its own copy). With
    `reward` (`simulator.rewards.RewardWeights`) the metrics carry the episode's team reward: the
    sum over decisions of the CAVs' mean regional reward, as training counts it. `world`: a
    constructed scene (`World(spawns=...)`) instead of the seed's generated one."""
    ep = Episode(seed, config, world)
    team = 0.0
    policies = {}
    for i in ep.world.cav_ids:
        p = copy.copy(policy)
        p.reset(seed, i)
        policies[i] = p
    while not ep.done:
        obs = ep.observations()
        actions = {i: policies[i].act(obs[k]) for k, i in enumerate(ep.world.cav_ids)}
        ep.step_decision(actions, on_tick)
        if reward is not None:
            from .rewards import regional_rewards
            team += float(np.mean(list(regional_rewards(ep.world, reward).values())))
    m = ep.finish()
    if reward is not None:
        m.team_reward = team
    return m
