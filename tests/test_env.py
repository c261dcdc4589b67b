"""The PettingZoo ParallelEnv."""

import numpy as np
from pettingzoo.test import parallel_api_test

import simulator
from simulator.rewards import REWARDS, local_reward


def test_parallel_api():
    import warnings
    with warnings.catch_warnings(record=True) as seen:
        warnings.simplefilter("always")
        parallel_api_test(simulator.make_env(traffic="dense", shield="mass", seed=0),
                          num_cycles=150)
    assert not [w for w in seen if "possible_agents" in str(w.message)]


def test_episode_info_and_spaces():
    env = simulator.make_env(traffic="dense", shield="hss", reward="custom", seed=4)
    obs, _ = env.reset()
    assert 7 <= len(env.agents) <= 11
    assert all(o.shape == (30,) for o in obs.values())
    steps = 0
    while env.agents:
        obs, rew, term, trunc, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        steps += 1
    assert steps == 100
    ep = next(iter(infos.values()))["episode"]
    assert set(ep) == {"seed", "n_cavs", "n_ramp_cavs", "collisions", "min_headway_s",
                       "min_headway_tick_s", "mean_speed_mps", "merge_percent", "ticks", "digest",
                       "min_barrier_m", "min_gap_margin_m", "barrier_violations", "gap_violations",
                       "unexplained_violations", "announce_mismatches"}
    assert ep["collisions"] == 0 and ep["seed"] == 4
    assert ep["barrier_violations"] == 0 and ep["announce_mismatches"] == 0


def test_reward_against_hand_computed_values():
    d = REWARDS["default"]
    # v = 25, d = 10 m: c_h = ln(10 / 12.5) < 0; not on the merge lane
    assert local_reward(d, 25.0, 300.0, 0, 10.0, False) == \
        np.float64(0.75 + 4 * np.log(10 / 12.5)).item()
    c = REWARDS["custom"]
    # custom: -ln(d / (0.5 v)) penalises large gaps; merge lane at x = 400: r_m = -exp(-0.4)
    assert abs(local_reward(c, 20.0, 400.0, 5, 60.0, False)
               - (4 * 0.5 + 8 * -np.exp(-0.4) + 1 * -np.log(6.0))) < 1e-12
    assert local_reward(d, 0.0, 0.0, 0, 60.0, True) == -200.0
