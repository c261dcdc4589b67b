"""Batched episodes: B episodes advance together as (B, n) arrays.

What the in-process runner (`simulator.runner.Episode`) does per vehicle, tick by tick, is done
here per tick for every vehicle of every episode at once, with the same floating-point
operations in the same order, so that each episode's digest and metrics equal the scalar
runner's bit for bit (`tests/test_batch.py` checks it):

1. sensing and States: on a perfect channel with unlimited radios every CAV knows every other
   exactly at the tick (sensed or from its State of this tick: the same numbers), so a core's
   knowledge is the world's state; each CAV's announced lane (`VehicleCore._announced_lane`)
   and yield commitment (`speed_cap`) are kept per vehicle;
2. decision ticks: observations (`observe_metrics.observations`), one action per CAV from its
   own copy of the policy, the meta-action applied to the set-points;
3. `prepare`: follow the road, the nominal command, the lane-change permission with the
   adjacent front worst case (abort: back to the current lane), the parents of Algorithm 1 and
   the fronts with their roles (leader, overlap, target-front, yield, obstacle, obstacle-stop,
   the virtual edge); every barrier row of every ego as (B, n, K) arrays;
4. `resolve`: the closed-form shield. HSS and shield none need no order; under MASS a
   parent's announced next speed enters its children's CBF rows (the braking barrier never
   takes announcements), resolved level by level of the parent graph (every episode at once);
5. the world: actuation limits, the bicycle step, lanes, collisions (the scalar rectangle test
   on the few close pairs, in the scalar order), the per-tick digest; then the metrics and the
   ground-truth invariants. An episode that ended leaves the batch.

Under the paper profile steps 3 and 4 are the paper-time shields instead (`paper`: slots, QP,
permission at the safe input, g after the step; MASS level by level too).

Episodes of different sizes share a batch: absent vehicles fill the last columns (`present`).
Supported: light / moderate / dense pure CAV traffic, shields none, hss and mass of both
profiles (the provable one with any sensing range, the paper one with at least its 180 m),
the perfect channel, no insider, the paper switches but `steering=paper-time` and
`stepped-ahead=on`; `unsupported(config)` says why a configuration is not (the
caller then runs the scalar path). The provable profile's plausibility checks are not run: on a
perfect channel with honest CAVs none fails (the equivalence test would see a report the batch
missed, as a different digest or report count); the paper profile's are (`paper`: its announced
next speed may lie beyond one tick's reach).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Callable

import numpy as np

from v2x_mass import paper_shield as ps, roadmap, shield as sh
from v2x_mass.control import LANE_LEFT, LANE_RIGHT
from v2x_mass.dynamics import (A_MAX_MPS2, A_MIN_MPS2, DT_S, LENGTH_M, MAX_STEERING_RAD,
                               TICKS_PER_DECISION, TICKS_PER_EPISODE, WIDTH_M, bicycle_step)
from v2x_mass.geometry import half_diagonal, rectangles_overlap
from v2x_mass.observation import PERCEPTION_M

from ..invariants import InvariantMonitor
from ..metrics import EpisodeMetrics
from ..scenario import TRAFFIC, corridor_cavs
from ..world import World
from . import control as bc
from . import observe_metrics as om
from . import paper as bp
from . import shield_math as bs

SHIELDS = ("none", "hss", "mass")
_PRECHECK_M = math.hypot(LENGTH_M, WIDTH_M)       # the world's collision pre-check distance
_HALF_DIAG_M = half_diagonal(LENGTH_M, WIDTH_M)
_OB_HALF_DIAG_M = half_diagonal(roadmap.OBSTACLE_SIZE_M, roadmap.OBSTACLE_SIZE_M)
ABSENT_X_M = -1.0e5      # where an absent vehicle waits (every range and radio: < 2,000 m)


def unsupported(config) -> str | None:
    """Why `config` cannot run batched (None: it can)."""
    if config.traffic not in TRAFFIC or corridor_cavs(config.traffic) is not None:
        return f"traffic {config.traffic!r} (batched: {', '.join(TRAFFIC)})"
    if config.mixed:
        return "mixed traffic (HDVs)"
    if config.shield not in SHIELDS:
        return f"shield {config.shield!r} (batched: {', '.join(SHIELDS)})"
    if config.profile.name == "paper" and config.sensing_range < ps.PERCEPTION_M:
        return (f"the paper profile with a sensing range of {config.sensing_range:g} m (batched: "
                f"at least its {ps.PERCEPTION_M:g} m)")
    sw = config.profile.switches
    if sw.paper_steering or sw.stepped_ahead:
        return "the paper switches steering=paper-time and stepped-ahead=on (scalar only)"
    spec = config.faults
    if not spec.perfect or spec.range_m is not None:
        return f"faults {spec.text!r} (batched: the perfect channel, unlimited radio range)"
    if config.insider:
        return "an insider"
    return None


class Group:
    """B episodes stepped together (pure CAV), as (B, n) arrays: n the most vehicles of any of
    them; an episode with fewer has absent vehicles in its last columns (`present`)."""

    def __init__(self, seeds: list[int], config, worlds: list[World], policy, invariants: bool,
                 shields: list[str] | None = None, pad_to: int = 0):
        """`policy`: one for every episode, or a list (one per episode), or None (actions come
        from the caller, `step_decision`); `shields`: each episode's shield where they differ
        ("hss" or "mass", with a shielded `config.shield`: several training runs in one
        batch); default `config.shield`; `pad_to`: at least this many columns (room for any
        episode `replace` may bring)."""
        self.config = config
        self.shield = config.shield
        shields = shields or [config.shield] * len(seeds)
        if any((s == "none") != (self.shield == "none") for s in shields):
            raise ValueError("a batch is all unshielded or all shielded")
        self.mass = np.array([s == "mass" for s in shields])
        self.seeds = np.array(seeds)
        self.index = np.arange(len(seeds))        # each row's episode (rows leave when done)
        b, n = len(seeds), max(pad_to, *(w.n for w in worlds))
        self.n = n
        self.counts = np.array([w.n for w in worlds])
        self.present = np.arange(n)[None, :] < self.counts[:, None]

        def st(name, pad):
            out = np.stack([np.concatenate([getattr(w, name),
                                            np.full(n - w.n, pad, dtype=getattr(w, name).dtype)])
                            for w in worlds])
            return out
        # an absent vehicle (an episode with fewer than n): stopped far behind the road, marked
        # crashed (so no invariant, collision or front sees it) and masked everywhere else
        self.x = np.where(self.present, st("x", 0.0), ABSENT_X_M - 100.0 * np.arange(n))
        self.y, self.heading, self.speed = st("y", 0.0), st("heading", 0.0), st("speed", 0.0)
        self.steering, self.accel, self.lane = st("steering", 0.0), st("accel", 0.0), st("lane", 0)
        self.crashed = st("crashed", True)
        self.on_ramp = st("on_ramp_at_start", False)
        self.digests = [w._digest.copy() for w in worlds]
        self.collisions = np.zeros(b, dtype=np.int64)
        self.tick = 0
        self.t0 = np.zeros(b, dtype=np.int64)     # each row's first tick (`replace`)
        self.emitted = np.zeros(b, dtype=bool)    # an ended row already reported (no compaction)
        # the cores' own state
        self.target_lane = self.lane.copy()
        self.target_speed = bc.initial_target_speed(self.speed)
        self.hl_action = np.full((b, n), -1, dtype=np.int64)
        self.requested = np.full((b, n), -1, dtype=np.int64)   # -1: no request
        self.yielding = np.zeros((b, n), dtype=bool)
        self.announced_lane = self.lane.copy()
        self.cap = np.full((b, n), np.nan)                      # nan: no commitment
        self.policies = []
        each = policy if isinstance(policy, list) else [policy] * len(seeds)
        for s, w, pol in zip(seeds, worlds, each) if policy is not None else ():
            row = []
            for i in range(w.n):
                p = copy.copy(pol)
                p.reset(int(s), i)
                row.append(p)
            self.policies.append(row)
        # metrics
        self.invariants = invariants
        self.min_tick = np.full(b, np.inf)
        self.min_decision = np.full(b, np.inf)
        self.speeds: list[list[float]] = [[] for _ in seeds]
        self.min_barrier = np.full(b, np.inf)
        self.min_gap = np.full(b, np.inf)
        self.barrier_violations = np.zeros(b, dtype=np.int64)
        self.gap_violations = np.zeros(b, dtype=np.int64)
        self.unexplained = np.zeros(b, dtype=np.int64)
        self.mismatches = np.zeros(b, dtype=np.int64)
        self.team = np.zeros(b)
        self.done = np.zeros(b, dtype=bool)
        self.report_team = False         # the metrics carry the team reward (`run`)
        # the paper profile's per-CAV state (`paper.PaperState`); None: the provable profile
        self.paper = (bp.PaperState(b, n, config.profile.switches, config.sensing_range)
                      if config.profile.name == "paper" and self.shield != "none" else None)
        self._sense()                      # the first tick's States

    # -- the tick's parts ----------------------------------------------------------------------
    def _sense(self) -> None:
        """Each core's State of the tick: its announced lane and yield commitment."""
        req = self.requested
        arrived = (req >= 0) & bc.downstream(self.lane, np.maximum(req, 0))
        req[arrived] = -1
        self.announced_lane = np.where(req >= 0, req, self.target_lane)
        self.cap = np.where(self.yielding, self.speed, np.nan)
        if self.paper is not None:
            self.paper.sense(self.x, self.y, self.speed, self.hl_action, self.present,
                             self.tick - self.t0)

    def observations(self) -> np.ndarray:
        return om.observations(self.x, self.y, self.heading, self.speed, self.lane)

    def decide(self, actions: np.ndarray) -> None:
        self.hl_action = actions.astype(np.int64)
        self.target_lane, self.target_speed = bc.apply_meta_action(
            self.target_lane, self.target_speed, self.hl_action, self.x, self.y, self.speed)
        request = (actions == LANE_LEFT) | (actions == LANE_RIGHT)
        self.requested = np.where(request, self.target_lane, -1)

    def _tick(self) -> None:
        x, y, h, v, lane = self.x, self.y, self.heading, self.speed, self.lane
        course = h + bc.slip_angle(self.steering)
        cos_course = np.cos(course)
        t_lane = bc.follow_road(self.target_lane, x)
        a_nom, steer = bc.nominal_command(t_lane, self.target_speed, x, y, h, v)
        # ahead[b, i, j]: vehicle j ahead of ego i in the order (x, -id)
        ids = np.arange(self.n)
        xi, xj = x[:, :, None], x[:, None, :]
        ahead = (xj > xi) | ((xj == xi) & (ids[None, None, :] < ids[:, None][None]))
        if self.shield == "none":
            self.target_lane = t_lane
            self._step(a_nom, steer, None, None, None)
            return
        if self.paper is not None:
            ob_x = obstacle_x(lane)
            accel, steer, self.target_lane, announced = self.paper.tick(
                x, y, h, v, lane, self.hl_action, self.present, self.mass, self.tick - self.t0,
                a_nom, steer, t_lane, ob_x)
            self._step(accel, steer, announced, None, self.cap)
            return
        changing = bc.is_changing_lane(lane, t_lane)
        if changing.any():
            ok = self._permission(changing, t_lane, steer, ahead, cos_course)
            abort = changing & ~ok
            if abort.any():
                back = bc.follow_road(lane, x)
                t_lane = np.where(abort, back, t_lane)
                steer = np.where(abort, bc.steering_control(back, x, y, h, v), steer)
                changing = changing & ok
        self.target_lane = t_lane
        g = bc.course_cos(h, steer)
        rows = self._rows(t_lane, changing, g, a_nom, ahead, cos_course)
        u, eps, yielding = self._solve(rows, g)
        self.yielding = yielding
        accel = (u - v) / DT_S
        self._step(accel, steer, u, eps > 1e-9, self.cap)

    def _permission(self, changing, t_lane, steer, ahead, cos_course) -> np.ndarray:
        """`VehicleCore._lane_change_allowed` for every ego (meaningful where `changing`)."""
        x, v, lane = self.x, self.speed, self.lane
        n = self.n
        other = ~np.eye(n, dtype=bool)[None] & self.present[:, None, :]
        tl = t_lane[:, :, None]
        in_front_lanes = bc.downstream(tl, lane[:, None, :])
        front_c = other & in_front_lanes & ahead
        behind = np.swapaxes(ahead, 1, 2)                 # ego ahead of j
        rear_c = (other & ~front_c & bc.upstream(tl, lane[:, None, :])
                  & (lane[:, None, :] != lane[:, :, None]) & behind)
        xj = np.broadcast_to(x[:, None, :], front_c.shape)
        f_idx = np.argmin(np.where(front_c, xj, np.inf), axis=2)     # first of the nearest
        has_f = front_c.any(axis=2)
        r_idx = np.argmax(np.where(rear_c, xj, -np.inf), axis=2)
        has_r = rear_c.any(axis=2)
        ego_g = bc.course_cos(self.heading, steer)
        v_min = bs.worst_case_next_speed(v)
        take = lambda a, k: np.take_along_axis(a, k, axis=1)           # noqa: E731
        # the adjacent front, worst case
        fx, fv, fg = take(x, f_idx), take(v, f_idx), take(cos_course, f_idx)
        fw = bs.worst_case_next_speed(fv)
        gap = bs.next_gap(x, v, ego_g, fx, fv, fg, _HALF_DIAG_M, _HALF_DIAG_M)
        hb = bs.braking_barrier(gap, v_min, fg * fw, sh.STANDSTILL_GAP_M)
        ok = ~(has_f & (hb < 0.0))
        # the adjacent rear, accelerating at the maximum or kept by its yield commitment
        rx, rv, rg = take(x, r_idx), take(v, r_idx), take(cos_course, r_idx)
        nxt = rv + A_MAX_MPS2 * DT_S
        rcap = take(self.cap, r_idx)
        nxt = np.where(np.isnan(rcap), nxt, np.minimum(nxt, np.where(np.isnan(rcap), 0.0, rcap)))
        gap = bs.next_gap(rx, rv, rg, x, v, ego_g, _HALF_DIAG_M, _HALF_DIAG_M)
        hr = bs.braking_barrier(gap, nxt, ego_g * v_min, sh.STANDSTILL_GAP_M)
        ok &= ~(has_r & (hr < 0.0))
        return ok | ~changing

    def _rows(self, t_lane, changing, g, a_nom, ahead, cos_course) -> dict:
        """Every barrier row of every ego: fronts, roles and the rows' coefficients."""
        x, y, h, v, lane = self.x, self.y, self.heading, self.speed, self.lane
        b, n = x.shape
        other = ~np.eye(n, dtype=bool)[None] & self.present[:, None, :]
        lane_i, lane_j = lane[:, :, None], lane[:, None, :]
        intent_j = self.announced_lane[:, None, :]
        # Algorithm 1: the leader (own path) and the adjacent leader, nearest ahead
        xj = np.broadcast_to(x[:, None, :], (b, n, n))
        neg_id = np.broadcast_to(-np.arange(n, dtype=float)[None, None, :], (b, n, n))

        def nearest(cand):
            key = np.where(cand, xj, np.inf)
            m = key.min(axis=2, keepdims=True)
            tie = cand & (key == m)
            idx = np.argmax(np.where(tie, -neg_id, -1.0), axis=2)      # the largest id at min x
            return idx, cand.any(axis=2)

        ol, has_ol = nearest(other & ahead & bc.downstream(lane_i, lane_j))
        oal, has_oal = nearest(other & ahead & bc.adjacent(lane_i, lane_j))
        merging_j = bc.merging_into(lane_j, intent_j, lane_i)      # (b, n, n): j into i's lane
        oal_merging = np.take_along_axis(merging_j, oal[:, :, None], axis=2)[:, :, 0]
        ol_x = np.take_along_axis(x, ol, axis=1)
        oal_x = np.take_along_axis(x, oal, axis=1)
        # ahead(ol, oal): ol.x > oal.x or (== and ol < oal)
        ol_before = (ol_x > oal_x) | ((ol_x == oal_x) & (ol < oal))
        cut_in = has_oal & oal_merging & (~has_ol | ol_before)
        parent1 = np.where(cut_in, oal, np.where(has_ol, ol, -1))
        parent2 = np.where(has_oal & changing & (parent1 != oal), oal, -1)
        parent1 = np.where(self.mass[:, None], parent1, -1)     # HSS: no parents
        parent2 = np.where(self.mass[:, None], parent2, -1)
        jj = np.arange(n)[None, None, :]
        is_leader = has_ol[:, :, None] & (jj == ol[:, :, None])
        is_adj = has_oal[:, :, None] & (jj == oal[:, :, None])
        hy = bc_half_extent_y(h)
        overlap = np.abs(y[:, None, :] - y[:, :, None]) < (
            hy[:, :, None] + hy[:, None, :] + 0.5 + 0.0)
        base = other & ahead
        r_leader = base & is_leader
        r_overlap = base & ~r_leader & overlap
        r_target = base & ~r_leader & ~r_overlap & changing[:, :, None] & is_adj
        r_yield = base & ~r_leader & ~r_overlap & ~r_target
        r_yield &= bc.adjacent(lane_i, lane_j) & merging_j & self.mass[:, None, None]
        front = r_leader | r_overlap | r_target | r_yield
        coop = front & ((jj == parent1[:, :, None]) | (jj == parent2[:, :, None]))
        gap0 = np.where(r_yield, sh.STANDSTILL_GAP_M + bs.yield_buffer(v[:, :, None],
                                                                      v[:, None, :]),
                        sh.STANDSTILL_GAP_M)
        return dict(front=front, coop=coop, yield_=r_yield, gap0=gap0, t_lane=t_lane,
                    has_leader=has_ol, parent1=parent1, parent2=parent2, a_nom=a_nom,
                    cos_course=cos_course)

    def _solve(self, rows: dict, g) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The closed-form shield of every ego; MASS by topological rank."""
        x, y, h, v, lane = self.x, self.y, self.heading, self.speed, self.lane
        b, n = x.shape
        front, coop, yld, gap0 = rows["front"], rows["coop"], rows["yield_"], rows["gap0"]
        cosc = rows["cos_course"]
        # the shield's bounds
        v_min = np.maximum(0.0, v + A_MIN_MPS2 * DT_S)
        v_max = v + A_MAX_MPS2 * DT_S
        capped = ~np.isnan(self.cap)
        v_max = np.where(capped, np.maximum(np.minimum(v_max, np.where(capped, self.cap, 0.0)),
                                            v_min), v_max)
        v_nom = np.minimum(np.maximum(v + rows["a_nom"] * DT_S, v_min), v_max)
        lo, hi = v_min - v_nom, v_max - v_nom
        coef = np.maximum(g, 0.0) * DT_S
        coef = np.where(coef > sh.MIN_COEF, coef, sh.MIN_COEF)
        vx = v * np.cos(h)
        # vehicle fronts: (b, n_ego, n_front)
        E = lambda a: a[:, :, None]          # noqa: E731  ego axis
        F = lambda a: a[:, None, :]          # noqa: E731  front axis
        c = (LENGTH_M + LENGTH_M) / 2.0 + gap0
        hcbf = F(x) - E(x) - sh.TAU_S * E(vx) - c
        worst = bs.worst_case_next_speed(v)
        # non-cooperative CBF rhs (a cooperative front's is made in the sweep)
        rhs_cbf = sh.ETA * hcbf + (F(cosc) * F(worst) - E(g) * E(v_nom)) * DT_S
        # the braking barrier: a cooperative front's g is min(announced g, cos course)
        g_front = np.where(coop, np.minimum(F(g), F(cosc)), F(cosc))
        gapn = bs.next_gap(E(x), E(v), E(g), F(x), F(v), g_front, _HALF_DIAG_M, _HALF_DIAG_M)
        ub = bs.braking_bound(gapn, g_front * F(worst), gap0)
        rhs_brake = ub - E(v_nom)
        brake = front & ~yld
        # the obstacle, its stop row, the virtual edge: (b, n, 3)
        ob_x = obstacle_x(lane)
        hy_e = bc_half_extent_y(h)
        loc = bc.local_lane(lane)
        ob_front = (ob_x > x) & (((loc == 4) | (loc == 5))
                                 | (np.abs(roadmap.OBSTACLE_Y_M - y)
                                    < hy_e + roadmap.OBSTACLE_SIZE_M / 2 + 0.5))
        stop = ob_front & bc.is_ramp(rows["t_lane"])
        virt = ~rows["has_leader"]
        ex_x = np.stack([ob_x, ob_x, x + PERCEPTION_M + 1.0], axis=2)
        ex_gap = np.array([sh.OBSTACLE_PASS_GAP_M, sh.OBSTACLE_STOP_GAP_M, sh.STANDSTILL_GAP_M])
        ex_len = np.array([roadmap.OBSTACLE_SIZE_M, roadmap.OBSTACLE_SIZE_M, LENGTH_M])
        ex_hd = np.array([_OB_HALF_DIAG_M, _OB_HALF_DIAG_M, _HALF_DIAG_M])
        ex_on = np.stack([ob_front, stop, virt], axis=2)
        ex_opt = np.array([False, True, False])
        c_ex = (LENGTH_M + ex_len) / 2.0 + ex_gap
        h_ex = ex_x - E(x) - sh.TAU_S * E(vx) - c_ex
        rhs_ex_cbf = sh.ETA * h_ex + (1.0 * 0.0 - E(g) * E(v_nom)) * DT_S
        gap_ex = bs.next_gap(E(x), E(v), E(g), ex_x, 0.0, 1.0, _HALF_DIAG_M, ex_hd)
        rhs_ex_brake = bs.braking_bound(gap_ex, 1.0 * 0.0, ex_gap) - E(v_nom)
        # rows as (b, n, rows): vehicles' CBF, vehicles' brake, extra CBF, extra brake
        coef_all = np.concatenate([np.broadcast_to(E(coef), (b, n, n)), np.ones((b, n, n)),
                                   np.broadcast_to(E(coef), (b, n, 3)), np.ones((b, n, 3))],
                                  axis=2)
        on = np.concatenate([front, brake, ex_on, ex_on], axis=2)
        optional = np.concatenate([yld, yld & False, np.broadcast_to(ex_opt, (b, n, 3)),
                                   np.broadcast_to(ex_opt, (b, n, 3))], axis=2)
        is_yield = np.concatenate([yld, np.zeros((b, n, n + 6), dtype=bool)], axis=2)
        rhs_all = np.concatenate([rhs_cbf, rhs_brake, rhs_ex_cbf, rhs_ex_brake], axis=2)
        if not coop.any():
            return _closed_form(coef_all, rhs_all, on, optional, is_yield, lo, hi, v_nom)
        # MASS: a parent's next speed enters its children's CBF rows. Each ego's bound from its
        # other rows first; then, level by level of the parent graph (a DAG: parents are
        # ahead), the cooperative rows of the egos whose parents are resolved
        ratio = rhs_all / coef_all
        nc = on.copy()
        nc[:, :, :n] &= ~coop
        keep = nc & (~optional | (ratio >= lo[:, :, None]))
        ub_own = np.minimum(hi, np.where(keep, ratio, np.inf).min(axis=2))
        par = np.stack([rows["parent1"], rows["parent2"]], axis=2)          # (b, n, 2)
        pj = np.maximum(par, 0)
        pc = (par >= 0) & np.take_along_axis(coop, pj, axis=2)
        h_p = np.take_along_axis(hcbf, pj, axis=2)
        opt_p = np.take_along_axis(yld, pj, axis=2)
        g_p = np.take_along_axis(g, pj.reshape(b, -1), axis=1).reshape(b, n, 2)
        gv = (g * v_nom)[:, :, None]

        def speed(ub):                    # `safe_input`'s next speed from the least bound
            dv = np.where(ub >= lo, np.where(ub >= 0.0, 0.0, ub), lo)
            return v_nom + np.minimum(np.maximum(dv, lo), hi)
        done = ~pc.any(axis=2)
        u = np.where(done, speed(ub_own), np.nan)
        for _ in range(n):
            if done.all():
                break
            up = np.take_along_axis(u, pj.reshape(b, -1), axis=1).reshape(b, n, 2)
            ready = ~done & (~pc | ~np.isnan(up)).all(axis=2)
            r_c = (sh.ETA * h_p + (g_p * up - gv) * DT_S) / coef[:, :, None]
            keep_c = pc & (~opt_p | (r_c >= lo[:, :, None]))
            ub = np.minimum(ub_own, np.where(keep_c, r_c, np.inf).min(axis=2))
            u = np.where(ready, speed(ub), u)
            done |= ready
        else:
            raise RuntimeError("MASS: the parent graph did not resolve (a cycle?)")
        coop_rhs = sh.ETA * hcbf + (F(g) * F(u) - E(g) * E(v_nom)) * DT_S
        rhs_all[:, :, :n] = np.where(coop, coop_rhs, rhs_cbf)
        u_all, eps, yielding = _closed_form(coef_all, rhs_all, on, optional, is_yield, lo, hi,
                                            v_nom)
        return u_all, eps, yielding

    def _step(self, accel, steer, announced, explained, caps) -> None:
        """`World.step` and `MetricsRecorder.after_tick` for the batch."""
        ok = np.isfinite(accel) & np.isfinite(steer)
        a = np.where(ok, np.minimum(np.maximum(accel, A_MIN_MPS2), A_MAX_MPS2), A_MIN_MPS2)
        d = np.where(ok, np.minimum(np.maximum(steer, -MAX_STEERING_RAD), MAX_STEERING_RAD), 0.0)
        cr = self.crashed
        if cr.any():
            d = np.where(cr, 0.0, d)
            a = np.where(cr, -self.speed, a)
        self.accel, self.steering = a, d
        self.x, self.y, self.heading, self.speed = bicycle_step(
            self.x, self.y, self.heading, self.speed, a, d, DT_S)
        self.lane = roadmap.closest_lanes(self.x, self.y)
        self.tick += 1
        self._collide()
        state = np.round(np.stack([self.x, self.y, self.heading, self.speed], axis=1), 9) + 0.0
        for k, (dg, nk) in enumerate(zip(self.digests, self.counts)):
            dg.update(np.ascontiguousarray(state[k, :, :nk]).tobytes())
        self._metrics(announced, explained, caps)
        self.done = ((self.crashed & self.present).any(axis=1)
                     | (self.tick - self.t0 >= TICKS_PER_EPISODE))

    def _collide(self) -> None:
        x, y, h = self.x, self.y, self.heading
        dx = x[:, :, None] - x[:, None, :]
        dy = y[:, :, None] - y[:, None, :]
        n = self.n
        upper = np.triu(np.ones((n, n), dtype=bool), 1)[None]
        xi, xj = x[:, :, None], x[:, None, :]      # `pairs_within_x`'s test, then the distance
        within = (xj >= xi - _PRECHECK_M) & (xj <= xi + _PRECHECK_M)
        close = upper & within & (dx * dx + dy * dy <= _PRECHECK_M ** 2)
        for b, i, j in zip(*np.nonzero(close)):
            cr = self.crashed[b]
            if cr[i] and cr[j]:
                continue
            if not rectangles_overlap((x[b, i], y[b, i], h[b, i], LENGTH_M, WIDTH_M),
                                      (x[b, j], y[b, j], h[b, j], LENGTH_M, WIDTH_M)):
                continue
            self.collisions[b] += 1
            vv = min(self.speed[b, i], self.speed[b, j])
            cr[i] = cr[j] = True
            self.speed[b, i] = self.speed[b, j] = vv
        ob_x = roadmap.zone_at(x) * roadmap.ZONE_LENGTH_M + roadmap.OBSTACLE_X_M
        ob_y, size = roadmap.OBSTACLE_Y_M, roadmap.OBSTACLE_SIZE_M
        near = np.abs(x - ob_x) + np.abs(y - ob_y) <= LENGTH_M + size
        for b, i in zip(*np.nonzero(near)):
            if not self.crashed[b, i] and rectangles_overlap(
                    (x[b, i], y[b, i], h[b, i], LENGTH_M, WIDTH_M),
                    (ob_x[b, i], ob_y, 0.0, size, size)):
                self.collisions[b] += 1
                self.crashed[b, i] = True
                self.speed[b, i] = 0.0

    def _metrics(self, announced, explained, caps) -> None:
        x, y, h, v, lane = self.x, self.y, self.heading, self.speed, self.lane
        if self.invariants:
            m = om.invariant_margins(x, y, h, v, self.steering, lane, self.crashed)
            self.min_barrier = np.minimum(self.min_barrier, m.min_barrier_m)
            self.min_gap = np.minimum(self.min_gap, m.min_gap_margin_m)
            self.barrier_violations += m.barrier_violations
            self.gap_violations += m.gap_violations
            if explained is not None:
                self.unexplained += (m.ego_barrier_violations * ~explained).sum(axis=1)
            if announced is not None:
                live = ~self.crashed        # (absent vehicles are marked crashed)
                err = np.abs(v - announced) > 1e-9
                capped = ~np.isnan(caps)
                cap_err = np.maximum(0.0, v - np.where(capped, caps, 0.0)) > 1e-9
                self.mismatches += (live & err).sum(axis=1) + (live & capped & cap_err).sum(axis=1)
        hw = np.where(self.present, om.headways(x, y, h, v, lane), np.inf).min(axis=1)
        self.min_tick = np.minimum(self.min_tick, hw)
        if self.tick % TICKS_PER_DECISION == 0:
            self.min_decision = np.minimum(self.min_decision, hw)
            for k in range(len(self.speeds)):
                self.speeds[k].append(float(v[k, :self.counts[k]].mean()))

    # -- the loop ------------------------------------------------------------------------------
    def step_decision(self, actions: np.ndarray, reward=None,
                      on_tick: Callable | None = None, compact: bool = True
                      ) -> tuple[dict, dict]:
        """One decision (3 ticks) of every episode still running, with `actions` (B, n) (absent
        vehicles' ignored). Returns ({episode index: its CAVs' regional rewards (n_k,)} when
        `reward` (`RewardWeights`) is given, {episode index: EpisodeMetrics} of the episodes that
        ended); an ended episode leaves the batch (`index`: the episodes still in it), or with
        `compact=False` keeps its row (stepped on, reported once) until `replace`d."""
        self.decide(actions)
        rewards: dict[int, np.ndarray] = {}
        ended: dict[int, EpisodeMetrics] = {}
        for k in range(TICKS_PER_DECISION):
            if k:
                self._sense()
            self._tick()
            if on_tick is not None:
                on_tick(len(self.seeds))
            last = k == TICKS_PER_DECISION - 1
            newly = self.done & ~self.emitted
            if reward is not None and (last or newly.any()):
                r = self._rewards(reward)
                for e in np.nonzero(~self.emitted if last else newly)[0]:
                    rk = r[e, :self.counts[e]]
                    rewards[int(self.index[e])] = rk
                    self.team[e] += float(np.mean(rk))
            if newly.any():
                for e in np.nonzero(newly)[0]:
                    ended[int(self.index[e])] = self._finish(e, reward)
                self.emitted |= newly
                if compact:
                    self._keep(~self.done)
                if not len(self.seeds) or self.emitted.all():
                    break
        if len(self.seeds):
            self._sense()
        return rewards, ended

    def _rewards(self, reward) -> np.ndarray:
        """(B, n) regional rewards with `reward`: `RewardWeights`, or a list of them indexed by
        episode (`index`)."""
        if not isinstance(reward, list):
            return om.regional_rewards(self.x, self.lane, self.speed, self.crashed, reward,
                                       self.present)
        rows = [reward[e] for e in self.index]
        out = np.empty(self.x.shape)
        for w in set(rows):
            r = om.regional_rewards(self.x, self.lane, self.speed, self.crashed, w,
                                    self.present)
            pick = np.array([x == w for x in rows])
            out[pick] = r[pick]
        return out

    def replace(self, k: int, seed: int, world: World, index: int) -> None:
        """Start a new episode (`seed`, its `world`) in row k at the current tick (a decision
        boundary): the vector environment's reset of one of its environments. The row's
        policies are not kept (actions come from the caller)."""
        n = self.n
        if world.n > n:
            raise ValueError(f"episode {seed}: {world.n} vehicles, the batch has room for {n}")
        if self.tick % TICKS_PER_DECISION:
            raise ValueError("a row is replaced at a decision boundary")
        pad = n - world.n

        def row(name, fill):
            a = getattr(world, name)
            return np.concatenate([a, np.full(pad, fill, dtype=a.dtype)])
        self.present[k] = np.arange(n) < world.n
        self.counts[k] = world.n
        self.x[k] = np.where(self.present[k], row("x", 0.0), ABSENT_X_M - 100.0 * np.arange(n))
        for name, arr, fill in (("y", self.y, 0.0), ("heading", self.heading, 0.0),
                                ("speed", self.speed, 0.0), ("steering", self.steering, 0.0),
                                ("accel", self.accel, 0.0), ("lane", self.lane, 0),
                                ("crashed", self.crashed, True),
                                ("on_ramp_at_start", self.on_ramp, False)):
            arr[k] = row(name, fill)
        self.digests[k] = world._digest.copy()
        self.seeds[k], self.index[k], self.t0[k] = seed, index, self.tick
        self.collisions[k] = 0
        self.target_lane[k] = self.lane[k]
        self.target_speed[k] = bc.initial_target_speed(self.speed[k])
        self.hl_action[k] = self.requested[k] = -1
        self.yielding[k] = False
        self.announced_lane[k] = self.lane[k]
        self.cap[k] = np.nan
        self.min_tick[k] = self.min_decision[k] = self.min_barrier[k] = self.min_gap[k] = np.inf
        self.speeds[k] = []
        for a in (self.barrier_violations, self.gap_violations, self.unexplained,
                  self.mismatches):
            a[k] = 0
        self.team[k] = 0.0
        self.done[k] = self.emitted[k] = False
        if self.paper is not None:
            self.paper.reset(k)
        self._sense()

    def run(self, reward=None, on_tick: Callable | None = None) -> list[EpisodeMetrics]:
        """Every episode to its end with the group's policies; metrics in the seeds' order."""
        out: dict[int, EpisodeMetrics] = {}
        self.report_team = True          # as `run_episode(reward=...)`
        while len(self.seeds):
            obs = self.observations()
            acts = np.ones(self.x.shape, dtype=np.int64)      # absent: idle
            for k, e in enumerate(self.index):
                row = self.policies[e]
                acts[k, :len(row)] = [p.act(obs[k, i]) for i, p in enumerate(row)]
            out.update(self.step_decision(acts, reward, on_tick)[1])
        return [out[k] for k in sorted(out)]

    def _finish(self, k: int, reward) -> EpisodeMetrics:
        speeds = self.speeds[k]
        min_decision = self.min_decision[k]
        if not speeds:
            speeds.append(float(self.speed[k, :self.counts[k]].mean()))
            min_decision = self.min_tick[k]
        shielded = self.shield in ("hss", "mass")
        fin = lambda v: float(v) if math.isfinite(v) else None      # noqa: E731
        inv = (dict(min_barrier_m=fin(self.min_barrier[k]), min_gap_margin_m=fin(self.min_gap[k]),
                    barrier_violations=int(self.barrier_violations[k]),
                    gap_violations=int(self.gap_violations[k]),
                    unexplained_violations=(int(self.unexplained[k])
                                            if shielded and self.paper is None else None),
                    announce_mismatches=int(self.mismatches[k]) if shielded else None)
               if self.invariants else
               dict.fromkeys(InvariantMonitor.SUMMARY_KEYS))
        nk = int(self.counts[k])
        n_merge = int(self.on_ramp[k, :nk].sum())
        still = int(roadmap.is_ramp_array(self.lane[k, :nk]).sum())
        merge = 100.0 if n_merge == 0 else (n_merge - still) / n_merge * 100.0
        m = EpisodeMetrics(
            seed=int(self.seeds[k]), n_cavs=nk, n_ramp_cavs=n_merge,
            collisions=int(self.collisions[k]), min_headway_s=float(min_decision),
            min_headway_tick_s=float(self.min_tick[k]), mean_speed_mps=float(np.mean(speeds)),
            merge_percent=float(merge), ticks=int(self.tick - self.t0[k]), digest=self.digests[k].hexdigest(),
            **inv)
        if reward is not None and self.report_team:
            m.team_reward = float(self.team[k])
        if self.paper is not None:
            found = self.paper.reports[k]
            m.misbehaviour_reports = sum(found.values())
            m.misbehaviour_by_reason = dict(sorted(found.items()))
        return m

    def _keep(self, keep: np.ndarray) -> None:
        """Drop the episodes that ended."""
        for name in ("t0", "emitted", "mass", "index", "seeds", "counts", "present", "x", "y", "heading", "speed", "steering", "accel", "lane",
                     "crashed", "on_ramp", "collisions", "target_lane", "target_speed",
                     "hl_action", "requested", "yielding", "announced_lane", "cap", "min_tick",
                     "min_decision", "min_barrier", "min_gap", "barrier_violations",
                     "gap_violations", "unexplained", "mismatches", "team", "done"):
            setattr(self, name, getattr(self, name)[keep])
        if self.paper is not None:
            self.paper.keep(keep)
        idx = np.nonzero(keep)[0].tolist()
        self.digests = [self.digests[k] for k in idx]
        self.speeds = [self.speeds[k] for k in idx]


def obstacle_x(lane) -> np.ndarray:
    """The x of the obstacle of the zone of each lane [m], as sensed (`World.obstacle_observed`)."""
    return roadmap.OBSTACLE_X_M + (lane // roadmap.LANES_PER_ZONE) * roadmap.ZONE_LENGTH_M


def bc_half_extent_y(heading) -> np.ndarray:
    """`geometry.half_extent_y` of a CAV's footprint for an array of headings [rad]."""
    return np.abs(LENGTH_M / 2.0 * np.sin(heading)) + np.abs(WIDTH_M / 2.0 * np.cos(heading))


