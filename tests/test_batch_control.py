"""The batched kernels (simulator/batch/control.py, shield_math.py) equal the scalar functions of
v2x_mass.control, dynamics, roadmap, topology and shield bit for bit (np.array_equal, i.e. ==),
element by element, on random inputs (fixed seeds) and on the edge cases: speeds 0 and near the
controller's 1e-2 guard, the sine lane, lane ends, every meta-action on every lane, the
positions where a lane change becomes reachable, both branches of the braking bound, negative
gaps, w = 0 and speeds at exact multiples of the braking step."""

import math

import numpy as np
import pytest

from v2x_mass import control, dynamics, geometry, roadmap, shield, topology
from v2x_mass.simulator.batch import control as bc
from v2x_mass.simulator.batch import shield_math as bs

N = 4000


def _scalar(f, *arrays):
    """f applied element by element to the broadcast arrays (as Python scalars)."""
    arrays = np.broadcast_arrays(*[np.asarray(a) for a in arrays])
    shape = arrays[0].shape
    cols = [a.ravel().tolist() for a in arrays]
    out = [f(*args) for args in zip(*cols)]
    if out and isinstance(out[0], tuple):
        return tuple(np.array(o).reshape(shape) for o in zip(*out))
    return np.array(out).reshape(shape)


def _eq(a, b):
    a, b = np.asarray(a), np.asarray(b)
    assert a.shape == b.shape
    bad = np.flatnonzero(~(a == b).ravel())
    assert bad.size == 0, f"{bad.size} mismatches, first at {bad[0]}: {a.ravel()[bad[0]]!r} " \
                          f"vs {b.ravel()[bad[0]]!r}"
    assert np.array_equal(a, b)


def _around(values):
    """Each value and its two float neighbours."""
    v = np.asarray(values, dtype=float)
    return np.concatenate([v, np.nextafter(v, -np.inf), np.nextafter(v, np.inf)])


EDGE_SPEEDS = _around([0.0, 1e-300, 1e-3, 5e-3, 0.01, 0.02, 0.5, 1.0, 10.0, 12.5, 15.0, 17.5,
                       20.0, 22.5, 25.0, 27.5, 30.0, 32.5, 40.0, 45.0, 60.0])
EDGE_SPEEDS = np.concatenate([EDGE_SPEEDS, -EDGE_SPEEDS[:12], [-0.0]])
LANES_ZONE0 = np.arange(6)
SOME_LANES = np.concatenate([LANES_ZONE0, [6, 7, 8, 9, 10, 11, 44, 46, 2994, 2995, 2996, 2997,
                                           2998, 2999]])


