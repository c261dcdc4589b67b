"""A vectorised merge environment for users who bring their own learner: `num_envs` dense merges
stepped as one batch (`episodes.Group`), in the Gymnasium vector convention.

Arrays have a row per environment and a column per CAV slot (`max_cavs`: the most CAVs a
traffic density spawns; an episode with fewer leaves its last slots empty, `infos["present"]`):
observations (num_envs, max_cavs, 30) float32, actions (num_envs, max_cavs) meta-actions,
rewards (num_envs, max_cavs) (each CAV's neighbour-averaged reward, 0 in empty slots),
terminations (a CAV crashed) and truncations (300 ticks) (num_envs,). An environment whose
episode ended is reset in the same step (the returned observation is its new episode's;
`infos["final_observation"]` and `infos["episode"]` (the metrics of `simulate`) hold the ended
one's). Environment k's episodes have seeds seed + k, seed + k + num_envs, ...

Each environment's observations, rewards and flags equal `MergeParallelEnv`'s for the same seed
and actions (`tests/test_batch.py`). It runs what the batched simulator runs
(`episodes.unsupported`).
"""

from __future__ import annotations

import numpy as np
from gymnasium import spaces

from v2x_mass.control import N_ACTIONS
from v2x_mass.observation import OBS_SIZE, PERCEPTION_M

from .. import rewards
from ..env import MAX_CAVS
from ..runner import ConfigError, EpisodeConfig
from ..world import World
from .episodes import Group, unsupported


class MergeVectorEnv:
    """`num_envs` on-ramp merges as arrays (module docstring)."""

    metadata = {"name": "v2x_mass_merge_vector_v0", "autoreset_mode": "same-step"}

    def __init__(self, num_envs: int = 8, traffic: str = "dense", shield: str = "mass",
                 reward: str = "default", seed: int = 0, sensing_range: float = PERCEPTION_M,
                 invariants: bool = False, profile: str = "provable"):
        if num_envs < 1:
            raise ConfigError(f"num_envs must be >= 1, got {num_envs}")
        if reward not in rewards.REWARDS:
            raise ConfigError(f"unknown reward {reward!r}; choose one of "
                              f"{', '.join(rewards.REWARDS)}")
        self.config = EpisodeConfig(traffic=traffic, shield=shield,
                                    sensing_range=float(sensing_range), profile=profile)
        why = unsupported(self.config)
        if why is not None:
            raise ConfigError(f"the vector environment does not run {why}")
        self.num_envs = num_envs
        self.max_cavs = MAX_CAVS[traffic]
        self.weights = rewards.REWARDS[reward]
        self.invariants = invariants
        self.next_seed = seed
        self.single_observation_space = spaces.Box(-np.inf, np.inf, (self.max_cavs, OBS_SIZE),
                                                   np.float32)
        self.single_action_space = spaces.MultiDiscrete([N_ACTIONS] * self.max_cavs)
        self.observation_space = spaces.Box(-np.inf, np.inf,
                                            (num_envs, self.max_cavs, OBS_SIZE), np.float32)
        self.action_space = spaces.MultiDiscrete(np.full((num_envs, self.max_cavs), N_ACTIONS))
        self.group: Group | None = None
        self._seeds: list[int] = []

    def _seed_of(self, k: int, episode: int) -> int:
        return self.base_seed + k + episode * self.num_envs

    def reset(self, seed: int | None = None, options=None):
        """Every environment's first episode: (observations, {"present": (num_envs,
        max_cavs) bool})."""
        if seed is not None:
            self.next_seed = int(seed)
        self.base_seed = self.next_seed
        self.next_seed += self.num_envs
        self.episode_no = [0] * self.num_envs
        seeds = [self._seed_of(k, 0) for k in range(self.num_envs)]
        self.group = Group(seeds, self.config, [World(self.config.traffic, s) for s in seeds],
                           None, self.invariants, pad_to=self.max_cavs)
        self.group.index = np.arange(self.num_envs)
        return self._obs(), {"present": self.group.present.copy()}

    def _obs(self) -> np.ndarray:
        obs = self.group.observations()
        return np.where(self.group.present[:, :, None], obs, np.float32(0.0))

    def step(self, actions):
        """One decision of every environment: (observations, rewards, terminations,
        truncations, infos)."""
        if self.group is None:
            raise RuntimeError("call reset() before step()")
        g = self.group
        acts = np.asarray(actions, dtype=np.int64).reshape(self.num_envs, self.max_cavs)
        if ((acts < 0) | (acts >= N_ACTIONS)).any():
            raise ValueError(f"meta-actions are 0..{N_ACTIONS - 1}")
        acts = np.where(g.present, acts, 1)
        per_env, ended = g.step_decision(acts, self.weights, compact=False)
        rew = np.zeros((self.num_envs, self.max_cavs))
        for k, r in per_env.items():
            rew[k, :len(r)] = r
        term = np.zeros(self.num_envs, dtype=bool)
        trunc = np.zeros(self.num_envs, dtype=bool)
        infos: dict = {"episode": [None] * self.num_envs}
        if ended:
            infos["final_observation"] = self._obs()
            for k, m in ended.items():
                term[k] = m.collisions > 0
                trunc[k] = not term[k]
                infos["episode"][k] = m.to_dict()
                self.episode_no[k] += 1
                seed = self._seed_of(k, self.episode_no[k])
                g.replace(k, seed, World(self.config.traffic, seed), k)
        infos["present"] = g.present.copy()
        return self._obs(), rew, term, trunc, infos

    def close(self) -> None:
        self.group = None


def make_vector_env(num_envs: int = 8, **kwargs) -> MergeVectorEnv:
    """`MergeVectorEnv(num_envs, **kwargs)` (the arguments of `make_env`, batched)."""
    return MergeVectorEnv(num_envs=num_envs, **kwargs)
