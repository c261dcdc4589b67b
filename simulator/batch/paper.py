"""The paper profile in the batched simulator: `v2x_mass.paper_shield` and `formulation.Paper`
for every ego of every episode at once, with the scalar operations in the scalar order (each
episode's digest and metrics equal the scalar runner's bit for bit: tests/test_batch.py).

Per tick (`PaperState.tick`):
1. the slots (`slots`: `paper_shield.select` over the exact world, as a CAV knows it on a
   perfect channel with a sensing range of at least the paper's 180 m: the 5 vehicles nearest by
   |dx| within 180 m, ties by id as the sensing lists them, then the zone's obstacle);
2. MASS's `constrain_adj` (`paper_shield.constrain_adjacent`, the adjacent leader's meta-action
   from its State of this tick) and the parents (leader, adjacent leader when ahead);
3. the QP and the permission (`solve`, `paper_shield.solve`) of every ego whose parents are
   resolved, level by level of the parent graph (MASS reads a parent's applied acceleration and
   its g after the step); an ego whose permission fails steers back to its lane;
4. the g-parameter after the step (`formulation.Paper.resolve`) and the announced next speed.

What the cores' misbehaviour detection does with the paper's announcements is kept too
(`plausibility.safe_input` when a parent's inputs are used, `plausibility.announced_vs_sensed`
at the next tick, the revocation for `plausibility.QUIET_TICKS` and its reports), so that a
parent whose announced next speed is out of reach is treated as unknown here as there.
"""

from __future__ import annotations

from collections import Counter

import numpy as np

from v2x_mass import paper_shield as ps, plausibility as pl, roadmap
from v2x_mass.dynamics import A_MAX_MPS2, A_MIN_MPS2, DT_S, LENGTH_M

from . import control as bc
from . import shield_math as bs

VIRTUAL, OBSTACLE = -1, -2          # slot codes beside vehicle indices


def same_lane(lane, other) -> np.ndarray:
    """Vectorised `paper_shield.same_lane`."""
    return (other == lane) | (other == bc.next_lane(lane))


def adjacent(a, b) -> np.ndarray:
    """Vectorised `paper_shield.adjacent`."""
    return bc.adjacent(a, b) | bc.adjacent(b, a)


