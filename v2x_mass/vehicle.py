"""The sans-IO vehicle core: one CAV's knowledge, decisions and safe input, fed with events.

The core owns the protocol of a tick (DESIGN §3), in phases (`Phase`; an event out of order
raises `ProtocolError` naming the event and the phase), and tells its driver what to send and
what it waits for:
1. `sense` (own exact state and what the sensors see) -> the State to publish;
2. `parent_candidates` (whose bundles to listen for) and `state_needs` / `audited` (whose
   States to hear), then `hear` those States of this tick as they physically arrive
   (`hear_deferred` for a sender needed again), then `states_in`: the receiver side of the
   channel (`channel.Inbox`, virtual time) decides which are usable;
3. on decision ticks (`decision_due`) `observation` (the policy's input, from this core's own
   knowledge) then `decide` (meta-action -> set-points);
4. `prepare` (nominal command, lane-change permission, barrier set, parents by Algorithm 1) ->
   the parents whose SafeInput/GParam of this tick it waits for; `hear` them as they arrive;
5. `resolve` -> the command for the world plus its own SafeInput and GParam.
In real-time mode the driver admits messages by the wall clock (`Inbox.admit_realtime`) and
hands them over with `on_message`. No I/O, no clock: the in-process runner, the lockstep agent
and the real-time agent are thin drivers of this one machine.

A parent whose messages of this tick are missing is worst case for that parent only (it brakes at
the maximum from its last known state): MASS degrades to HSS for that constraint, and stays so
for that parent until its messages have come for a second (`LINK_QUIET_TICKS`). A neighbour
known only from an old message is predicted worst case over the message's age.

The shield's formulation is a strategy (`formulation`: `Provable`, ours with the promise, or
`Paper`, the paper-time HSS/MASS without one), chosen by `profile`; the protocol and the phases
are the same for both, and the core has no profile switch. Every transition of the phases is in
one table (`TRANSITIONS`) and goes through `_enter`.
"""

from __future__ import annotations

import enum
import math

import numpy as np
from msgspec.structs import replace

from . import channel as chan
from . import control, formulation, plausibility, roadmap, shield, topology
from .dynamics import A_MAX_MPS2, A_MIN_MPS2, DT_S, TICKS_PER_DECISION, course_cos
from .geometry import half_extent_y
from .messages import GParam, MisbehaviourReport, Observed, SafeInput, State
from .observation import PERCEPTION_M, observe
from .plan import OBSTACLE_ID, VIRTUAL_ID, Diagnostics, Plan

SHIELDS = ("none", "hss", "mass")
LATERAL_MARGIN_M = 0.5        # a vehicle this close laterally (beyond footprints) is a front
AGED_LATERAL_SHARE = math.sin(math.pi / 4)   # the lane controller's heading-command limit
INTENT_MAX_AGE_TICKS = 3             # one decision: a request is renewed at every decision
LINK_QUIET_TICKS = 15                # cooperate with a parent 1 s after its last missing message
DEFERRED_STATES = 30                # a driver keeps this many States per sender a core did not
                                    # need (`state_needs`), to hand over once it does
BEHIND_MARGIN_M = 1.0               # `parent_candidates`: beyond any rounding of the world's step
OBSTACLE_STOP_KEY = "obstacle-stop"   # the obstacle's second (optional) row in a front list


class Phase(enum.Enum):
    """Where a core is in its tick: what it accepts next."""

    IDLE = "idle"            # before the first tick: sense
    HEARING = "hearing"      # own State sent: the others' States of this tick (hear)
    DECIDING = "deciding"    # States in: observation, decide, prepare
    PARENTS = "parents"      # waiting for the parents' SafeInput/GParam (hear): resolve
    RESOLVED = "resolved"    # safe input sent: sense (the next tick)


