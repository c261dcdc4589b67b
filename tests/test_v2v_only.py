"""V2V-only awareness (`--sensing-range 0`) on a perfect channel: every CAV knows the others
only from their States, and the shield must still keep the braking barrier at every tick
(issue #31: a core that ignored the current tick's States collided here, unseen elsewhere)."""

import pytest

from v2x_mass.simulator.runner import EpisodeConfig, run_episode
from v2x_mass import channel
from v2x_mass.policy import make_policy


@pytest.mark.parametrize("shield,seed", [("mass", 0), ("mass", 1), ("hss", 2)])
def test_v2v_only_on_a_perfect_channel_keeps_the_barrier(shield, seed):
    m = run_episode(seed, EpisodeConfig("dense", shield, False, channel.FaultSpec(), 0.0),
                    make_policy("random"))
    assert m.collisions == 0
    assert m.barrier_violations == 0 and m.min_barrier_m >= 0.0
    assert m.min_headway_tick_s >= 0.5
    assert m.misbehaviour_reports == 0
