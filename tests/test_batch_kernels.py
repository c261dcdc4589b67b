"""The batched observation, headway, invariant and reward kernels (`simulator.batch.
observe_metrics`) against the scalar code, bit for bit (==), on real world states.

States come from in-process episodes (pure CAV dense merges and two corridors) driven by the
random policy with shield "none" (collisions, crashed vehicles braking, close calls, broken
barriers, vehicles at the obstacle) and "mass", plus random scenes crowded around the merge
(random crashed flags, headings, steering, speeds up to 45 m/s, positions on a 0.5 m grid so
that ties in x and |dx| occur, barriers broken at the obstacle); states with the same vehicle
count n are stacked into (B, n) batches.
"""

import copy
from collections import defaultdict

import numpy as np
import pytest

from v2x_mass import roadmap
from v2x_mass.observation import observe
from v2x_mass.policy import make_policy
from v2x_mass.simulator import invariants, metrics, rewards
from v2x_mass.simulator.batch import observe_metrics as om
from v2x_mass.simulator.invariants import VIOLATION_TOL_M, InvariantMonitor, pair_margins
from v2x_mass.simulator.runner import Episode, EpisodeConfig
from v2x_mass.simulator.scenario import Spawn
from v2x_mass.simulator.world import World

FIELDS = ("x", "y", "heading", "speed", "steering", "lane", "crashed")
RUNS = ([("dense", "none", s) for s in range(10)] + [("dense", "mass", s) for s in range(3)]
        + [("corridor:20", "none", 1), ("corridor:40", "none", 2)])
MAX_DECISIONS = 30          # 90 ticks per episode at most
AFTER_CRASH_DECISIONS = 6   # ticks driven on after a crash (crashed vehicles braking)
RANDOM_SCENES = 400         # of RANDOM_N vehicles
RANDOM_N = 6


def _reference(w) -> dict:
    """Every scalar read-out of the world's current state."""
    n = w.n
    assert w.cav_ids == list(range(n))       # pure CAV traffic: id = column
    obs = [w.observed(i) for i in range(n)]
    ref = {"obs": np.stack([observe(obs[i], obs[:i] + obs[i + 1:]) for i in range(n)]),
           "headways": metrics.headways(w)}
    egos, fronts, barrier, _ = pair_margins(w)
    ref["ego_bad"] = np.bincount(egos[barrier < -VIOLATION_TOL_M], minlength=n)
    ref["obstacle_pairs"] = int((fronts == -1).sum())
    ref["obstacle_violations"] = int(((fronts == -1) & (barrier < -VIOLATION_TOL_M)).sum())
    explained = set(range(0, n, 2))
    mon = InvariantMonitor(w)
    mon.after_tick(explained)
    ref["monitor"] = (mon.min_barrier_m, mon.min_gap_margin_m, mon.barrier_violations,
                      mon.gap_violations, mon.first_violation, mon.unexplained_violations)
    ref["explained"] = explained
    for name, weights in rewards.REWARDS.items():
        r = rewards.regional_rewards(w, weights)
        ref["reward_" + name] = np.array([r[i] for i in w.cav_ids])
    return ref


def _collect() -> dict[int, list[tuple[dict, dict]]]:
    """{n: [(state arrays, scalar reference)]} over the runs' snapshot ticks."""
    policy = make_policy("random")
    by_n = defaultdict(list)
    for traffic, shield, seed in RUNS:
        ep = Episode(seed, EpisodeConfig(traffic=traffic, shield=shield), invariants=False)
        pols = {}
        for i in ep.world.cav_ids:
            pols[i] = copy.copy(policy)
            pols[i].reset(seed, i)

        def snap(e):
            w = e.world
            if w.tick % 2 == 0 or w.crashed.any():
                state = {f: getattr(w, f).copy() for f in FIELDS}
                state["tick"] = w.tick
                by_n[w.n].append((state, _reference(w)))

        decisions, after = 0, 0
        while decisions < MAX_DECISIONS and after <= AFTER_CRASH_DECISIONS:
            obs = ep.observations()
            ep.step_decision({i: pols[i].act(obs[k]) for k, i in enumerate(ep.world.cav_ids)},
                             snap)
            decisions += 1
            after += ep.done
    return by_n