# every transition: event -> (the phases that take it, the phase it leads to; None: stays).
# The first of states_in / observation / decide / prepare ends the hearing of States.
_ANY = tuple(Phase)
TRANSITIONS = {
    "sense": ((Phase.IDLE, Phase.RESOLVED), Phase.HEARING),
    "parent_candidates": ((Phase.HEARING,), None),
    "state_needs": ((Phase.HEARING,), None),
    "audited": ((Phase.HEARING,), None),
    "hear State": ((Phase.HEARING,), None),
    "states_in": ((Phase.HEARING,), Phase.DECIDING),
    "observation": ((Phase.HEARING, Phase.DECIDING), Phase.DECIDING),
    "decide": ((Phase.HEARING, Phase.DECIDING), Phase.DECIDING),
    "prepare": ((Phase.HEARING, Phase.DECIDING), Phase.PARENTS),
    "hear SafeInput": ((Phase.PARENTS,), None),
    "hear GParam": ((Phase.PARENTS,), None),
    "resolve": ((Phase.PARENTS,), Phase.RESOLVED),
    "fail_safe": (_ANY, Phase.RESOLVED),       # a tick that could not be shielded ends here
}


_HEAR = {State: "hear State", SafeInput: "hear SafeInput", GParam: "hear GParam"}


class ProtocolError(RuntimeError):
    """An event the core cannot take in its current phase (a driver bug)."""

    def __init__(self, vid: int, event: str, phase: Phase):
        super().__init__(f"vehicle {vid}: can't handle event {event!r} in phase {phase.value!r}; "
                         f"it takes it in {' or '.join(p.value for p in TRANSITIONS[event][0])}")
        self.event, self.phase = event, phase


def predict_worst_front(o: Observed, ticks: int) -> Observed:
    """o after `ticks` ticks of braking at the maximum (the worst case for a follower)."""
    x, v = o.x, o.speed
    g = math.cos(o.course)
    for _ in range(ticks):
        x += v * g * DT_S
        v = shield.worst_case_next_speed(v)
    return replace(o, x=x, speed=v, age_ticks=0)


def predict_worst_rear(o: Observed, ticks: int) -> Observed:
    """o after `ticks` ticks of accelerating at the maximum (the worst case for a leader)."""
    x, v = o.x, o.speed
    for _ in range(ticks):
        x += v * DT_S
        v += A_MAX_MPS2 * DT_S
    return replace(o, x=x, speed=v, age_ticks=0)


