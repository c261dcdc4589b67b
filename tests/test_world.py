"""Scenario statistics, determinism, metrics on constructed scenes."""

import numpy as np
import pytest

from v2x_mass.simulator import scenario
from v2x_mass.simulator.metrics import headways
from v2x_mass.simulator.runner import EpisodeConfig, run_episode
from v2x_mass.simulator.world import World
from v2x_mass.policy import IdlePolicy, RandomPolicy


def test_same_seed_same_digest_and_different_seeds_differ():
    a = run_episode(5, EpisodeConfig(shield="mass"), RandomPolicy())
    b = run_episode(5, EpisodeConfig(shield="mass"), RandomPolicy())
    c = run_episode(6, EpisodeConfig(shield="mass"), RandomPolicy())
    assert a.digest == b.digest and a.to_dict() == b.to_dict()
    assert c.digest != a.digest


def test_dense_counts_statistics():
    counts, ramp_share = [], []
    for s in range(400):
        sp = scenario.generate("dense", s)
        n = len(sp)
        counts.append(n)
        ramp_share.append(sum(v.on_ramp for v in sp) / n)
        assert all(v.is_cav for v in sp)
        assert all(25 <= v.speed <= 27 for v in sp)
    assert min(counts) == 7 and max(counts) == 11
    assert set(counts) == set(range(7, 12))
    assert 0.5 <= np.mean(ramp_share) <= 0.6      # N // 2 on the main road, the rest on the ramp
    # different seeds give different scenes
    assert len({tuple(round(v.x, 6) for v in scenario.generate("dense", s)) for s in range(50)}) == 50


def test_mixed_traffic_has_hdvs():
    sp = scenario.generate("dense", 3, mixed=True)
    assert any(not v.is_cav for v in sp) and 4 <= sum(v.is_cav for v in sp) <= 6
    m = run_episode(3, EpisodeConfig(shield="mass", mixed=True), IdlePolicy())
    assert m.ticks > 0


def test_unknown_traffic():
    with pytest.raises(scenario.ScenarioError, match="unknown traffic"):
        scenario.generate("jam", 0)


def _scene(xs, ys, speeds, lanes):
    w = World("dense", 0)
    n = len(xs)
    w.n = n
    w.x, w.y = np.array(xs, float), np.array(ys, float)
    w.speed, w.heading = np.array(speeds, float), np.zeros(n)
    w.lane = np.array(lanes)
    w.is_cav = np.ones(n, bool)
    w.cav_ids = list(range(n))
    w.crashed = np.zeros(n, bool)
    w.on_ramp_at_start = np.array([l in (3, 4, 5) for l in lanes])
    return w


def test_known_gap_gives_known_headway():
    w = _scene([100.0, 125.0, 200.0], [0, 0, 10.5], [20.0, 25.0, 10.0], [0, 0, 3])
    h = headways(w)
    assert h[0] == pytest.approx((25.0 - 5.0) / 20.0)
    assert h[1] == pytest.approx((60.0 - 5.0) / 25.0)        # no leader: capped at 60 m
    w2 = _scene([410.0], [4.0], [0.5], [5])
    assert headways(w2)[0] == pytest.approx((10.0 - 5.0) / 1.0)   # obstacle ahead, v < 1 m/s


def test_merge_percent_on_constructed_end_states():
    w = _scene([500.0, 500.0, 380.0, 600.0], [0, 0, 4, 0], [20] * 4, [2, 2, 5, 2])
    w.on_ramp_at_start = np.array([False, True, True, True])
    assert w.merge_percent() == pytest.approx(200 / 3)
    w.on_ramp_at_start[:] = False
    assert w.merge_percent() == 100.0


def test_no_shield_random_policy_collides():
    ms = [run_episode(s, EpisodeConfig(shield="none"), RandomPolicy()) for s in range(20)]
    assert sum(m.collisions for m in ms) > 0
    assert min(m.min_headway_tick_s for m in ms) < 0.5
