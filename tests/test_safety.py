"""The promise: with a shield, no collision and time headway >= 0.5 s at every tick."""

import pytest

from v2x_mass.simulator.runner import EpisodeConfig
from v2x_mass.policy import RandomPolicy

pytestmark = pytest.mark.slow     # real processes or long runs: the full tier only

N_EPISODES = 200


def _assert_invariants(ms):
    """The proven invariants at every tick of every episode, not only the outcome."""
    assert sum(m.barrier_violations for m in ms) == 0
    assert sum(m.gap_violations for m in ms) == 0 and min(m.min_barrier_m for m in ms) >= 0.0
    assert sum(m.announce_mismatches for m in ms) == 0


@pytest.mark.parametrize("shield", ["hss", "mass"])
def test_random_policy_never_breaks_the_promise(shield, episodes):
    ms = episodes(range(10_000, 10_000 + N_EPISODES), EpisodeConfig(shield=shield),
                  RandomPolicy())
    assert sum(m.collisions for m in ms) == 0
    assert min(m.min_headway_tick_s for m in ms) >= 0.5
    _assert_invariants(ms)
    assert all(m.ticks == 300 for m in ms)
    assert all(7 <= m.n_cavs <= 11 for m in ms)


def test_without_shield_the_same_metric_fails(episodes):
    ms = episodes(range(10_000, 10_030), EpisodeConfig(shield="none"), RandomPolicy())
    assert sum(m.collisions for m in ms) > 0
    assert min(m.min_headway_tick_s for m in ms) < 0.5
    assert sum(m.barrier_violations for m in ms) > 0       # the observer sees it


def test_promise_holds_under_channel_faults_with_sensing(episodes):
    from v2x_mass import channel
    spec = channel.parse("drop=0.5,latency=gamma:2:20ms,jitter=10ms,ge=0.05:0.5,"
                         "safe_input:latency=100ms")
    ms = episodes(range(20_000, 20_100), EpisodeConfig(shield="mass", faults=spec),
                  RandomPolicy())
    assert sum(m.collisions for m in ms) == 0
    assert min(m.min_headway_tick_s for m in ms) >= 0.5
    _assert_invariants(ms)
