"""The batched simulator equals the scalar runner, episode by episode, bit for bit.

Every EpisodeMetrics field (digest, collisions, headways, speeds, merging, the ground-truth
invariants, the team reward) of `simulator.batch.episodes.run` must equal `run_episode`'s for
the same seed and configuration. The fast tier runs a few seeds per case, the slow tier 16 more
per (shield, policy) case; `v2x-mass bench batch` runs 200.
"""

from __future__ import annotations

import pytest

from v2x_mass.policy import make_policy
from v2x_mass.simulator.batch import episodes as batch
from v2x_mass.simulator.rewards import REWARDS
from v2x_mass.simulator.runner import EpisodeConfig, run_episode

CASES = [(shield, policy) for shield in ("none", "hss", "mass") for policy in ("random", "rule")]
PAPER_CASES = [(shield, policy) for shield in ("hss", "mass") for policy in ("random", "rule")]


def _scalar(seeds, config, policy, reward=None):
    return [run_episode(s, config, make_policy(policy), reward=reward).to_dict() for s in seeds]


def _batched(seeds, config, policy, batch_size, reward=None):
    return [m.to_dict() for m in batch.run(seeds, config, make_policy(policy), batch_size,
                                           reward=reward)]


def _assert_same(scalar, batched):
    assert len(scalar) == len(batched)
    for s, b in zip(scalar, batched):
        diff = {k: (s[k], b[k]) for k in s if s[k] != b[k]}
        assert not diff, f"seed {s['seed']}: {diff}"


@pytest.mark.parametrize("shield,policy", CASES)
def test_batched_equals_scalar(shield, policy):
    seeds = list(range(6))
    config = EpisodeConfig(shield=shield)
    _assert_same(_scalar(seeds, config, policy), _batched(seeds, config, policy, 4))


@pytest.mark.parametrize("shield,policy", PAPER_CASES)
def test_batched_paper_profile_equals_scalar(shield, policy):
    """The paper-time shields (`simulator.batch.paper`): slots, constrain_adj and its
    hysteresis, the parents' applied inputs and g after the step, the permission's abort."""
    seeds = list(range(3))
    config = EpisodeConfig(shield=shield, profile="paper")
    _assert_same(_scalar(seeds, config, policy), _batched(seeds, config, policy, 4))


def test_batched_paper_profile_switches_and_trained_policy():
    """The switches (no standstill trap, every tick shielded) and the bundled trained actor."""
    config = EpisodeConfig(shield="mass", profile="paper:standstill-trap=off,unshielded-ticks=0")
    _assert_same(_scalar([11, 12], config, "random"), _batched([11, 12], config, "random", 2))
    config = EpisodeConfig(shield="mass", profile="paper")
    _assert_same(_scalar([13, 14], config, "best"), _batched([13, 14], config, "best", 2))


def test_batched_team_reward_and_v2v_only_sensing():
    """The reward an evaluation counts, and sensing off (V2V-only awareness: the same
    knowledge on a perfect channel)."""
    seeds = [3, 4, 5]
    config = EpisodeConfig(shield="mass", sensing_range=0.0)
    w = REWARDS["custom"]
    _assert_same(_scalar(seeds, config, "random", w), _batched(seeds, config, "random", 8, w))


def test_batched_trained_policy():
    """A trained actor (the bundled best), greedy."""
    seeds = [7, 8, 9, 10]
    config = EpisodeConfig(shield="mass")
    _assert_same(_scalar(seeds, config, "best"), _batched(seeds, config, "best", 4))


@pytest.mark.parametrize("profile", ["provable", "paper"])
def test_batched_rollouts_equal_the_scalar_rollouts(profile):
    """One update's training rollouts: every buffer array and the episode info."""
    import numpy as np
    import torch

    from v2x_mass.simulator.batch.rollouts import rollouts
    from v2x_mass.simulator.mappo import TrainConfig, _layers, build_nets, rollout

    c = TrainConfig(controller="marl-mass", seed=3, episodes=4, profile=profile)
    torch.manual_seed(3)
    actor, critic = build_nets(c.hidden)
    jobs = [(c, _layers(actor), _layers(critic), 3_000_009 + k, [3, 0, k, 0xA11])
            for k in range(3)]
    for (sb, si), (bb, bi) in zip([rollout(j) for j in jobs], rollouts(jobs)):
        assert si == bi
        for key in sb:
            assert len(sb[key]) == len(bb[key])
            for a, b in zip(sb[key], bb[key]):
                assert np.array_equal(np.asarray(a), np.asarray(b)), key


def test_unsupported_configurations_say_why():
    assert batch.unsupported(EpisodeConfig()) is None
    assert "faults" in batch.unsupported(EpisodeConfig(faults="drop=0.1"))
    assert batch.unsupported(EpisodeConfig(profile="paper")) is None
    assert "sensing range" in batch.unsupported(EpisodeConfig(profile="paper", sensing_range=100.0))
    assert "shield" in batch.unsupported(EpisodeConfig(shield="cs"))
    assert "mixed" in batch.unsupported(EpisodeConfig(mixed=True))
    with pytest.raises(ValueError, match="cannot run batched"):
        batch.run([0], EpisodeConfig(faults="drop=0.1"), make_policy("random"), 4)
    from v2x_mass.simulator.batch.vector_env import MergeVectorEnv
    from v2x_mass.simulator.runner import ConfigError
    for bad in (dict(num_envs=0), dict(shield="cs"), dict(reward="nope")):
        with pytest.raises(ConfigError):
            MergeVectorEnv(**bad)
    env = MergeVectorEnv(2)
    with pytest.raises(RuntimeError, match="reset"):
        env.step([[1] * env.max_cavs] * 2)
    env.reset()
    with pytest.raises(ValueError, match="meta-actions"):
        env.step([[7] * env.max_cavs] * 2)