def _closed_form(coef, rhs, on, optional, is_yield, lo, hi, v_nom):
    """`shield.safe_input`'s closed form over rows on the last axis: (next speed, slack,
    whether a yield row binds)."""
    ratio = rhs / coef
    keep = on & (~optional | (ratio >= lo[..., None]))
    dv, eps = bs.solve_closed_form(coef, rhs, keep, lo, hi)
    dv = np.minimum(np.maximum(dv, lo), hi)
    active = keep & (coef * dv[..., None] - eps[..., None] >= rhs - 1e-9)
    return v_nom + dv, eps, (active & is_yield).any(axis=-1)


def run(seeds: list[int], config, policy, batch: int, reward=None, invariants: bool = True,
         on_tick: Callable | None = None, shields: list[str] | None = None
         ) -> list[EpisodeMetrics]:
    """Episodes of `seeds`, `batch` at a time, in seed order; `unsupported(config)` must be
    None. `policy`, `reward` and `shields` may be lists aligned with `seeds` (several runs'
    evaluations in one batch; `Group`)."""
    why = unsupported(config)
    if why is not None:
        raise ValueError(f"cannot run batched: {why}")
    each = lambda v, a, b: v[a:b] if isinstance(v, list) else v      # noqa: E731
    out: list[EpisodeMetrics] = []
    for start in range(0, len(seeds), batch):
        end = start + batch
        chunk = seeds[start:end]
        g = Group(chunk, config, [World(config.traffic, s, False) for s in chunk],
                  each(policy, start, end), invariants, each(shields, start, end))
        out += g.run(each(reward, start, end), on_tick)
    return out