def _random_scenes(by_n) -> None:
    """Random crowded scenes around the merge zone (set directly into a constructed World)."""
    rng = np.random.default_rng(7)
    n = RANDOM_N
    ramp_y = [0.0, 0.0, roadmap.LANE_WIDTH_M, 7.0]          # main road, merge lane, sine ramp
    for k in range(RANDOM_SCENES):
        w = World(spawns=[Spawn(i, True, 0, 10.0 * i, 0.0, 20.0, False) for i in range(n)])
        w.x[:] = np.round(rng.uniform(200.0, 440.0, n) * 2.0) / 2.0
        w.y[:] = rng.choice(ramp_y, n) + rng.choice([0.0, 0.0, 0.5, -1.5], n)
        w.heading[:] = rng.normal(0.0, 0.15, n) * rng.integers(0, 2, n)
        w.steering[:] = rng.normal(0.0, 0.2, n) * rng.integers(0, 2, n)
        w.speed[:] = np.round(rng.uniform(0.0, 45.0, n)) * rng.integers(0, 2, n).clip(0.3, 1)
        w.crashed[:] = rng.random(n) < 0.15
        w.lane[:] = roadmap.closest_lanes(w.x, w.y)
        w.tick = k
        state = {f: getattr(w, f).copy() for f in FIELDS}
        state["tick"] = w.tick
        by_n[n].append((state, _reference(w)))


@pytest.fixture(scope="module")
def batches():
    """[(stacked (B, n) state arrays, [reference per state])] per vehicle count n."""
    out = []
    by_n = _collect()
    _random_scenes(by_n)
    for n, items in sorted(by_n.items()):
        states = [s for s, _ in items]
        stacked = {f: np.stack([s[f] for s in states]) for f in FIELDS + ("tick",)}
        out.append((stacked, [r for _, r in items]))
    return out