def _speeds(rng, n):
    return np.concatenate([EDGE_SPEEDS, rng.uniform(-1.0, 45.0, n),
                           rng.uniform(-0.02, 0.02, n // 4)])


def _positions(rng, lanes):
    """x near every part of each lane (before, on, after; the ends exactly), y near its centre
    line (within and beyond the reachability band)."""
    t = bc.lane_tables()
    x0, length = t.x0[lanes], t.length[lanes]
    x = x0 + rng.uniform(-30.0, length + 30.0)
    y = np.array([roadmap.centre_y(int(l), float(xx)) for l, xx in zip(lanes, x)])
    y = y + rng.normal(0.0, 4.0, lanes.size)
    return x, y


# ------------------------------------------------------------------ helpers of control

def test_wrap_and_not_zero():
    rng = np.random.default_rng(1)
    a = np.concatenate([_around(np.arange(-8, 9) * math.pi), _around([0.0, 1e-17, -1e-17]),
                        rng.normal(0.0, 5.0, N), rng.uniform(-1e4, 1e4, N)])
    _eq(bc.wrap_to_pi(a), _scalar(control._wrap_to_pi, a))
    v = np.concatenate([EDGE_SPEEDS, rng.uniform(-0.05, 0.05, N)])
    _eq(bc.not_zero(v), _scalar(control._not_zero, v))
    # Python's float % takes the divisor's sign, as np.mod
    _eq(np.mod(a, 2.0 * math.pi), _scalar(lambda q: q % (2.0 * math.pi), a))
    _eq(np.mod(a, -3.0), _scalar(lambda q: q % -3.0, a))


def test_speed_to_index_and_initial_target():
    rng = np.random.default_rng(2)
    v = np.concatenate([_speeds(rng, N), _around(10.0 + 2.5 * np.arange(-4, 13))])
    _eq(bc.speed_to_index(v), _scalar(control.speed_to_index, v))
    assert bc.speed_to_index(v).dtype == np.int64
    _eq(bc.initial_target_speed(v), _scalar(lambda s: control.initial_targets(0, s).speed, v))


def test_speed_control():
    rng = np.random.default_rng(3)
    v = _speeds(rng, N)
    target = rng.choice(np.concatenate([control.TARGET_SPEEDS_MPS, rng.uniform(0, 45, 50)]),
                        v.size)
    _eq(bc.speed_control(v, target), _scalar(control.speed_control, v, target))


def test_lane_geometry():
    rng = np.random.default_rng(4)
    lanes = rng.choice(SOME_LANES, N)
    x, y = _positions(rng, lanes)
    _eq(bc.centre_y(lanes, x), _scalar(roadmap.centre_y, lanes, x))
    s = x - bc.lane_tables().x0[lanes]
    _eq(bc.heading_at(lanes, s), _scalar(roadmap.heading_at, lanes, s))
    s_b, r_b = bc.local_coordinates(lanes, x, y)
    s_s, r_s = _scalar(roadmap.local_coordinates, lanes, x, y)
    _eq(s_b, s_s)
    _eq(r_b, r_s)
    _eq(bc.is_reachable_from(lanes, x, y), _scalar(roadmap.is_reachable_from, lanes, x, y))
    _eq(bc.after_end(lanes, x), _scalar(lambda l, q: roadmap.after_end(l, q, dynamics.LENGTH_M),
                                        lanes, x))
    every = np.arange(roadmap.N_LANES)
    _eq(bc.next_lane(every), _scalar(roadmap.next_lane, every))
    for d in (-1, 1):
        _eq(bc.side_lane(every, d), _scalar(lambda l: -1 if roadmap.side_lane(l, d) is None
                                            else roadmap.side_lane(l, d), every))


def test_steering_control_and_nominal_command():
    rng = np.random.default_rng(5)
    n = N
    # the sine lane (and its zone-1 copy) over-sampled
    lanes = rng.choice(np.concatenate([SOME_LANES, [4, 4, 4, 10, 10]]), n)
    x, y = _positions(rng, lanes)
    heading = np.concatenate([rng.normal(0.0, 0.4, n - 40),
                              np.tile(_around([-math.pi, -1.0, 0.0, 1.0, math.pi]), 3)[:40]])
    speed = np.resize(_speeds(rng, n), n)
    rng.shuffle(speed)
    _eq(bc.steering_control(lanes, x, y, heading, speed),
        _scalar(control.steering_control, lanes, x, y, heading, speed))
    target_speed = rng.choice(control.TARGET_SPEEDS_MPS, n)
    a_b, st_b = bc.nominal_command(lanes, target_speed, x, y, heading, speed)
    a_s, st_s = _scalar(lambda l, ts, *rest: control.nominal_command(control.Targets(l, ts), *rest),
                        lanes, target_speed, x, y, heading, speed)
    _eq(a_b, a_s)
    _eq(st_b, st_s)


def test_broadcasting_shapes():
    """(B, n) and (B, n, m) arrays, lanes broadcast against positions."""
    rng = np.random.default_rng(6)
    b, n, m = 3, 7, 5
    lanes = rng.integers(0, 6, (b, n, 1))
    x = rng.uniform(0.0, 500.0, (b, n, m))
    y = rng.uniform(-2.0, 12.0, (b, 1, m))
    heading = rng.normal(0.0, 0.2, (b, n, m))
    speed = rng.uniform(0.0, 35.0, (b, n))[..., None]
    out = bc.steering_control(lanes, x, y, heading, speed)
    assert out.shape == (b, n, m) and out.dtype == np.float64
    _eq(out, _scalar(control.steering_control, lanes, x, y, heading, speed))
    fr = bc.follow_road(lanes[..., 0], x[..., 0])
    assert fr.shape == (b, n) and fr.dtype == np.int64
    _eq(fr, _scalar(control.follow_road, lanes[..., 0], x[..., 0]))
    other = rng.integers(0, 18, (1, n, m))
    _eq(bc.downstream(lanes, other), _scalar(lambda l, o: o in roadmap.DOWNSTREAM[l], lanes, other))


def test_follow_road_at_lane_ends():
    rng = np.random.default_rng(7)
    t = bc.lane_tables()
    lanes = np.repeat(SOME_LANES, 3)
    ends = t.x0[lanes] + (t.length[lanes] - dynamics.LENGTH_M / 2.0)
    x = np.concatenate([_around(ends), ends + rng.uniform(-1e-9, 1e-9, ends.size),
                        t.x0[lanes] + rng.uniform(-10.0, 1500.0, lanes.size)])
    lanes = np.tile(lanes, 5)
    got = bc.follow_road(lanes, x)
    _eq(got, _scalar(control.follow_road, lanes, x))
    assert (got != lanes).any() and (got == lanes).any()


def test_apply_meta_action_every_action_on_every_lane():
    rng = np.random.default_rng(8)
    lanes = np.concatenate([LANES_ZONE0, [6, 7, 10, 11, 2995, 2999]])
    # where LANE_LEFT from the merge lane (to lane 1 of its zone) flips: s = 0, s = 105 and
    # |r| = 8 exactly, with neighbours
    x_flip = _around([roadmap.MERGE_START_M, roadmap.MERGE_END_M + 5.0])
    y_flip = _around([-8.0, 8.0, 0.0, 4.0])
    xs, ys = np.meshgrid(np.concatenate([x_flip, rng.uniform(-10.0, 1500.0, 20)]),
                         np.concatenate([y_flip, rng.uniform(-12.0, 14.0, 10)]))
    xs, ys = xs.ravel(), ys.ravel()
    cases = []
    for lane in lanes:
        off = roadmap.zone_offset_m(roadmap.zone_of(int(lane)))
        for action in range(control.N_ACTIONS):
            k = xs.size
            cases.append((np.full(k, lane), np.full(k, action), xs + off, ys,
                          rng.choice(EDGE_SPEEDS, k), rng.choice(control.TARGET_SPEEDS_MPS, k)))
    lane, action, x, y, speed, ts = (np.concatenate(c) for c in zip(*cases))
    got_l, got_s = bc.apply_meta_action(lane, ts, action, x, y, speed)

    def scalar(l, t, a, xx, yy, v):
        r = control.apply_meta_action(control.Targets(l, t), a, xx, yy, v)
        return r.lane, r.speed

    want_l, want_s = _scalar(scalar, lane, ts, action, x, y, speed)
    _eq(got_l, want_l)
    _eq(got_s, want_s)
    assert got_l.dtype == np.int64 and got_s.dtype == np.float64
    changed = got_l != lane
    assert changed.any() and (~changed & (action == control.LANE_LEFT) & (lane % 6 == 5)).any()
    with pytest.raises(ValueError):
        bc.apply_meta_action([0], [20.0], [5], [0.0], [0.0], [20.0])


def test_invalid_lanes_raise():
    for bad in ([-1], [roadmap.N_LANES], np.array([0.0])):
        for f in (lambda l: bc.follow_road(l, 0.0), bc.is_ramp, bc.local_lane,
                  lambda l: bc.downstream(l, 0), lambda l: bc.upstream(0, l),
                  lambda l: bc.steering_control(l, 0.0, 0.0, 0.0, 1.0)):
            with pytest.raises(ValueError):
                f(bad)


# ------------------------------------------------------------------ dynamics

def test_slip_angle_and_course_cos():
    rng = np.random.default_rng(9)
    steer = np.concatenate([_around([-dynamics.MAX_STEERING_RAD, 0.0, dynamics.MAX_STEERING_RAD]),
                            rng.uniform(-1.1, 1.1, N)])
    heading = rng.normal(0.0, 1.0, steer.size)
    _eq(bc.slip_angle(steer), _scalar(dynamics.slip_angle, steer))
    _eq(bc.course_cos(heading, steer), _scalar(dynamics.course_cos, heading, steer))


# ------------------------------------------------------------------ lane sets

def test_lane_set_membership():
    rng = np.random.default_rng(10)
    near = np.arange(24)                                   # zones 0..3
    end = np.arange(roadmap.N_LANES - 24, roadmap.N_LANES)  # the corridor's last zones
    pairs = [np.meshgrid(near, near), np.meshgrid(end, end)]
    l = rng.integers(0, roadmap.N_LANES, N)
    pairs.append((l, np.clip(l + rng.integers(-20, 21, N), 0, roadmap.N_LANES - 1)))
    lane = np.concatenate([np.ravel(p[0]) for p in pairs])
    other = np.concatenate([np.ravel(p[1]) for p in pairs])
    for f, table in ((bc.downstream, roadmap.DOWNSTREAM), (bc.adjacent, roadmap.ADJACENT),
                     (bc.upstream, roadmap.UPSTREAM)):
        got = f(lane, other)
        assert got.dtype == bool and got.any()
        _eq(got, _scalar(lambda a, b: b in table[a], lane, other))
    _eq(bc.is_changing_lane(lane, other),
        _scalar(lambda a, b: topology.is_changing_lane(topology.Node(0, 0.0, a, b)), lane, other))
    every = np.arange(roadmap.N_LANES)
    _eq(bc.is_ramp(every), _scalar(roadmap.is_ramp, every))
    _eq(bc.local_lane(every), _scalar(roadmap.local, every))


def test_merging_into():
    rng = np.random.default_rng(11)
    a, b, c = np.meshgrid(np.arange(18), np.arange(18), np.arange(18), indexing="ij")
    l = rng.integers(0, roadmap.N_LANES, N)
    lane = np.concatenate([a.ravel(), l])
    target = np.concatenate([b.ravel(), np.clip(l + rng.integers(-8, 9, N), 0, 2999)])
    into = np.concatenate([c.ravel(), np.clip(l + rng.integers(-8, 9, N), 0, 2999)])
    got = bc.merging_into(lane, target, into)
    assert got.any()
    _eq(got, _scalar(lambda p, q, r: topology.merging_into(topology.Node(0, 0.0, p, q), r),
                     lane, target, into))


# ------------------------------------------------------------------ shield arithmetic

BETA = shield.BETA_MPS
MULTIPLES = np.arange(0, 700) * BETA                       # exact multiples of the braking step
SHIELD_SPEEDS = np.concatenate([_around(MULTIPLES), EDGE_SPEEDS[EDGE_SPEEDS >= 0]])


def test_worst_case_and_stopping_ticks():
    rng = np.random.default_rng(12)
    v = np.concatenate([SHIELD_SPEEDS, rng.uniform(0.0, 45.0, N), [-1.0, -0.0]])
    _eq(bs.worst_case_next_speed(v), _scalar(shield.worst_case_next_speed, v))
    got = bs.stopping_ticks(v)
    assert got.dtype == np.float64
    _eq(got, _scalar(lambda s: float(shield.stopping_ticks(s)), v))
    k = rng.integers(0, 60, v.size)
    _eq(bs.run_distance(v, k), _scalar(shield.run_distance, v, k))
    _eq(bs.run_distance(v, k.astype(float)), _scalar(shield.run_distance, v, k))


def _barrier_inputs(rng, n):
    gap = np.concatenate([rng.uniform(-20.0, 120.0, n), rng.uniform(-5.0, 5.0, n // 4)])
    m = gap.size
    w = rng.uniform(-5.0, 45.0, m)
    w[rng.random(m) < 0.15] = 0.0
    w[rng.random(m) < 0.05] = -0.0
    pick = rng.random(m) < 0.2
    w[pick] = rng.choice(MULTIPLES[:400], pick.sum())
    d0 = rng.choice([shield.STANDSTILL_GAP_M, shield.OBSTACLE_PASS_GAP_M,
                     shield.OBSTACLE_STOP_GAP_M, 0.0, 5.9], m)
    return gap, w, d0


def test_braking_barrier():
    rng = np.random.default_rng(13)
    gap, w, d0 = _barrier_inputs(rng, N)
    u = rng.uniform(0.0, 45.0, gap.size)
    edge = rng.random(gap.size) < 0.2            # u = w + tau b exactly and its neighbours
    wb = np.maximum(w, 0.0) + shield.TAU_S * shield.BRAKE_MPS2
    u[edge] = np.choose(rng.integers(0, 3, edge.sum()),
                        [wb[edge], np.nextafter(wb[edge], 0), np.nextafter(wb[edge], 99)])
    pick = rng.random(gap.size) < 0.2
    u[pick] = rng.choice(MULTIPLES[:400], pick.sum())
    got = bs.braking_barrier(gap, u, w, d0)
    _eq(got, _scalar(shield.braking_barrier, gap, u, w, d0))
    far = u > np.maximum(w, 0.0) + shield.TAU_S * shield.BRAKE_MPS2
    assert far.sum() > 100 and (~far).sum() > 100


def test_braking_bound_both_branches():
    rng = np.random.default_rng(14)
    gap, w, d0 = _barrier_inputs(rng, N)
    gap = np.concatenate([gap, rng.uniform(50.0, 400.0, N)])    # large gaps: the k > 0 branch
    w = np.concatenate([w, rng.uniform(0.0, 10.0, N)])
    d0 = np.concatenate([d0, np.full(N, shield.STANDSTILL_GAP_M)])
    # gaps where u1 = w + tau b (the branch boundary) up to rounding
    bd = rng.integers(0, gap.size, 300)
    gap[bd] = (np.maximum(w[bd], 0.0) + 6.25) * shield.TAU_S + d0[bd] + shield.ROUNDING_M
    got = bs.braking_bound(gap, w, d0)
    want = _scalar(shield.braking_bound, gap, w, d0)
    _eq(got, want)
    ks = _scalar(lambda g, ww, d: -1 if shield.braking_bound_k(g, ww, d)[1] is None
                 else shield.braking_bound_k(g, ww, d)[1], gap, w, d0)
    p = bs.stopping_ticks(np.maximum(w, 0.0))
    assert (ks == -1).sum() > 100 and (ks > p).sum() > 100 and ((ks == p) & (ks >= 0)).sum() > 10


def test_braking_bound_negative_discriminant():
    """disc < 0 cannot happen in braking_bound's second branch (there r >= tau (w + tau b) >=
    3.125 m, so dt r > c tau and disc > 0); the kernel still takes line(p) there, as the scalar
    code would: checked against the scalar formula on r < 0."""
    rng = np.random.default_rng(15)
    r = rng.uniform(-1000.0, -1.0, 500)
    p = rng.integers(0, 30, 500).astype(float)
    a, c = bs._A, bs._C
    disc = (a * shield.TAU_S) ** 2 - a * dynamics.DT_S * (c * shield.TAU_S - dynamics.DT_S * r)
    assert (disc < 0).all()
    want = _scalar(lambda rr, k: (rr + a * int(k) * int(k) + c * int(k))
                   / (dynamics.DT_S * int(k) + shield.TAU_S), r, p)
    _eq(bs._bound_beyond(r, p), want)


def test_next_gap_and_yield_buffer():
    rng = np.random.default_rng(16)
    n = N
    rx, fx = rng.uniform(0.0, 3000.0, n), rng.uniform(-50.0, 3000.0, n)
    rv, fv = rng.choice(SHIELD_SPEEDS, n), rng.uniform(0.0, 40.0, n)
    rg, fg = rng.uniform(-1.0, 1.0, n), rng.uniform(-1.0, 1.0, n)
    dims = [(dynamics.LENGTH_M, dynamics.WIDTH_M),
            (roadmap.OBSTACLE_SIZE_M, roadmap.OBSTACLE_SIZE_M), (4.5, 1.8)]
    ri, fi = rng.integers(0, 3, n), rng.integers(0, 3, n)
    rl, rw = np.array(dims)[ri].T
    fl, fw = np.array(dims)[fi].T
    hd_r = _scalar(geometry.half_diagonal, rl, rw)
    hd_f = _scalar(geometry.half_diagonal, fl, fw)
    got = bs.next_gap(rx, rv, rg, fx, fv, fg, hd_r, hd_f)

    def scalar(xr, vr, gr, lr, wr, xf, vf, gf, lf, wf, use_g):
        f = shield.Front(id=1, x=xf, y=0.0, heading=0.0, speed=vf, g=gf if use_g else 0.3,
                         next_speed=0.0, length=lf, width=wf)
        return shield.next_gap(xr, vr, gr, lr, wr, f, None if use_g else gf)

    use_g = rng.random(n) < 0.5
    _eq(got, _scalar(scalar, rx, rv, rg, rl, rw, fx, fv, fg, fl, fw, use_g))
    rs, ms = rng.choice(SHIELD_SPEEDS, n), rng.choice(SHIELD_SPEEDS, n)
    _eq(bs.yield_buffer(rs, ms), _scalar(shield.yield_buffer, rs, ms))


@pytest.mark.parametrize("rows", [0, 1, 6])
def test_solve_closed_form(rows):
    rng = np.random.default_rng(17 + rows)
    b = 3000
    coef = rng.choice([shield.MIN_COEF, dynamics.DT_S, 1.0, 0.03], (b, rows))
    rhs = rng.normal(0.0, 0.5, (b, rows))
    rhs[rng.random((b, rows)) < 0.1] = 0.0
    keep = rng.random((b, rows)) < 0.7
    coef = np.where(keep, coef, np.where(rng.random((b, rows)) < 0.5, 0.0, coef))  # junk if absent
    v = rng.uniform(0.0, 35.0, b)
    lo = np.maximum(0.0, v + dynamics.A_MIN_MPS2 * dynamics.DT_S) - v
    hi = rng.uniform(0.0, 0.6, b)
    hi[:10] = 0.0
    dv, eps = bs.solve_closed_form(coef, rhs, keep, lo, hi)

    def scalar(i):
        kept = [shield.Row(float(coef[i, j]), float(rhs[i, j]), j, "cbf", False)
                for j in range(rows) if keep[i, j]]
        return shield.solve_closed_form(kept, float(lo[i]), float(hi[i])) if kept else (0.0, 0.0)

    want = [scalar(i) for i in range(b)]
    _eq(dv, np.array([w[0] for w in want]).reshape(b))
    _eq(eps, np.array([w[1] for w in want]).reshape(b))
    if rows:
        assert (eps > 0).any() and (dv < 0).any() and (dv == 0).any()