class VehicleCore:
    """One CAV. `shield` is "none", "hss" or "mass"; `profile` "provable" or "paper"."""

    def __init__(self, vid: int, shield_mode: str = "mass", qp: shield.ClarabelQP | None = None,
                 compute_s: float = 0.0005, inbox: chan.Inbox | None = None,
                 profile: str = "provable"):
        """`inbox`: this vehicle's receiver side of the channel (default: a perfect channel)."""
        if shield_mode not in SHIELDS:
            raise ValueError(f"unknown shield {shield_mode!r}; choose one of {', '.join(SHIELDS)}")
        self.formulation = formulation.make(profile)
        self.id = vid
        self.shield = shield_mode
        self.qp = qp
        self.compute_s = compute_s      # modelled solve time before SafeInput is sent [s]
        self.tick = 0
        self.seq = 0
        self.hl_action = -1
        self.own: Observed | None = None
        self.targets: control.Targets | None = None
        self.known: dict[int, Observed] = {}
        self.sensed: dict[int, Observed] = {}
        self.last_state: dict[int, State] = {}   # newest State per sender, kept across ticks
        self.intent: dict[int, int] = {}
        self.arrival: dict[int, float] = {}      # virtual arrival time of a parent's messages
        self.inputs: dict[int, SafeInput] = {}
        self.gparams: dict[int, GParam] = {}
        self.plan: Plan | None = None
        self.last_miss: dict[int, int] = {}      # parent -> last tick its messages were missing
        self.held_speed: float | None = None    # a scripted driver's target speed [m/s]
        self.yielding = False                   # MASS: a yield row bound at the last tick
        self.speed_cap: float | None = None     # the yield commitment announced this tick
        self.requested_lane: int | None = None  # the policy's lane-change request, if any
        self.diagnostics = Diagnostics()
        self.distrust: dict[int, int] = {}      # sender -> last tick it failed a plausibility check
        self.reports: list[MisbehaviourReport] = []   # found and not yet taken (`take_reports`)
        self.last_call: tuple | None = None    # (ego, nominal accel, fronts, SafeResult)
        self.phase = Phase.IDLE
        self.inbox = inbox if inbox is not None else chan.Inbox(
            chan.Channel(chan.FaultSpec(), 0), vid, DT_S)

    def _check(self, event: str) -> Phase | None:
        """The phase `event` leads to (None: the phase stays); ProtocolError if not taken now."""
        allowed, nxt = TRANSITIONS[event]
        if self.phase not in allowed:
            raise ProtocolError(self.id, event, self.phase)
        return nxt

    def _enter(self, event: str) -> None:
        """The one place that moves the phase (`TRANSITIONS`); leaving the hearing of States
        for the tick's decision takes the States due (`_take_due_states`)."""
        nxt = self._check(event)
        if nxt is None:
            return
        if self.phase is Phase.HEARING and nxt in (Phase.DECIDING, Phase.PARENTS):
            self._take_due_states()
        self.phase = nxt

    @property
    def decision_due(self) -> bool:
        """Whether this tick is a decision tick (the policy picks a meta-action)."""
        return self.tick % TICKS_PER_DECISION == 0

    # -- events ------------------------------------------------------------------------------
    def sense(self, tick: int, own: Observed, seen: list[Observed]) -> State:
        """Start of a tick: own exact state and the sensed neighbours. Returns own State."""
        self._check("sense")           # (the phase moves once the sensing is valid)
        n_lanes, isfinite = roadmap.N_LANES, math.isfinite
        for o in (own, *seen):
            if not 0 <= o.lane < n_lanes and o.id != OBSTACLE_ID:
                raise shield.ShieldInputError(f"vehicle {o.id} on unknown lane {o.lane}")
            if not isfinite(o.x + o.y + o.speed):      # inf or NaN in any term propagates
                raise shield.ShieldInputError(f"non-finite state of vehicle {o.id}")
        self._enter("sense")
        last_tick, self.tick = self.tick, tick
        self.own = own
        self.inbox.at(tick, own.x, own.y)
        if self.targets is None:
            self.targets = control.initial_targets(own.lane, own.speed)
        self.sensed = {o.id: o for o in seen}
        self.known = self.sensed
        if tick == last_tick + 1:
            self._check_last_announcements(last_tick)
        self.inputs.clear()
        self.gparams.clear()
        self.arrival.clear()
        self.plan = None
        # a CAV whose yield row bound at the last tick commits not to accelerate in this one (its
        # next speed <= its speed now: always feasible), so a merger's permission may take it
        # at its word instead of at +6 m/s^2 (`_lane_change_allowed`)
        self.speed_cap = own.speed if self.yielding and self.formulation.commits_yield else None
        return State(sender=self.id, tick=tick, seq=self._next_seq(), send_time=tick * DT_S,
                     x=own.x, y=own.y, heading=own.heading, speed=own.speed, course=own.course,
                     lane=own.lane, hl_action=self.hl_action, target_lane=self._announced_lane(),
                     speed_cap=self.speed_cap)

    def parent_candidates(self, cavs) -> frozenset[int]:
        """After `sense`, before this tick's States: every CAV of `cavs` whose SafeInput and
        GParam of this tick `prepare` may name (the driver listens for their bundles before it
        sends its State, so that no parent's inputs pass it by; DESIGN §7). Parents are links
        (`formulation.links`: leader, adjacent leader) over the vehicles known at `prepare`,
        and always ahead of the ego: the sensed ones are exact already; one known by V2V alone
        may take any link once its State is in, unless it is surely behind (even accelerating
        at the maximum since its last State it cannot have reached the ego's x). Hence: the
        links over the sensed vehicles, and every CAV not sensed and not surely behind.
        Nearest-in-a-slot choices only move to an added vehicle, never to another sensed one,
        so this covers every outcome of `prepare` (tests/test_vehicle.py)."""
        self._check("parent_candidates")
        if self.shield != "mass":
            return frozenset()
        sensed, own, last = self.sensed, self.own, self.last_state
        out = {j for j in self.formulation.links(self, own, sensed.values()) if j in cavs}
        for j in cavs:
            if j in sensed or j == self.id:
                continue
            st = last.get(j)
            if st is not None and st.tick <= self.tick:
                age_s = (self.tick - st.tick) * DT_S
                if st.x + (st.speed + A_MAX_MPS2 * age_s) * age_s + BEHIND_MARGIN_M < own.x:
                    continue              # surely behind: not a parent at this tick
            out.add(j)
        return frozenset(out)

    def state_needs(self, cavs) -> frozenset[int]:
        """After `sense`, before this tick's States: the CAVs of `cavs` whose States this tick's
        decision may read. A driver hears (and, signed, verifies) only these; the States it did
        not hand over it keeps (the last `DEFERRED_STATES` per sender) and hands them over
        (`hear_deferred`) at the first tick the sender is needed: the channel then decides on
        them as it would have on their own ticks, so the newest usable State of every needed
        sender is the same as if every State had been heard (DESIGN §7). A
        sensed vehicle's State adds only its intent, its yield commitment and (paper) its
        meta-action to what the sensors give exactly; so: every CAV not sensed (all it is
        known by), and, shielded, the formulation's own (`formulation.state_needs`). (One more
        State a tick is checked for misbehaviour detection alone: `audited`.)"""
        self._check("state_needs")
        sensed = self.sensed
        out = {j for j in cavs if j not in sensed and j != self.id}
        if self.shield != "none":
            out.update(j for j in self.formulation.state_needs(self, sensed.values()) if j in cavs)
        return frozenset(out)

    def audited(self, cavs) -> int | None:
        """After `sense`: one sensed CAV of `cavs` in turn whose State of this tick the driver
        also hands over (no catch-up: nothing reads it), only to be checked against the
        sensing: a lie is then seen within a few ticks even where it could mislead no one
        (each receiver starts its turn at its own id, so some receiver checks every CAV each
        tick). None: no sensed CAV."""
        self._check("audited")
        turn = sorted(j for j in self.sensed if j in cavs and j != self.id)
        return turn[(self.tick + self.id) % len(turn)] if turn else None

    def fail_safe(self, reason: str) -> tuple[float, float]:
        """The tick's input could not be shielded (a `ShieldInputError` from any event): the
        strongest braking, keeping the current lane (straight ahead if even that is unknown);
        accepted in every phase, it ends the tick (`Diagnostics.fallback` = reason)."""
        own = self.own if self.phase is not Phase.IDLE else None
        steer = 0.0
        if own is not None and 0 <= own.lane < roadmap.N_LANES:
            steer = control.steering_control(own.lane, own.x, own.y, own.heading, own.speed,
                                             self.formulation.paper_steering)
        self._enter("fail_safe")
        self.plan = None
        self.diagnostics = Diagnostics(fallback=reason)
        return A_MIN_MPS2, steer

    def hear(self, msg) -> None:
        """A validated V2V message of this tick physically received (lockstep and in-process:
        the channel decides in virtual time whether and when it is usable). States are heard
        before the tick's decision, parents' SafeInput/GParam after `prepare`."""
        self._enter(_HEAR[type(msg)])
        if isinstance(msg, State):
            self.inbox.receive_state(msg)
        else:
            arrival = self.inbox.admit(msg, self.tick)
            if arrival is not None:
                self.on_message(msg, arrival)

    def hear_deferred(self, newest_first) -> None:
        """The States of a sender this core needs now and did not need before
        (`state_needs`), not heard yet, newest first (an iterable: a driver may verify each as
        it is taken): heard down to the newest one usable by this tick; an older one could not
        change what the core knows of the sender (the newest usable State wins)."""
        for st in newest_first:
            self.hear(st)
            if self.inbox.usable_by(st, self.tick):
                return

    def states_in(self) -> None:
        """Every State of this tick that will physically come is heard: the ones the channel
        lets through by the tick's deadline are used (a late one at a later tick, aged)."""
        self._enter("states_in")

    def _take_due_states(self) -> None:
        for arrival, st in self.inbox.states_due(self.tick):
            self.on_message(st, arrival)

    def on_message(self, msg, arrival: float | None = None) -> None:
        """A validated V2V message from another CAV that the channel has admitted, usable now
        (`arrival`: virtual time; real-time mode and tests hand messages over here)."""
        if msg.sender == self.id:
            return
        if isinstance(msg, State):
            old = self.last_state.get(msg.sender)
            finding = self._check_state(msg, old)
            if finding is not None:
                self._suspect(msg.sender, finding)
                if finding.reason != "speed-cap":   # an impossible pose or speed: not believed
                    return
                msg = replace(msg, speed_cap=None)  # the rest may be true (V2V-only: all it has)
            if old is None or msg.tick >= old.tick:
                self.last_state[msg.sender] = msg
                self.intent[msg.sender] = msg.target_lane
        elif msg.tick == self.tick:
            if isinstance(msg, SafeInput):
                self.inputs[msg.sender] = msg
            elif isinstance(msg, GParam):
                self.gparams[msg.sender] = msg
            t = msg.send_time if arrival is None else arrival
            self.arrival[msg.sender] = max(self.arrival.get(msg.sender, 0.0), t)

    def observation(self) -> np.ndarray:
        """The policy's (30,) input from this core's knowledge (sensed this tick, plus heard by
        V2V and aged worst case): call after this tick's States are in, before `decide`."""
        self._enter("observation")
        return observe(self.own, self._aged(self._knowledge().values()))

    def _aged(self, known) -> list[Observed]:
        """Known vehicles, each one from an old message predicted worst case over its age."""
        own, aged = self.own, []
        for o in known:
            if o.age_ticks:
                o = (predict_worst_front if o.x > own.x else predict_worst_rear)(o, o.age_ticks)
            aged.append(o)
        return aged

    def _knowledge(self) -> dict[int, Observed]:
        """Sensed vehicles, plus vehicles known only from (possibly old) State messages."""
        known = dict(self.sensed)
        for vid, st in self.last_state.items():
            if vid not in known and st.tick <= self.tick:
                known[vid] = Observed(vid, st.x, st.y, st.heading, st.speed, st.course, st.lane,
                                      age_ticks=self.tick - st.tick)
        return known

    def _fresh_intent(self, vid: int) -> int | None:
        """A neighbour's announced lane, if its State is at most one decision old (an older
        intent is unknown: a lost State must not keep its followers yielding to a request that
        may have ended)."""
        st = self.last_state.get(vid)
        if st is None or self.tick - st.tick > INTENT_MAX_AGE_TICKS or not self.trusted(vid):
            return None
        return self.intent.get(vid)

    def decide(self, action: int) -> None:
        """A meta-action from the policy (decision ticks only)."""
        self._enter("decide")
        own = self.own
        self.hl_action = int(action)
        self.targets = control.apply_meta_action(self.targets, int(action), own.x, own.y,
                                                 own.speed)
        lane_request = action in (control.LANE_LEFT, control.LANE_RIGHT)
        self.requested_lane = self.targets.lane if lane_request else None

    def _announced_lane(self) -> int:
        """The lane announced in State: the lane the policy requests while it asks for a lane
        change (kept through an abort of the permission, so that MASS neighbours can yield to the
        request), else the target lane."""
        own, req = self.own, self.requested_lane
        if req is not None and req in roadmap.DOWNSTREAM[own.lane]:
            self.requested_lane = req = None           # arrived
        return self.targets.lane if req is None else req

    def hold_target_speed(self, speed_mps: float | None) -> None:
        """A scripted driver's target speed, kept over the policy's until released with None
        (falsification and tests: 0 m/s brakes at up to 12.5 m/s^2; the shield still applies)."""
        self.held_speed = None if speed_mps is None else float(speed_mps)

    # -- computation -------------------------------------------------------------------------
    def prepare(self) -> tuple[int, ...]:
        """Nominal command, lane-change permission, fronts and parents. Returns the parents."""
        self._enter("prepare")
        own, t = self.own, self.targets
        if self.held_speed is not None:
            t = control.Targets(t.lane, self.held_speed)
        self.known = self._knowledge()
        t = control.Targets(control.follow_road(t.lane, own.x), t.speed)
        a, steer = control.nominal_command(t, own.x, own.y, own.heading, own.speed,
                                           self.formulation.paper_steering)
        return self.formulation.prepare(self, own, t, a, steer)

    def resolve(self) -> tuple[tuple[float, float], SafeInput, GParam]:
        """Safe command for the world, plus own SafeInput and GParam of this tick."""
        self._enter("resolve")
        p = self.plan
        accel, steering, next_speed, g, coop = self.formulation.resolve(self)
        t = self.tick * DT_S
        if self.shield != "none":
            used = [self.arrival[j] for j in coop
                    if j in self.arrival and j in self.inputs and j in self.gparams]
            t = max([t] + used) + self.compute_s
            for j in p.parents:
                if j not in self.inputs or j not in self.gparams:
                    self.last_miss[j] = self.tick
        x, y = self.own.x, self.own.y
        si = SafeInput(sender=self.id, tick=self.tick, seq=self._next_seq(), send_time=t, x=x,
                       y=y, accel=accel, next_speed=next_speed, steering=steering)
        gp = GParam(sender=self.id, tick=self.tick, seq=self._next_seq(), send_time=t, x=x, y=y,
                    g=g)
        return (accel, steering), si, gp

    # -- helpers -----------------------------------------------------------------------------
    def _reliable_parents(self, parents: tuple[int, ...]) -> tuple[int, ...]:
        """The parents whose SafeInput/GParam MASS may use: those none of whose messages were
        missing (lost or late) in the last `LINK_QUIET_TICKS` ticks. A follower that closed up
        on a cooperative parent must brake hard whenever that parent's input goes missing; on a
        flaky link it keeps HSS's worst-case gap instead (MASS degrades to HSS) until the link
        has been quiet for a second. At drop=0.05..0.5 this turns MASS from slower than HSS to
        faster (README, "Cooperation")."""
        last, quiet, now = self.last_miss, LINK_QUIET_TICKS, self.tick
        return tuple(j for j in parents if (j not in last or now - last[j] > quiet)
                     and self._vetted(j))

    # -- misbehaviour detection (`plausibility`) -----------------------------------------------
    def trusted(self, sender: int) -> bool:
        """Whether `sender` may cooperate: no plausibility check failed for it in the last
        `plausibility.QUIET_TICKS` ticks."""
        last = self.distrust.get(sender)
        return last is None or self.tick - last > plausibility.QUIET_TICKS

    def take_reports(self) -> list[MisbehaviourReport]:
        """The misbehaviour found since the last call (the driver publishes and counts them)."""
        out, self.reports = self.reports, []
        return out

    def _suspect(self, sender: int, finding: plausibility.Finding) -> None:
        """A sender failed a check: cooperation with it is revoked for a quiet period (its rows
        fall back to the worst case, as HSS), and a report is made when the revocation starts."""
        if self.trusted(sender):
            evidence = min(finding.evidence, 1e6) if math.isfinite(finding.evidence) else 1e6
            self.reports.append(MisbehaviourReport(reporter=self.id, suspect=sender,
                                                   tick=self.tick, reason=finding.reason,
                                                   evidence=evidence))
        self.distrust[sender] = self.tick
        self.inputs.pop(sender, None)
        self.gparams.pop(sender, None)

    def _check_state(self, st: State, old: State | None) -> plausibility.Finding | None:
        """A received State against the sender's sensing (this tick's) or, unsensed, against
        its previous State; and its yield commitment. (A State equal to the sensing is the
        world's own: its kinematics need no check.)"""
        sensed = self.sensed.get(st.sender) if st.tick == self.tick else None
        if sensed is not None:
            f = plausibility.state_vs_sensed(st, sensed)
        else:
            f = None if old is None else plausibility.state_kinematics(st, old)
        if f is None and st.speed_cap is not None:
            f = plausibility.speed_cap(st)
        return f

    def _check_last_announcements(self, last_tick: int) -> None:
        """At the start of a tick: what each sensed neighbour announced for the last one (its
        next speed, its yield commitment) against the speed it is sensed at now."""
        sensed = self.sensed
        for j, si in list(self.inputs.items()):
            o = sensed.get(j)
            if o is not None and si.tick == last_tick:
                f = plausibility.announced_vs_sensed(si.next_speed, o.speed)
                if f is not None:
                    self._suspect(j, f)
        for j, st in self.last_state.items():
            o = sensed.get(j)
            if o is not None and st.tick == last_tick and st.speed_cap is not None:
                f = plausibility.cap_kept(st.speed_cap, o.speed)
                if f is not None:
                    self._suspect(j, f)

    def _vetted(self, j: int) -> bool:
        """Whether parent j is trusted and its SafeInput and GParam of this tick (if in) are
        plausible for its current state; an implausible one is reported and revokes it."""
        if not self.trusted(j):
            return False
        si, gp = self.inputs.get(j), self.gparams.get(j)
        o = self.known.get(j)
        if si is None or gp is None or o is None or o.age_ticks:
            return True        # nothing to use, or nothing exact to check it against
        f = plausibility.safe_input(si, o.speed)
        if f is None and self.formulation.exact_g:   # (the paper's g is taken after the step)
            f = plausibility.gparam(gp, o.heading, si.steering)
        if f is not None:
            self._suspect(j, f)
            return False
        return True

    def _next_seq(self) -> int:
        self.seq += 1
        return self.seq

    @staticmethod
    def _node(o: Observed, target_lane: int | None) -> topology.Node:
        return topology.Node(o.id, o.x, o.lane, target_lane)

    def _adjacent_rear(self, me: topology.Node, rear_lanes, vehicles) -> Observed | None:
        """The nearest of `vehicles` behind `me` on `rear_lanes`: a lane change's adjacent rear
        (the permission's, and whose yield commitment `state_needs` must hear)."""
        rear = None
        for o in vehicles:
            if o.id >= 0 and o.lane in rear_lanes and topology.ahead(me, self._node(o, None)):
                if rear is None or o.x > rear.x:
                    rear = o
        return rear

    def _lane_change_allowed(self, own: Observed, target: int,
                             steer: float) -> tuple[bool, str, int | None]:
        """(allowed, reason, adjacent front id): the permission with the adjacent front worst
        case (braking at the maximum, whatever it announced) and the adjacent rear accelerating
        at the maximum, or bounded by its plausible yield commitment of this tick."""
        front_lanes = roadmap.DOWNSTREAM[target]
        rear_lanes = roadmap.UPSTREAM[target] - {own.lane}
        me = self._node(own, target)
        adj_front = None
        for o in self.known.values():
            if o.id >= 0 and o.lane in front_lanes and topology.ahead(self._node(o, None), me):
                if adj_front is None or o.x < adj_front.x:
                    adj_front = o
        adj_rear = self._adjacent_rear(me, rear_lanes, self.known.values())
        ego = shield.Ego(own.x, own.y, own.heading, own.speed, course_cos(own.heading, steer),
                         own.length, own.width)
        f = None if adj_front is None else self._front(adj_front, "adjacent", False,
                                                       shield.STANDSTILL_GAP_M, ())
        r = None
        if adj_rear is not None:
            rr = predict_worst_rear(adj_rear, adj_rear.age_ticks) if adj_rear.age_ticks else adj_rear
            nxt = rr.speed + A_MAX_MPS2 * DT_S
            st = self.last_state.get(rr.id)
            if (st is not None and st.tick == self.tick and st.speed_cap is not None
                    and self.trusted(rr.id)):
                nxt = min(nxt, st.speed_cap)        # its yield commitment of this tick
            r = shield.Front(rr.id, rr.x, rr.y, rr.heading, rr.speed, math.cos(rr.course),
                             nxt, shield.STANDSTILL_GAP_M, rr.length, rr.width)
        ok, reason = shield.lane_change_allowed(ego, f, r)
        return ok, reason, None if adj_front is None else adj_front.id

    def _fronts(self, own: Observed, t: control.Targets, me: topology.Node,
                links: topology.Parents, nodes: dict[int, topology.Node]) -> list:
        """The vehicles the ego must stay behind, each with its role (`nodes`: the topology's
        view of every known vehicle)."""
        out: dict[int, tuple] = {}
        hy_e = half_extent_y(own.heading, own.length, own.width)
        changing = topology.is_changing_lane(me)
        for o in self.known.values():
            n = nodes.get(o.id)           # None for the obstacle
            if n is None or not topology.ahead(n, me):
                continue
            # a neighbour known only from an old message may have moved sideways since: widen
            # its lateral window by the most a CAV can drift (lateral speed <= v sin(pi/4))
            reach = AGED_LATERAL_SHARE * o.speed * o.age_ticks * DT_S
            if o.id == links.leader:
                out[o.id] = (o, "leader", False, shield.STANDSTILL_GAP_M)
            elif abs(o.y - own.y) < hy_e + half_extent_y(o.heading, o.length, o.width) \
                    + LATERAL_MARGIN_M + reach:
                out[o.id] = (o, "overlap", False, shield.STANDSTILL_GAP_M)
            elif changing and o.id == links.adjacent_leader:
                out[o.id] = (o, "target-front", False, shield.STANDSTILL_GAP_M)
            elif (self.shield == "mass" and o.lane in roadmap.ADJACENT[own.lane]
                  and topology.merging_into(n, own.lane)):
                out[o.id] = (o, "yield", True,
                             shield.STANDSTILL_GAP_M + shield.yield_buffer(own.speed, o.speed))
        ob = self.known.get(OBSTACLE_ID)
        if ob is not None and ob.x > own.x and (
                roadmap.local(own.lane) in (4, 5)
                or abs(ob.y - own.y) < hy_e + ob.width / 2 + LATERAL_MARGIN_M):
            out[OBSTACLE_ID] = (ob, "obstacle", False, shield.OBSTACLE_PASS_GAP_M)
            if roadmap.is_ramp(t.lane):     # staying on the ramp: stop short of it
                out[OBSTACLE_STOP_KEY] = (ob, "obstacle-stop", True, shield.OBSTACLE_STOP_GAP_M)
        if links.leader is None:   # unknown vehicles beyond the perception edge: stopped
            edge = Observed(VIRTUAL_ID, own.x + PERCEPTION_M + 1.0, own.y, 0.0, 0.0, 0.0, own.lane)
            out[VIRTUAL_ID] = (edge, "virtual", False, shield.STANDSTILL_GAP_M)
        return list(out.values())

    def _front(self, o: Observed, role: str, optional: bool, gap: float,
               parents: tuple[int, ...]) -> shield.Front:
        if o.age_ticks:
            o = predict_worst_front(o, o.age_ticks)
        si, gp = self.inputs.get(o.id), self.gparams.get(o.id)
        if o.id in parents and si is not None and gp is not None:
            return shield.Front(o.id, o.x, o.y, o.heading, o.speed, gp.g, si.next_speed, gap,
                                o.length, o.width, True, optional, role, role != "yield",
                                math.cos(o.course))
        nxt = 0.0 if o.id in (OBSTACLE_ID, VIRTUAL_ID) else shield.worst_case_next_speed(o.speed)
        return shield.Front(o.id, o.x, o.y, o.heading, o.speed, math.cos(o.course), nxt, gap,
                            o.length, o.width, False, optional, role, role != "yield")
