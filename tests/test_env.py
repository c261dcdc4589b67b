"""The PettingZoo ParallelEnv."""

import numpy as np
from pettingzoo.test import parallel_api_test

from v2x_mass import simulator
from v2x_mass.simulator.rewards import REWARDS, local_reward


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
                       "unexplained_violations", "announce_mismatches", "team_reward",
                       "misbehaviour_reports", "misbehaviour_by_reason"}
    assert ep["collisions"] == 0 and ep["seed"] == 4
    assert ep["team_reward"] is None      # filled only by evaluations that ask for it
    assert ep["barrier_violations"] == 0 and ep["announce_mismatches"] == 0
    assert ep["misbehaviour_reports"] == 0 and ep["misbehaviour_by_reason"] == {}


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


def test_v2v_only_awareness_with_every_state_lost_sees_only_itself():
    """No sensing and every State dropped: each CAV's observation holds itself and nothing
    else (rows 1-4 all zero), at every step, while the ego row follows its own motion."""
    env = simulator.make_env(traffic="dense", shield="mass", sensing_range=0,
                             faults="state:drop=1", seed=7)
    obs, _ = env.reset()
    steps, moved = 0, False
    first = {a: o[1] for a, o in obs.items()}
    while env.agents:
        for a, o in obs.items():
            rows = o.reshape(5, 6)
            assert rows[0, 0] == 1.0, (a, steps)
            assert not rows[1:].any(), (a, steps, rows)
            moved |= o[1] != first[a]
        obs, *_ = env.step({a: 3 for a in env.agents})
        steps += 1
    assert steps >= 10 and moved


def test_sensing_and_faults_reach_the_policy_inputs():
    """The same scene under V2V-only awareness with half the States lost: the policy inputs
    differ from those with sensing on, and a vehicle heard of only by an old State appears
    aged by the shield's worst-case prediction."""
    from v2x_mass import observation
    from v2x_mass.vehicle import predict_worst_front, predict_worst_rear
    on = simulator.make_env(traffic="dense", shield="mass", seed=11)
    off = simulator.make_env(traffic="dense", shield="mass", sensing_range=0, faults="drop=0.5",
                             seed=11)
    o_on, _ = on.reset()
    o_off, _ = off.reset()
    differs = aged = 0
    for _ in range(30):
        ep = off.episode
        for i in ep.world.cav_ids:
            core = ep.cores[i]
            known = core._knowledge()
            old = [o for o in known.values() if o.age_ticks]
            if old:
                aged += 1
                pred = [(predict_worst_front if o.x > core.own.x else predict_worst_rear)(
                    o, o.age_ticks) for o in known.values() if o.age_ticks]
                fresh = [o for o in known.values() if not o.age_ticks]
                assert np.array_equal(o_off[f"cav_{i}"],
                                      observation.observe(core.own, fresh + pred))
            differs += not np.array_equal(o_on[f"cav_{i}"], o_off[f"cav_{i}"])
        acts = {a: 1 for a in on.agents}
        if not on.agents or not off.agents:
            break
        o_on, *_ = on.step(acts)
        o_off, *_ = off.step({a: 1 for a in off.agents})
    assert differs > 0 and aged > 0
