"""One decision of a training rollout: the actor's sampled actions and the critic's values for
one episode's CAVs, and the rollout buffer they go into.

The scalar rollout (`simulator.mappo.rollout`) and the batched one
(`simulator.batch.rollouts`) both act through `act` and record through `Buffer.record`, so
their buffers are the same, bit for bit: numpy float64 forward passes on the episode's own
(n, 30) block, one sample per CAV in id order from the job's Generator.
"""

from __future__ import annotations

import numpy as np



def critic_input(obs: np.ndarray) -> np.ndarray:
    """(n, 90): own obs, mean and max over the episode's CAVs (permutation invariant)."""
    mean = np.repeat(obs.mean(axis=0, keepdims=True), len(obs), axis=0)
    mx = np.repeat(obs.max(axis=0, keepdims=True), len(obs), axis=0)
    return np.concatenate([obs, mean, mx], axis=1).astype(np.float32)


def forward(layers, x: np.ndarray) -> np.ndarray:
    """The MLP (ReLU between layers) on a batch, in float64 numpy."""
    h = np.asarray(x, dtype=np.float64)
    for k, (w, b) in enumerate(layers):
        h = h @ w + b
        if k < len(layers) - 1:
            h = np.maximum(h, 0.0)
    return h


def act(actor, critic, obs: np.ndarray, rng: np.random.Generator) -> tuple:
    """(critic input, actions, their log-probabilities, values) for one episode's (n, 30)
    observations."""
    co = critic_input(obs)
    logits = forward(actor, obs)
    val = forward(critic, co)[:, 0]
    p = np.exp(logits - logits.max(axis=1, keepdims=True))
    p /= p.sum(axis=1, keepdims=True)
    acts = sample(p, rng)
    return co, acts, np.log(p[np.arange(len(acts)), acts]), val


def sample(p: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One action per row of the (n, N_ACTIONS) probabilities `p`: the same draws as
    `[rng.choice(N_ACTIONS, p=row) for row in p]` (one uniform each, in row order, against the
    row's normalised cumulative sum; `tests/test_learning.py` checks it), in one pass."""
    cdf = np.cumsum(p, axis=1)
    cdf /= cdf[:, -1:]
    return (cdf <= rng.random(len(p))[:, None]).sum(axis=1)


class Buffer(dict):
    """One episode's rollout: per decision obs, cobs, act, logp, rew (scaled), val, done; and
    its team reward (the sum over decisions of the CAVs' mean reward)."""

    def __init__(self):
        super().__init__(obs=[], cobs=[], act=[], logp=[], rew=[], val=[], done=[])
        self.team_reward = 0.0

    def record(self, obs, step: tuple, rewards: np.ndarray, reward_scale: float,
               done: bool) -> None:
        co, acts, logp, val = step
        self["obs"].append(obs)
        self["cobs"].append(co)
        self["act"].append(acts)
        self["logp"].append(logp)
        self.team_reward += float(rewards.mean())
        self["rew"].append(rewards / reward_scale)
        self["val"].append(val)
        self["done"].append(done)