def _take(a: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """a[b, idx[b, i]] for (b, n) arrays (idx clipped to a valid column)."""
    return np.take_along_axis(a, np.maximum(idx, 0), axis=1)


def slots(x, y, heading, lane, present, ob_x) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """`paper_shield.select` of every ego: (leader, adjacent, adjacent rear) as (b, n) codes, a
    vehicle's column, `OBSTACLE` or `VIRTUAL`; `ob_x` (b, n): the x of the obstacle of each
    ego's zone [m]."""
    b, n = x.shape
    other = present[:, None, :] & ~np.eye(n, dtype=bool)[None]
    dx = x[:, None, :] - x[:, :, None]                  # o.x - own.x: [b, ego, other]
    dy = y[:, None, :] - y[:, :, None]
    near = other & (dx ** 2 + dy ** 2 < ps.PERCEPTION_M ** 2)
    key = np.where(near, np.abs(dx), np.inf)
    k = min(ps.NEAREST, n)
    order = np.argsort(key, axis=2, kind="stable")[:, :, :k]      # ties: by id (sensed order)
    take = lambda a: np.take_along_axis(a, order, axis=2)           # noqa: E731
    valid, d, dyk = take(near), take(dx), take(dy)
    hk = np.take_along_axis(np.broadcast_to(heading[:, None, :], (b, n, n)), order, axis=2)
    lk = np.take_along_axis(np.broadcast_to(lane[:, None, :], (b, n, n)), order, axis=2)
    own_lane = np.broadcast_to(lane[:, :, None], lk.shape)
    app = (d >= 0.0) & (np.abs(dyk) <= ps.APPROACH_DY_M) & np.where(
        dyk < 0.0, hk > ps.APPROACH_HEADING_RAD, hk < -ps.APPROACH_HEADING_RAD)
    side = ~app & adjacent(own_lane, lk)

    def first(cand) -> np.ndarray:
        cand = valid & cand
        pick = np.take_along_axis(order, np.argmax(cand, axis=2)[:, :, None], axis=2)[:, :, 0]
        return np.where(cand.any(axis=2), pick, VIRTUAL)
    oar = first(side & (d < 0.0))
    oa = first(side & (d >= 0.0))
    ol = first(~side & (same_lane(own_lane, lk) | app) & (d > 0.0))
    # the zone's obstacle, at any distance ahead
    ahead = ~(x > ob_x)
    dyo = np.abs(roadmap.OBSTACLE_Y_M - y)
    ol_x = np.where(ol >= 0, _take(x, ol), np.inf)
    ol = np.where(ahead & (ob_x <= ol_x) & (dyo <= ps.OBSTACLE_LEAD_DY_M), OBSTACLE, ol)
    oa_x = np.where(oa >= 0, _take(x, oa), np.inf)
    oa = np.where(ahead & (ob_x <= oa_x) & (ps.OBSTACLE_LEAD_DY_M < dyo)
                  & (dyo <= ps.OBSTACLE_ADJ_DY_M), OBSTACLE, oa)
    return ol, oa, oar


def _displacement(mode_mass, vx, accel, g, virtual, rear: bool) -> np.ndarray:
    """`paper_shield._displacement` [m]."""
    if rear:
        hss = vx * DT_S + 0.5 * A_MAX_MPS2 * DT_S * DT_S
        mass = np.maximum(0.0, vx + A_MAX_MPS2 * DT_S) * DT_S
    else:
        hss = vx * DT_S + 0.5 * A_MIN_MPS2 * DT_S * DT_S
        mass = g * np.maximum(0.0, vx + accel * DT_S) * DT_S
    return np.where(virtual, 0.0, np.where(mode_mass, mass, hss))


def solve(mass, x, speed, vx, g, a_nom, lead, adj, rear, constrain, trap: bool):
    """`paper_shield.solve` elementwise; `lead`, `adj`: (x, vx, accel, g, virtual) of the
    leader and the adjacent leader, `rear`: (x, vx, virtual). Returns (accel, lane change ok,
    collaborate_adj)."""
    vxc = np.maximum(vx, ps.MIN_VX_MPS)
    base = vxc if trap else vx
    v_ll = base + a_nom * DT_S
    v_min = speed + A_MIN_MPS2 * DT_S
    v_min = np.where(mass, np.maximum(0.0, v_min), v_min)
    v_max = speed + A_MAX_MPS2 * DT_S
    d = ps.TAU_S * vxc + LENGTH_M + ps.BUFFER_M
    rear_v = rear[1] + A_MAX_MPS2 * DT_S
    d_rear = ps.TAU_S * np.maximum(rear_v, ps.MIN_VX_MPS) + LENGTH_M + ps.BUFFER_M
    constrain = mass & constrain
    q_lon = -LENGTH_M - d
    q_lona = -LENGTH_M - d - np.where(constrain, ps.ADJ_BUFFER_M, 0.0)
    q_lonr = -LENGTH_M - d_rear
    h_lon = lead[0] - x + q_lon
    h_lona = adj[0] - x + q_lona
    h_lonr = x - rear[0] + q_lonr
    d_ol = _displacement(mass, lead[1], lead[2], lead[3], lead[4], False)
    d_oa = _displacement(mass, adj[1], adj[2], adj[3], adj[4], False)
    d_oar = _displacement(mass, rear[1], 0.0, 0.0, rear[2], True)
    coef = np.maximum(g * DT_S, ps.MIN_COEF)
    eta = ps.ETA
    rhs = np.stack([eta * h_lon + d_ol - g * DT_S * v_ll,
                    eta * h_lona + d_oa - g * DT_S * v_ll], axis=-1)
    keep = np.stack([np.ones_like(constrain), constrain], axis=-1)
    lo, hi = v_min - v_ll, v_max - v_ll
    dv, _ = bs.solve_closed_form(coef[..., None], rhs, keep, lo, hi)
    dv = np.minimum(np.maximum(dv, lo), hi)
    u = v_ll + dv
    ego_move = g * u * DT_S
    lona_margin = h_lona + d_oa - ego_move + (eta - 1.0) * h_lona
    lonr_margin = h_lonr + ego_move - d_oar + (eta - 1.0) * h_lonr
    ok = ((h_lona >= 0.0) & (lona_margin >= -ps.PERMISSION_TOL_M)
          & (h_lonr >= 0.0) & (lonr_margin >= 0.0))
    collaborate = mass & (lona_margin >= -ps.COLLABORATE_TOL)
    ref = np.where(mass, vxc if trap else vx, speed)
    return (u - ref) / DT_S, ok, collaborate


def next_speed_implausible(next_speed, accel, speed) -> np.ndarray:
    """`plausibility.safe_input` fails (an announced SafeInput against its sender's speed)."""
    lo = np.maximum(0.0, speed + A_MIN_MPS2 * DT_S)
    hi = speed + A_MAX_MPS2 * DT_S
    tol = pl.KINEMATIC_TOL
    over = np.where(next_speed < lo - tol, lo - tol - next_speed,
                    np.where(next_speed > hi + tol, next_speed - (hi + tol), 0.0))
    bad = np.maximum(over, np.abs(next_speed - np.maximum(0.0, speed + accel * DT_S)) - tol)
    return bad > 0.0


class PaperState:
    """What the paper formulation keeps per CAV across ticks, for a batch (b, n), and its
    tick. Rows follow the group's (`keep`, `reset`)."""

    ROW_ARRAYS = ("collaborate", "g_last", "state_hl", "distrust", "held", "announced")

    def __init__(self, b: int, n: int, switches, sensing_range_m: float):
        self.switches = switches
        self.sensing_range = float(sensing_range_m)
        self.collaborate = np.zeros((b, n), dtype=bool)   # MASS: h_lona invariant last tick
        self.g_last = np.ones((b, n))                     # own g(x) after the last tick
        self.state_hl = np.full((b, n), -1, dtype=np.int64)   # meta-action in this tick's State
        self.distrust = np.full((b, n, n), -np.inf)       # [receiver, sender]: last finding tick
        self.held = np.zeros((b, n, n), dtype=bool)       # [receiver, parent]: inputs held
        self.announced = np.zeros((b, n))                 # last tick's announced next speeds
        self.reports = [Counter() for _ in range(b)]

    def keep(self, keep: np.ndarray) -> None:
        for name in self.ROW_ARRAYS:
            setattr(self, name, getattr(self, name)[keep])
        self.reports = [r for r, k in zip(self.reports, keep) if k]

    def reset(self, k: int) -> None:
        self.collaborate[k] = False
        self.g_last[k] = 1.0
        self.state_hl[k] = -1
        self.distrust[k] = -np.inf
        self.held[k] = False
        self.announced[k] = 0.0
        self.reports[k] = Counter()

    def _trusted(self, ep_tick: np.ndarray) -> np.ndarray:
        return ep_tick[:, None, None] - self.distrust > pl.QUIET_TICKS

    def _suspect(self, found: np.ndarray, ep_tick: np.ndarray, reason: str) -> None:
        """`VehicleCore._suspect` for every [receiver, sender] in `found`."""
        if not found.any():
            return
        new = found & self._trusted(ep_tick)
        for k, c in enumerate(new.sum(axis=(1, 2))):
            if c:
                self.reports[k][reason] += int(c)
        self.distrust = np.where(found, ep_tick[:, None, None].astype(float), self.distrust)
        self.held &= ~found

    def sense(self, x, y, speed, hl_action, present, ep_tick) -> None:
        """At a tick's sensing: each State's meta-action, and what each receiver's parents
        announced for the last tick against their speed now (`_check_last_announcements`)."""
        self.state_hl = hl_action.copy()
        if not self.held.any():
            return
        dx = x[:, :, None] - x[:, None, :]
        dy = y[:, :, None] - y[:, None, :]
        r = self.sensing_range
        sensed = present[:, None, :] & (dx * dx + dy * dy < r * r)
        err = np.abs(self.announced - speed) > pl.SENSED_TOL
        self._suspect(self.held & sensed & err[:, None, :], ep_tick, "announce-vs-sensed")
        self.held[:] = False

    def tick(self, x, y, h, v, lane, hl, present, mass, ep_tick, a_nom, steer, t_lane, ob_x):
        """The paper formulation's prepare and resolve of every ego (`hl`: its meta-action,
        `mass` (b,): each episode's shield, `ep_tick` (b,): each episode's tick, `a_nom`,
        `steer`, `t_lane`: the nominal command and target lane, `ob_x`: the x of the obstacle
        of each ego's zone [m]): (accel, steering, target lane, announced next speed), (b, n).
        The egos are resolved level by level of the parent graph, each level as 1-D arrays of
        the egos whose parents are resolved (flat indices into the (b, n) arrays)."""
        sw = self.switches
        b, n = x.shape
        f = b * n
        ol, oa, oar = slots(x, y, h, lane, present, ob_x)
        vx = v * np.cos(h)
        mass2 = np.broadcast_to(mass[:, None], (b, n))
        shielded = np.broadcast_to((ep_tick >= sw.unshielded_ticks)[:, None], (b, n)) & present
        trusted = self._trusted(ep_tick).reshape(f, n)       # [ego (flat), other]
        base = np.arange(b)[:, None] * n
        fl_ol, fl_oa, fl_oar = (base + np.maximum(c, 0) for c in (ol, oa, oar))
        X, Y, V, VX, LANE = x.ravel(), y.ravel(), v.ravel(), vx.ravel(), lane.ravel()
        # constrain_adj: the adjacent leader a vehicle whose State's meta-action is trusted
        oa_v = oa >= 0
        oa_x, oa_lane = X[fl_oa], LANE[fl_oa]
        oa_trusted = trusted[np.arange(f), np.maximum(oa, 0).ravel()].reshape(b, n)
        constrain = (mass2 & self.collaborate & oa_v & oa_trusted
                     & (same_lane(lane, bc.requested_lane(oa_lane, self.state_hl.ravel()[fl_oa],
                                                       oa_x, Y[fl_oa]))
                        | same_lane(oa_lane, bc.requested_lane(lane, hl, x, y))))
        ids = np.arange(n)[None, :]
        p_lead = (mass2 & shielded & (ol >= 0)).ravel()
        p_adj = (mass2 & shielded & oa_v & ((oa_x > x) | ((oa_x == x) & (oa < ids)))).ravel()

        def slot(code, flat, far):        # (x, vx, accel, g, virtual) as the QP reads it
            veh = code >= 0
            return [np.where(veh, X[flat], np.where(code == OBSTACLE, ob_x, far)).ravel(),
                    np.where(veh, VX[flat], 0.0).ravel(),
                    np.where(veh, A_MIN_MPS2, 0.0).ravel(),     # unknown input: braking, g 1
                    np.where(veh, 1.0, 0.0).ravel(), (code == VIRTUAL).ravel()]
        lead = slot(ol, fl_ol, x + ps.VIRTUAL_OFFSET_M)
        adj = slot(oa, fl_oa, x + ps.VIRTUAL_OFFSET_M)
        rear = slot(oar, fl_oar, x - ps.VIRTUAL_OFFSET_M)
        rear = (rear[0], rear[1], rear[4])

        def g_after(steering):            # g(x) = cos(psi + beta) after the step
            beta = bc.slip_angle(steering)
            return np.cos(h + v * np.sin(beta) / (LENGTH_M / 2.0) * DT_S + beta).ravel()
        changing = bc.is_changing_lane(lane, t_lane).ravel()
        G = g_after(steer)
        if changing.any():                # the abort's steering: back to the current lane
            back = bc.follow_road(lane, x)
            steer_back = bc.steering_control(back, x, y, h, v)
            G_back = g_after(steer_back)
        done = ~shielded.ravel()
        ACC = np.where(done, a_nom.ravel(), np.nan)
        NXT = np.where(done, np.maximum(0.0, V + ACC * DT_S), np.nan)
        COL = self.collaborate.ravel().copy()
        aborted = np.zeros(f, dtype=bool)
        popped = np.zeros((f, n), dtype=bool)      # inputs dropped with their finding
        MASS, GL, ANOM, CON = mass2.ravel(), self.g_last.ravel(), a_nom.ravel(), constrain.ravel()
        FOL, FOA = fl_ol.ravel(), fl_oa.ravel()
        trap = sw.standstill_trap
        while not done.all():
            e = np.nonzero(~done & (~p_lead | done[FOL]) & (~p_adj | done[FOA]))[0]
            if not e.size:
                raise RuntimeError("paper MASS: the parent graph did not resolve (a cycle?)")
            sl, sa = [a[e] for a in lead], [a[e] for a in adj]
            # a parent's applied input and g, if vetted (`VehicleCore._vetted`)
            for parent, fo, slot_e in ((p_lead, FOL, sl), (p_adj, FOA, sa)):
                sel = parent[e]
                if not sel.any():
                    continue
                es = e[sel]
                pf = fo[es]
                col = pf % n
                t_ok = trusted[es, col]
                bad = next_speed_implausible(NXT[pf], ACC[pf], V[pf])
                suspect = t_ok & bad
                if suspect.any():
                    found = np.zeros((f, n), dtype=bool)
                    found[es[suspect], col[suspect]] = True
                    self._suspect(found.reshape(b, n, n), ep_tick, "next-speed")
                    popped |= found
                use = t_ok & ~bad
                slot_e[2][sel] = np.where(use, ACC[pf], slot_e[2][sel])
                slot_e[3][sel] = np.where(use, G[pf], slot_e[3][sel])
            acc, ok, collab = solve(MASS[e], X[e], V[e], VX[e], GL[e], ANOM[e], sl, sa,
                                    [a[e] for a in rear], CON[e], trap)
            ACC[e] = acc
            COL[e] = collab
            NXT[e] = np.maximum(0.0, V[e] + acc * DT_S)
            ab = ~ok & changing[e]
            if ab.any():
                aborted[e[ab]] = True
                G[e[ab]] = G_back[e[ab]]
            done[e] = True
        steer_out, t_out = steer, t_lane
        if aborted.any():
            ab = aborted.reshape(b, n)
            steer_out = np.where(ab, steer_back, steer)
            t_out = np.where(ab, back, t_lane)
        self.collaborate = np.where(shielded, COL.reshape(b, n), self.collaborate)
        self.g_last = np.where(present, G.reshape(b, n), self.g_last)
        # inputs each receiver holds from its parents this tick (checked at the next sensing)
        held = np.zeros((f, n), dtype=bool)
        for parent, fo in ((p_lead, FOL), (p_adj, FOA)):
            es = np.nonzero(parent)[0]
            held[es, fo[es] % n] = True
        self.held = (held & ~popped).reshape(b, n, n)
        nxt = NXT.reshape(b, n)
        self.announced = nxt
        return ACC.reshape(b, n), steer_out, t_out, nxt
