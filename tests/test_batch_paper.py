"""The batched paper-profile kernels (`simulator.batch.paper`) against `paper_shield` and
`plausibility`, bit for bit (==), on random inputs that reach every branch: scenes crowded
around the merge on a 1 m grid (ties in |dx|, vehicles level with the ego, the obstacle ahead
and beside, empty slots), random meta-actions, and QP calls with and without the adjacent row,
virtual and obstacle slots, the standstill trap on and off, both shields, speeds near zero.
(The whole tick, episode by episode: tests/test_batch.py.)"""

import numpy as np
import pytest

from v2x_mass import paper_shield as ps, plausibility, roadmap
from v2x_mass.messages import Observed, SafeInput
from v2x_mass.simulator.batch import control as bc, paper as bp

N = 8
SCENES = 300


def _scenes(rng):
    """SCENES random scenes of N vehicles near zone 0's merge, as (SCENES, N) arrays."""
    lanes = np.array([roadmap.lane_id(0, m) for m in range(roadmap.LANES_PER_ZONE)])
    x = rng.integers(0, 60, (SCENES, N)) * 1.0 + roadmap.OBSTACLE_X_M - 40.0
    lane = rng.choice(lanes, (SCENES, N))
    y = np.array([[roadmap.centre_y(int(ln), float(xx)) for ln, xx in zip(lr, xr)]
                  for lr, xr in zip(lane, x)]) + rng.choice([0.0, 0.4, -1.9, 1.9], (SCENES, N))
    heading = rng.choice([0.0, 0.05, -0.05, 0.02], (SCENES, N))
    return x, y, heading, lane


def test_slots_equal_paper_select():
    rng = np.random.default_rng(5)
    x, y, heading, lane = _scenes(rng)
    present = np.ones((SCENES, N), dtype=bool)
    present[::7, -2:] = False                      # episodes with fewer vehicles
    ob_x = np.full((SCENES, N), roadmap.OBSTACLE_X_M)
    ol, oa, oar = bp.slots(x, y, heading, lane, present, ob_x)
    kinds = set()
    for b in range(SCENES):
        n = int(present[b].sum())
        obs = [Observed(i, float(x[b, i]), float(y[b, i]), float(heading[b, i]), 20.0, 0.0,
                        int(lane[b, i])) for i in range(n)]
        obstacle = Observed(-1, roadmap.OBSTACLE_X_M, roadmap.OBSTACLE_Y_M, 0.0, 0.0, 0.0,
                            roadmap.lane_id(0, roadmap.MERGE_LANE))
        for i in range(n):
            s = ps.select(obs[i], [o for o in obs if o.id != i] + [obstacle])
            for got, want in ((ol, s.leader), (oa, s.adjacent), (oar, s.adjacent_rear)):
                code = bp.VIRTUAL if want is None else (bp.OBSTACLE if want.id < 0 else want.id)
                assert got[b, i] == code, (b, i)
                kinds.add(code if code < 0 else 0)
    assert kinds == {bp.VIRTUAL, bp.OBSTACLE, 0}      # every kind of slot was taken


