"""PettingZoo ParallelEnv of the on-ramp merge.

Agents "cav_<id>" (the episode's CAVs). `possible_agents` lists the most a traffic density can
spawn until the first `reset`, then the CAVs of the current episode (7-11 in dense traffic), so
that every possible agent ends each episode terminated or truncated. Actions Discrete(5)
meta-actions; observations Box(30) (spec §4.1), each CAV's from its own knowledge
(`v2x_mass.observation`: what it sensed within `sensing_range` m, plus what it heard over the
channel `faults`, in the fault grammar of `v2x_mass.channel`). Rewards are the
neighbour-averaged rewards of `simulator.rewards`. One `step` = one decision = 3 ticks through
the in-process runner (so shields run exactly as in `v2x-mass simulate`). At episode end every
agent's info holds `"episode"`: the episode metrics with the JSON keys of `simulate`.
"""

from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from v2x_mass.config import parse_faults
from v2x_mass import channel as chan
from v2x_mass.control import N_ACTIONS
from v2x_mass.observation import OBS_SIZE, PERCEPTION_M

from . import rewards
from .runner import Episode, EpisodeConfig, ConfigError
from .scenario import TRAFFIC

MAX_CAVS = {k: hi_c + hi_h for k, ((_, hi_c), (_, hi_h)) in TRAFFIC.items()}


class MergeParallelEnv(ParallelEnv):
    metadata = {"name": "v2x_mass_merge_v0", "render_modes": ["rgb_array"]}

    def __init__(self, traffic: str = "dense", shield: str = "none", reward: str = "default",
                 seed: int = 0, mixed: bool = False, render_mode: str | None = None,
                 sensing_range: float = PERCEPTION_M, faults: str | chan.FaultSpec = "",
                 profile: str = "provable", invariants: bool = True):
        if traffic not in TRAFFIC:
            raise ConfigError(f"unknown traffic {traffic!r}")
        if reward not in rewards.REWARDS:
            raise ConfigError(f"unknown reward {reward!r}; choose one of {', '.join(rewards.REWARDS)}")
        if not sensing_range >= 0:
            raise ConfigError(f"sensing_range must be >= 0 m, got {sensing_range}")
        if isinstance(faults, str):
            try:
                faults = parse_faults(faults)
            except chan.FaultSpecError as e:
                raise ConfigError(f"bad faults: {e}") from None
        self.config = EpisodeConfig(traffic=traffic, shield=shield, mixed=mixed, faults=faults,
                                    sensing_range=float(sensing_range), profile=profile)
        Episode(seed, self.config)  # validates the shield name early
        self.invariants = invariants     # the per-tick barrier metrics (off: faster training)
        self.weights = rewards.REWARDS[reward]
        self.next_seed = seed
        self.render_mode = render_mode
        self.possible_agents = [f"cav_{i}" for i in range(MAX_CAVS[traffic])]
        self.agents: list[str] = []
        self.episode: Episode | None = None
        self._renderer = None

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent):
        return spaces.Box(-np.inf, np.inf, shape=(OBS_SIZE,), dtype=np.float32)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent):
        return spaces.Discrete(N_ACTIONS)

    def _obs(self) -> dict:
        obs = self.episode.observations()
        return {f"cav_{i}": obs[k] for k, i in enumerate(self.episode.world.cav_ids)}

    def reset(self, seed=None, options=None):
        if seed is not None:
            self.next_seed = int(seed)
        self.episode = Episode(self.next_seed, self.config, invariants=self.invariants)
        self.next_seed += 1
        self.agents = [f"cav_{i}" for i in self.episode.world.cav_ids]
        self.possible_agents = list(self.agents)
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions):
        ep = self.episode
        ids = ep.world.cav_ids
        ep.step_decision({i: int(actions.get(f"cav_{i}", 1)) for i in ids})
        obs = self._obs()
        r = rewards.regional_rewards(ep.world, self.weights)
        rew = {f"cav_{i}": r[i] for i in ids}
        crashed = ep.world.any_cav_crashed
        truncated = ep.done and not crashed
        term = {a: crashed for a in self.agents}
        trunc = {a: truncated for a in self.agents}
        infos = {a: {} for a in self.agents}
        if ep.done:
            m = ep.finish().to_dict()
            for a in self.agents:
                infos[a]["episode"] = m
            self.agents = []
        return obs, rew, term, trunc, infos

    def render(self):
        if self.render_mode != "rgb_array" or self.episode is None:
            return None
        if self._renderer is None:
            from .render import Renderer
            self._renderer = Renderer()
        return self._renderer.frame(self.episode.world, self.episode.cores)

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None


def make_env(traffic: str = "dense", shield: str = "none", reward: str = "default", seed: int = 0,
             **kwargs) -> MergeParallelEnv:
    return MergeParallelEnv(traffic=traffic, shield=shield, reward=reward, seed=seed, **kwargs)
