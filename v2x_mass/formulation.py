"""The shields' two formulations, as strategies of the vehicle core (one interface, no profile
switches in the core):

* `Provable` (default): the fronts and parents of Algorithm 1, the lane-change permission at
  `prepare` (the adjacent front worst case), the shield QP with the braking barrier
  (`shield.safe_input`); yield commitments; g = cos(psi + beta) of this tick's steering. It
  carries the promise.
* `Paper`: the paper-time HSS/MASS (`paper_shield`; no promise): its parents are the leader and
  the adjacent leader of the paper's slots, its permission is checked at the safe input in
  `resolve` (abort at any time), and its g-parameter is the paper's g(x_o) after the step.

A formulation reads the core's knowledge (its sensing, States, parents' inputs) through the
core, and keeps its own state across ticks (the paper's `collaborate_adj`, g(x) of the last
tick). Both take `shield="none"` as unshielded: the nominal input, announced as it is.
"""

from __future__ import annotations

import math

from . import control, paper_shield, roadmap, shield, topology
from .config import Profile
from .dynamics import DT_S, LENGTH_M, course_cos, slip_angle
from .messages import Observed
from .plan import OBSTACLE_ID, VIRTUAL_ID, Diagnostics, Plan


class Provable:
    """Ours: the braking barrier and the promise (`shield`)."""

    name = "provable"
    commits_yield = True       # a CAV whose yield row bound announces a speed cap
    exact_g = True             # a parent's g must equal cos(heading + slip) of its steering
    paper_steering = False     # `control.steering_control`'s highway-env 1.12 form

    @staticmethod
    def links(core, own: Observed, known) -> tuple[int, ...]:
        """The vehicles among `known` that can be parents, whatever the intents: the leader
        and the adjacent leader of Algorithm 1 (`prepare` takes its parents among these)."""
        me = core._node(own, None)
        links = topology.parents_of(me, [core._node(o, None) for o in known if o.id >= 0])
        return tuple(i for i in (links.leader, links.adjacent_leader) if i is not None)

    def prepare(self, core, own: Observed, t: control.Targets, a: float,
                steer: float) -> tuple[int, ...]:
        """Lane-change permission, fronts and parents (`core.plan`). Returns the parents."""
        me = core._node(own, t.lane)
        lane_change = None
        nodes = {} if core.shield == "none" else {   # the topology's view (unshielded: unused)
            o.id: core._node(o, core._fresh_intent(o.id)) for o in core.known.values()
            if o.id >= 0}
        if core.shield != "none" and topology.is_changing_lane(me):
            # the permission takes the adjacent front at its worst case, never at what it
            # announced (a false announcement could otherwise let a merger cut in too close)
            ok, lane_change, _ = core._lane_change_allowed(own, t.lane, steer)
            if not ok:     # abort: keep the current lane until the policy asks again
                t = control.Targets(control.follow_road(own.lane, own.x), t.speed)
                steer = control.steering_control(t.lane, own.x, own.y, own.heading, own.speed)
                me = core._node(own, t.lane)
        core.targets = t
        g = course_cos(own.heading, steer)
        if core.shield == "none":
            core.plan = Plan(a, steer, g, [], (), lane_change)
            return ()
        links = topology.parents_of(me, list(nodes.values()))
        parents = links.parents if core.shield == "mass" else ()
        fronts = core._fronts(own, t, me, links, nodes)
        core.plan = Plan(a, steer, g, fronts, parents, lane_change)
        return parents

    def resolve(self, core) -> tuple[float, float, float, float, tuple[int, ...]]:
        """(acceleration, steering, next speed, g, the parents used cooperatively)."""
        own, p = core.own, core.plan
        if core.shield == "none":
            core.diagnostics = Diagnostics(lane_change=p.lane_change)
            return p.accel, p.steering, max(0.0, own.speed + p.accel * DT_S), p.g, p.parents
        coop = core._reliable_parents(p.parents)
        ego = shield.Ego(own.x, own.y, own.heading, own.speed, p.g, own.length, own.width)
        fronts = [core._front(o, role, optional, gap, coop)
                  for o, role, optional, gap in p.fronts]
        r = shield.safe_input(ego, p.accel, fronts, core.qp, core.speed_cap)
        core.last_call = (ego, p.accel, fronts, r)
        yield_ids = {f.id for f in fronts if f.role == "yield"}
        core.yielding = any(i in yield_ids for i, _ in r.active)    # a binding yield row
        core.diagnostics = Diagnostics(r.slack, r.feasible, r.active, r.cooperative,
                                       r.fallback, p.lane_change,
                                       tuple(f.id for f in fronts if f.role == "yield"))
        return r.accel, p.steering, r.next_speed, p.g, coop

    @staticmethod
    def state_needs(core, sensed) -> set[int]:
        """The sensed vehicles whose States `prepare` may read (MASS: intents of those ahead on
        an adjacent lane, for the yield rows and the adjacent leader; the yield commitment of
        the adjacent rear of every lane the ego may target this tick, for the permission).
        HSS reads none: it has no yield rows, and nobody announces a commitment."""
        if core.shield != "mass":
            return set()
        own, t = core.own, core.targets
        me = core._node(own, None)
        adjacent = roadmap.ADJACENT[own.lane]
        out = {o.id for o in sensed if o.id >= 0 and o.lane in adjacent
               and topology.ahead(core._node(o, None), me)}
        lanes = {t.lane}
        if core.decision_due:
            lanes.update(c for d in (-1, 1) if (c := roadmap.side_lane(t.lane, d)) is not None)
        lanes |= {control.follow_road(lane, own.x) for lane in lanes}
        for target in lanes:
            if target in roadmap.DOWNSTREAM[own.lane]:
                continue            # no lane change: no permission
            rear = core._adjacent_rear(me, roadmap.UPSTREAM[target] - {own.lane}, sensed)
            if rear is not None:
                out.add(rear.id)
        return out