def test_the_states_cover_what_matters(batches):
    refs = [r for _, rs in batches for r in rs]
    states = sum(len(rs) for _, rs in batches)
    crashed = sum(int(s["crashed"].any(axis=1).sum()) for s, _ in batches)
    zones = max(int(s["lane"].max()) // 6 for s, _ in batches)
    assert states >= 300 and len(batches) >= 3
    assert crashed >= 10                                     # crashed vehicles in the states
    assert sum(r["obstacle_pairs"] > 0 for r in refs) >= 10  # egos at the obstacle
    assert sum(r["monitor"][2] > 0 for r in refs) >= 10      # broken barriers
    assert sum(r["monitor"][3] > 0 for r in refs) >= 5       # broken gaps
    assert sum(r["obstacle_violations"] > 0 for r in refs) >= 5   # broken at the obstacle
    assert sum(r["monitor"][4] is not None and r["monitor"][4]["front"] == -1 for r in refs) >= 1
    assert zones >= 2                                        # the corridor's later zones


def test_observations_equal_the_scalar_observation(batches):
    for s, refs in batches:
        got = om.observations(s["x"], s["y"], s["heading"], s["speed"], s["lane"])
        assert got.dtype == np.float32 and got.shape == (len(refs), s["x"].shape[1], 30)
        assert np.array_equal(got, np.stack([r["obs"] for r in refs]))


def test_headways_equal_the_scalar_metric(batches):
    for s, refs in batches:
        got = om.headways(s["x"], s["y"], s["heading"], s["speed"], s["lane"])
        assert got.dtype == np.float64
        assert np.array_equal(got, np.stack([r["headways"] for r in refs]))


def test_invariant_margins_reproduce_the_monitor(batches):
    for s, refs in batches:
        got = om.invariant_margins(s["x"], s["y"], s["heading"], s["speed"], s["steering"],
                                   s["lane"], s["crashed"])
        for b, r in enumerate(refs):
            min_b, min_g, n_bad, n_gap, first, unexplained = r["monitor"]
            assert got.min_barrier_m[b] == min_b and got.min_gap_margin_m[b] == min_g
            assert got.barrier_violations[b] == n_bad and got.gap_violations[b] == n_gap
            assert np.array_equal(got.ego_barrier_violations[b], r["ego_bad"])
            assert int(sum(c for e, c in enumerate(got.ego_barrier_violations[b])
                           if e not in r["explained"])) == unexplained
            if first is None:
                assert got.first_ego[b] == -1 and got.first_front[b] == om.NO_FRONT
                assert np.isnan(got.first_barrier_m[b])
            else:
                assert first == {"tick": int(s["tick"][b]), "ego": int(got.first_ego[b]),
                                 "front": int(got.first_front[b]),
                                 "barrier_m": float(got.first_barrier_m[b])}
            assert (got.n_pairs[b] == 0) == (min_b == np.inf)


def test_regional_rewards_equal_the_scalar_rewards(batches):
    for s, refs in batches:
        for name, weights in rewards.REWARDS.items():
            got = om.regional_rewards(s["x"], s["lane"], s["speed"], s["crashed"], weights)
            assert np.array_equal(got, np.stack([r["reward_" + name] for r in refs]))


def test_the_braking_run_equals_the_scalar_run_pair_by_pair():
    # the kernel calls braking_run_margin: its numpy path (every pair runs the longest pair's
    # ticks) equals the scalar run of each pair (which stops at its own)
    rng = np.random.default_rng(3)
    m = 4000
    gap = rng.uniform(-5.0, 80.0, m)
    ve = rng.uniform(0.0, 45.0, m)
    ve = np.where(rng.random(m) < 0.5, np.round(ve), ve) * rng.integers(0, 2, m)
    vf = rng.uniform(0.0, 45.0, m) * rng.integers(0, 2, m)
    share = rng.uniform(-0.2, 1.0, m)
    d0 = rng.choice([invariants.STANDSTILL_GAP_M, invariants.OBSTACLE_PASS_GAP_M], m)
    got = invariants.braking_run_margin(gap, ve, vf, share, d0)
    want = [invariants._run_margin(*a) for a in zip(gap.tolist(), ve.tolist(), vf.tolist(),
                                                     share.tolist(), d0.tolist())]
    assert np.array_equal(got, np.array(want))


def test_ties_take_the_first_pair_and_the_lower_id():
    # two identical closing pairs (0 -> 1, 2 -> 3): the first violation is ego 0's; equal |dx|
    # in the observation (vehicle 1 at +30 m, vehicle 4 at -30 m): the lower id first
    xs, vs = [100.0, 130.0, 200.0, 230.0, 70.0], [30.0, 10.0, 30.0, 10.0, 30.0]
    w = World(spawns=[Spawn(i, True, 0, x, 0.0, v, False) for i, (x, v) in enumerate(zip(xs, vs))])
    ref = _reference(w)
    st = {f: getattr(w, f)[None].copy() for f in FIELDS}
    inv = om.invariant_margins(*(st[f] for f in FIELDS))
    assert ref["monitor"][4]["ego"] == 0 and inv.first_ego[0] == 0 and inv.first_front[0] == 1
    assert inv.min_barrier_m[0] == ref["monitor"][0]
    assert np.array_equal(om.observations(st["x"], st["y"], st["heading"], st["speed"],
                                          st["lane"])[0], ref["obs"])
    assert np.array_equal(om.regional_rewards(st["x"], st["lane"], st["speed"], st["crashed"],
                                              rewards.REWARDS["default"])[0],
                          ref["reward_default"])


def test_one_vehicle_and_no_pairs():
    one = np.array([[100.0]])
    zero = np.zeros((1, 1))
    lane = np.zeros((1, 1), dtype=np.int64)
    obs = om.observations(one, zero, zero, zero + 20.0, lane)
    assert obs.shape == (1, 1, 30) and not obs[0, 0, 6:].any()
    assert om.headways(one, zero, zero, zero + 20.0, lane)[0, 0] == (60.0 - 5.0) / 20.0
    inv = om.invariant_margins(one, zero, zero, zero + 20.0, zero, lane, zero.astype(bool))
    assert inv.n_pairs[0] == 0 and inv.min_barrier_m[0] == np.inf
    assert inv.first_ego[0] == -1


def test_numpy_rounds_as_libm_in_this_process():
    """v2x_mass switches numpy's AVX-512 loops off before numpy loads (`v2x_mass/simd.py`), so
    numpy's float64 transcendentals round as libm (Python's math) on every machine; on an
    AVX-512 machine numpy's own loops differ in the last bit and every batched digest with
    them (found on an AMD EPYC, 2026-12-24)."""
    import math

    from v2x_mass import simd

    assert simd.avx512_dispatched() == []
    x = np.linspace(-50.0, 50.0, 20001)
    pos = np.abs(x) + 0.01
    for f, g, a in ((np.exp, math.exp, x / 10.0), (np.log, math.log, pos), (np.sin, math.sin, x),
                    (np.cos, math.cos, x), (np.tan, math.tan, x), (np.arctan, math.atan, x),
                    (np.arcsin, math.asin, x / 50.0)):
        assert f(a).tolist() == [g(v) for v in a.tolist()], f.__name__