@pytest.mark.parametrize("trap", [True, False])
def test_solve_equals_paper_solve(trap):
    rng = np.random.default_rng(11 + trap)
    k = 4000
    mass = rng.random(k) < 0.5
    x = rng.uniform(0.0, 50.0, k)
    speed = rng.choice([0.0, 0.3, 5.0, 20.0, 30.0], k) + rng.uniform(0.0, 1.0, k)
    heading = rng.uniform(-0.1, 0.1, k)
    vx = speed * np.cos(heading)
    g = rng.uniform(0.95, 1.0, k)
    a_nom = rng.uniform(-12.5, 6.0, k)
    constrain = rng.random(k) < 0.5

    def slot(far):
        kind = rng.integers(0, 3, k)               # 0 vehicle, 1 obstacle, 2 virtual
        sx = np.where(kind == 2, far, x + rng.uniform(-5.0, 60.0, k))
        svx = np.where(kind == 0, rng.uniform(0.0, 30.0, k), 0.0)
        acc = np.where(kind == 0, rng.uniform(-12.5, 8.0, k), 0.0)
        sg = np.where(kind == 0, rng.uniform(0.9, 1.0, k), 0.0)
        return kind, [sx, svx, acc, sg, kind == 2]
    lk, lead = slot(x + ps.VIRTUAL_OFFSET_M)
    ak, adj = slot(x + ps.VIRTUAL_OFFSET_M)
    rk, rear = slot(x - ps.VIRTUAL_OFFSET_M)
    rear[0] = np.where(rk == 2, x - ps.VIRTUAL_OFFSET_M, x - rng.uniform(5.0, 60.0, k))
    acc, ok, col = bp.solve(mass, x, speed, vx, g, a_nom, lead, adj, (rear[0], rear[1], rear[4]),
                            constrain, trap)
    reasons = set()
    for i in range(k):
        def other(s, kind):
            if kind[i] == 2:
                return ps.virtual(float(s[0][i]))
            return ps.Other(float(s[0][i]), float(s[1][i]), float(s[2][i]), float(s[3][i]))
        r = ps.solve(ps.Scene("mass" if mass[i] else "hss", float(x[i]), float(speed[i]),
                              float(vx[i]), float(g[i]), float(a_nom[i]), other(lead, lk),
                              other(adj, ak), ps.Other(float(rear[0][i]), float(rear[1][i]))
                              if rk[i] != 2 else ps.virtual(float(rear[0][i])),
                              bool(constrain[i]), trap))
        assert (acc[i], ok[i], col[i]) == (r.accel, r.lane_change_ok, r.collaborate_adj), i
        reasons.add(r.reason)
    assert reasons == {"ok", "adjacent-front", "adjacent-rear"}


def test_requested_lane_and_lane_relations_equal_paper_shield():
    rng = np.random.default_rng(3)
    lanes = rng.integers(0, 3 * roadmap.LANES_PER_ZONE, 3000)            # zones 0-2
    others = np.clip(lanes + rng.integers(-8, 9, 3000), 0, roadmap.N_LANES - 1)
    hl = rng.integers(-1, 5, 3000)
    x = np.array([roadmap.info(int(ln)).x0 + rng.uniform(0.0, roadmap.info(int(ln)).length)
                  for ln in lanes])
    y = np.array([roadmap.centre_y(int(ln), float(xx)) for ln, xx in zip(lanes, x)])
    req = bc.requested_lane(lanes, hl, x, y)
    same, adj = bp.same_lane(lanes, others), bp.adjacent(lanes, others)
    for i in range(3000):
        a, o = int(lanes[i]), int(others[i])
        assert req[i] == ps.requested_lane(a, int(hl[i]), float(x[i]), float(y[i]))
        assert same[i] == ps.same_lane(a, o) and adj[i] == ps.adjacent(a, o)
    assert (req != lanes).any() and same.any() and adj.any()


def test_next_speed_check_equals_plausibility():
    rng = np.random.default_rng(9)
    speed = rng.choice([0.0, 0.5, 20.0], 5000) + rng.uniform(0.0, 0.1, 5000)
    accel = rng.uniform(-14.0, 8.0, 5000)
    nxt = np.maximum(0.0, speed + accel * 0.0667) + rng.choice([0.0, 0.0, 1e-5, -1e-5], 5000)
    bad = bp.next_speed_implausible(nxt, accel, speed)
    for i in range(5000):
        si = SafeInput(sender=1, tick=0, seq=0, send_time=0.0, x=0.0, y=0.0,
                       accel=float(accel[i]), next_speed=float(nxt[i]), steering=0.0)
        assert bad[i] == (plausibility.safe_input(si, float(speed[i])) is not None), i
    assert bad.any() and not bad.all()