class Paper:
    """The paper-time formulation, whole (`paper_shield`): for reproducing the paper's Table."""

    name = "paper"
    commits_yield = False
    exact_g = False            # its g is taken after the step: not checked against the heading

    def __init__(self, switches: paper_shield.Switches):
        self.switches = switches
        self.collaborate_adj = False     # MASS: h_lona invariant at the last tick
        self.g_last = 1.0                # own g(x) after the last tick
        self.slots: tuple | None = None  # (Slots, constrain_adj) of this tick; None: unshielded

    @property
    def paper_steering(self) -> bool:
        """`control.steering_control`'s paper-time form (the `steering=paper-time` switch)."""
        return self.switches.paper_steering

    def links(self, core, own: Observed, known) -> tuple[int, ...]:
        """The vehicles among `known` that can be parents: the leader and adjacent leader
        slots of the paper's selection (`prepare` takes its parents among these)."""
        slots = paper_shield.select(own, known, self.switches.stepped_ahead)
        return tuple(o.id for o in (slots.leader, slots.adjacent) if o is not None and o.id >= 0)

    def state_needs(self, core, sensed) -> set[int]:
        """The sensed vehicles whose States `prepare` may read: the two slots (MASS reads the
        adjacent leader's meta-action and intent)."""
        return set(self.links(core, core.own, sensed)) if core.shield == "mass" else set()

    def prepare(self, core, own: Observed, t: control.Targets, a: float,
                steer: float) -> tuple[int, ...]:
        """The paper-time slots, `constrain_adj` and parents (leader and adjacent leader, when
        ahead in the topological order: MASS reads their applied safe inputs)."""
        self.slots = None
        core.targets = t
        g = course_cos(own.heading, steer)
        if core.shield == "none" or core.tick < self.switches.unshielded_ticks:
            core.plan = Plan(a, steer, g, [], (), None)
            return ()
        slots = paper_shield.select(own, core._aged(core.known.values()),
                                    self.switches.stepped_ahead)
        mass = core.shield == "mass"
        oa = slots.adjacent
        oa_hl = None
        if oa is not None and oa.id >= 0 and core._fresh_intent(oa.id) is not None:
            oa_hl = core.last_state[oa.id].hl_action
        constrain = mass and paper_shield.constrain_adjacent(self.collaborate_adj, own,
                                                             core.hl_action, oa, oa_hl)
        me = core._node(own, None)
        parents = tuple(o.id for o in (slots.leader, oa) if mass and o is not None and o.id >= 0
                        and topology.ahead(core._node(o, None), me))
        core.plan = Plan(a, steer, g, [], parents, None)
        self.slots = (slots, constrain)
        return parents

    def resolve(self, core) -> tuple[float, float, float, float, tuple[int, ...]]:
        """(acceleration, steering, next speed, g, parents): the paper-time QP and permission
        (may abort the lane change: target back to the current lane), or unshielded; g is the
        paper's g(x_o), cos(psi + beta) after this tick's step (heading advanced)."""
        own, p = core.own, core.plan
        if self.slots is None:         # unshielded (shield none, or the paper's first ticks)
            accel, steering = p.accel, p.steering
            core.diagnostics = Diagnostics(lane_change=p.lane_change)
        else:
            accel, steering = self._solve(core)
        beta = slip_angle(steering)
        heading = own.heading + own.speed * math.sin(beta) / (LENGTH_M / 2.0) * DT_S
        g = self.g_last = math.cos(heading + beta)
        return accel, steering, max(0.0, own.speed + accel * DT_S), g, p.parents

    def _solve(self, core) -> tuple[float, float]:
        own, p = core.own, core.plan
        slots, constrain = self.slots
        mass = core.shield == "mass"

        def other(o: Observed | None, rear: bool) -> paper_shield.Other:
            if o is None:
                off = paper_shield.VIRTUAL_OFFSET_M
                return paper_shield.virtual(own.x - off if rear else own.x + off)
            if o.id == OBSTACLE_ID:
                return paper_shield.Other(o.x, 0.0, 0.0, 0.0)
            vx = o.speed * math.cos(o.heading)
            si, gp = core.inputs.get(o.id), core.gparams.get(o.id)
            if (mass and not rear and o.id in p.parents and si is not None and gp is not None
                    and core._vetted(o.id)):
                return paper_shield.Other(o.x, vx, si.accel, gp.g)
            return paper_shield.Other(o.x, vx)     # unknown input: braking, g = 1 (HDV rule)

        scene = paper_shield.Scene(core.shield, own.x, own.speed, own.speed * math.cos(own.heading),
                                   self.g_last, p.accel, other(slots.leader, False),
                                   other(slots.adjacent, False), other(slots.adjacent_rear, True),
                                   constrain, self.switches.standstill_trap)
        r = paper_shield.solve(scene)
        steer, t = p.steering, core.targets
        changing = topology.is_changing_lane(core._node(own, t.lane))
        if not r.lane_change_ok and changing:     # abort (the reference resets any target)
            t = core.targets = control.Targets(control.follow_road(own.lane, own.x), t.speed)
            steer = control.steering_control(t.lane, own.x, own.y, own.heading, own.speed,
                                             self.paper_steering)
        self.collaborate_adj = r.collaborate_adj
        ids = {"lon": slots.leader, "lona": slots.adjacent}
        active = [(VIRTUAL_ID if ids.get(k) is None else ids[k].id, k) for k in r.active
                  if k != "bound"]
        coop = {o.id: o.id in p.parents and o.id in core.inputs and o.id in core.gparams
                for o in (slots.leader, slots.adjacent) if o is not None and o.id >= 0}
        core.diagnostics = Diagnostics(r.slack, r.slack <= 1e-9, active, coop,
                                       "infeasible:cbf" if r.slack > 1e-9 else None,
                                       r.reason if changing else None,
                                       (slots.adjacent.id,) if constrain else ())
        return r.accel, steer


def make(profile) -> Provable | Paper:
    """The formulation of a profile (`config.Profile`; its text is parsed there)."""
    profile = Profile(profile)
    return Provable() if profile.name == "provable" else Paper(profile.switches)