@pytest.mark.slow
@pytest.mark.parametrize("profile,shield,policy", [("provable", *c) for c in CASES]
                         + [("paper", *c) for c in PAPER_CASES])
def test_batched_equals_scalar_16_seeds(profile, shield, policy):
    """(The issue's 200 seeds per case: `v2x-mass bench batch`, docs/results/batch.md.)"""
    seeds = list(range(1000, 1016))
    config = EpisodeConfig(shield=shield, profile=profile)
    _assert_same(_scalar(seeds, config, policy), _batched(seeds, config, policy, 32))


def test_lockstep_training_equals_separate_runs(tmp_path):
    """Two runs (MARL-MASS seed 0, MARL-HSS seed 1) trained in lockstep, their rollouts and
    evaluations in shared batches, end with the same weights, metrics and evaluation rows as
    each trained alone on the scalar path; so do they dealt over two processes (`train
    --workers 2`), whose starts and updates come back to the caller."""
    import csv

    import numpy as np

    from v2x_mass.simulator.mappo import TrainConfig, load_checkpoint, train, train_lockstep

    configs = [TrainConfig(controller="marl-mass", seed=0, episodes=4, eval_every=4,
                           eval_episodes=2),
               TrainConfig(controller="marl-hss", seed=1, episodes=4, eval_every=4,
                           eval_episodes=2)]
    for c in configs:
        train(c, tmp_path / f"alone-{c.controller}", batch=1)
    train_lockstep([(c, tmp_path / f"lock-{c.controller}") for c in configs], batch=8)
    events = []
    train_lockstep([(c, tmp_path / f"split-{c.controller}") for c in configs], batch=8,
                   workers=2, on_start=lambda k, done: events.append(("start", k, done)),
                   progress=lambda k, done, row: events.append(("update", k, done)))
    assert sorted(events) == [("start", 0, 0), ("start", 1, 0), ("update", 0, 4),
                              ("update", 1, 4)]

    def rows(path, drop=("wall_s",)):
        with path.open(newline="") as f:
            return [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(f)]
    for c, how in [(c, how) for c in configs for how in ("lock", "split")]:
        a, b = tmp_path / f"alone-{c.controller}", tmp_path / f"{how}-{c.controller}"
        assert rows(a / "metrics.csv") == rows(b / "metrics.csv")
        assert rows(a / "eval.csv") == rows(b / "eval.csv")
        ca, cb = load_checkpoint(a / "checkpoint.pt"), load_checkpoint(b / "checkpoint.pt")
        for k in ca["actor"]:
            assert np.array_equal(ca["actor"][k].numpy(), cb["actor"][k].numpy())
        assert (a / "actor-best.npz").read_bytes() == (b / "actor-best.npz").read_bytes()


def test_action_sampling_draws_what_generator_choice_draws():
    """`acting.sample` replaced one `Generator.choice` per CAV: the same actions from the same
    stream, peaked and flat distributions alike (so runs resume and reproduce as before)."""
    import numpy as np

    from v2x_mass.simulator.acting import sample
    rng = np.random.default_rng(1)
    a_rng, b_rng = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(500):
        n = int(rng.integers(1, 12))
        z = rng.normal(size=(n, 5)) * rng.uniform(0, 30)
        p = np.exp(z - z.max(axis=1, keepdims=True))
        p /= p.sum(axis=1, keepdims=True)
        want = [a_rng.choice(5, p=row) for row in p]
        assert sample(p, b_rng).tolist() == want


@pytest.mark.parametrize("profile", ["provable", "paper"])
def test_the_vector_env_steps_each_environment_as_the_parallel_env(profile):
    """`MergeVectorEnv`: environment k's observations, rewards and end flags equal
    `MergeParallelEnv`'s for the same seeds and actions, through an episode's end and the
    same-step reset into its next one."""
    import numpy as np

    from v2x_mass.simulator.batch.vector_env import MergeVectorEnv
    from v2x_mass.simulator.env import MergeParallelEnv

    n_env, seed = 3, 40
    vec = MergeVectorEnv(n_env, shield="mass", reward="custom", seed=seed, profile=profile)
    obs, info = vec.reset()
    envs = [MergeParallelEnv(shield="mass", reward="custom", seed=seed + k,
                             invariants=False, profile=profile) for k in range(n_env)]
    par = [e.reset()[0] for e in envs]
    rng = np.random.default_rng(0)
    restarted = 0
    for _ in range(130):                    # > one 100-decision episode: every env restarts
        acts = rng.integers(0, 5, size=(n_env, vec.max_cavs))
        for k, e in enumerate(envs):
            for i, a in enumerate(e.agents):
                assert np.array_equal(obs[k, i], par[k][a])
            assert info["present"][k].sum() == len(e.agents)
        obs, rew, term, trunc, info = vec.step(acts)
        for k, e in enumerate(envs):
            agents = list(e.agents)
            p_obs, p_rew, p_term, p_trunc, p_info = e.step(
                {a: int(acts[k, i]) for i, a in enumerate(agents)})
            assert [rew[k, i] for i in range(len(agents))] == [p_rew[a] for a in agents]
            ended = not e.agents
            assert bool(term[k]) == (ended and p_term[agents[0]])
            assert bool(trunc[k]) == (ended and p_trunc[agents[0]])
            if ended:
                assert info["episode"][k] == p_info[agents[0]]["episode"]
                restarted += 1
                assert vec.group.seeds[k] == seed + k + n_env * vec.episode_no[k]
                p_obs = e.reset(seed=int(vec.group.seeds[k]))[0]
            par[k] = p_obs
    assert restarted >= n_env
