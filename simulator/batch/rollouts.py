"""Training rollouts of a whole update at once: the jobs of `simulator.mappo.rollout`, batched.

Each job's episode runs as one row of a batched `Group` (no invariants, as training's
`make_env(invariants=False)`); per decision each episode's CAVs act through
`simulator.acting.act` on that episode's own (n, 30) block with the job's own Generator, as the
scalar rollout does, so each job's buffer and episode info are the scalar rollout's, bit for bit
(`tests/test_batch.py`).
"""

from __future__ import annotations


import msgspec
import numpy as np

from v2x_mass.config import EpisodeConfig

from ..acting import Buffer, act
from ..rewards import REWARDS
from ..world import World
from .episodes import Group, unsupported


def episode_config(c) -> EpisodeConfig:
    """The EpisodeConfig of a TrainConfig's training episodes (dense traffic)."""
    return EpisodeConfig(traffic="dense", shield=c.shield, faults=c.faults,
                         sensing_range=c.sensing_range, profile=c.profile)


def supported(c) -> bool:
    """Whether a TrainConfig's rollouts can run batched."""
    return unsupported(episode_config(c)) is None


def rollouts(jobs: list) -> list[tuple[dict, dict]]:
    """The (buffer, episode info) of each `mappo.rollout` job, in the jobs' order. Jobs may
    come from several runs (their own nets, controllers and seeds) whose episodes differ only
    in the shield ("hss" or "mass") and the reward."""
    configs = [episode_config(j[0]) for j in jobs]
    base = configs[0]
    if any(msgspec.structs.replace(cf, shield=base.shield) != base for cf in configs):
        raise ValueError("batched rollouts: the jobs' episodes differ in more than the shield")
    seeds = [j[3] for j in jobs]
    rngs = [np.random.default_rng(j[4]) for j in jobs]
    g = Group(seeds, base, [World("dense", s, False) for s in seeds], None, invariants=False,
              shields=[cf.shield for cf in configs])
    weights = [REWARDS[j[0].reward] for j in jobs]
    bufs = [Buffer() for _ in jobs]
    infos: list = [None] * len(jobs)
    while len(g.seeds):
        obs = g.observations()
        acts = np.ones(g.x.shape, dtype=np.int64)
        steps = []
        for k, e in enumerate(g.index.tolist()):
            o = obs[k, :g.counts[k]]
            c, actor, critic = jobs[e][:3]
            step = act(actor, critic, o, rngs[e])
            acts[k, :len(o)] = step[1]
            steps.append((e, o, step))
        rewards, ended = g.step_decision(acts, weights)
        for e, o, step in steps:
            bufs[e].record(o, step, rewards[e], jobs[e][0].reward_scale, e in ended)
            if e in ended:
                infos[e] = dict(ended[e].to_dict(), reward=bufs[e].team_reward)
    return list(zip(bufs, infos))
