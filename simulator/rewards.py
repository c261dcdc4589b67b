"""Rewards (spec §4.3-4.5, paper §III-C), per CAV after each decision, averaged over neighbours.

    r_s = clip((v - 10) / 20, 0, 1)
    r_m = -exp(-(x - 420)^2 / 1000) on the merge lane, else 0
    c_h = ln(d / (0.5 v)) (default) or -ln(d / (0.5 v)) (custom), 0 if v = 0
    r   = -w_c crashed + w_s r_s + w_m r_m + w_h min(c_h, 0)

d: centre-to-centre x distance to the nearest vehicle ahead on the same lane or the next lane (not
on the merge lane), capped at 60 m, obstacles ignored. Weights: default (w_c 200, w_s 1, w_h 4,
w_m 4); custom (w_c 200, w_s 4, w_h 1, w_m 8). Deviation stated: the paper says the custom reward
"ignores collision penalties", the reference code keeps w_c = 200 and so do we; with a shield
there are no collisions, so the term is inert. Each CAV's reward is the mean over itself and the
CAVs directly in front of and behind it on its own path and the side path (reference
`regionalR`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from v2x_mass import roadmap
from v2x_mass.shield import TAU_S

from .metrics import gaps_ahead_m


@dataclass(frozen=True)
class RewardWeights:
    collision: float
    speed: float
    headway: float
    merge: float
    headway_sign: float        # +1 default, -1 custom


REWARDS = {
    "default": RewardWeights(200.0, 1.0, 4.0, 4.0, +1.0),
    "custom": RewardWeights(200.0, 4.0, 1.0, 8.0, -1.0),
}
_SIDE_PATHS = {0: (4, 5), 1: (5,), 4: (0, 1), 5: (1,)}   # zone-local lane ids


def local_reward(w: RewardWeights, speed: float, x: float, lane: int, headway_m: float,
                 crashed: bool) -> float:
    """One CAV's own reward."""
    r_s = min(max((speed - 10.0) / 20.0, 0.0), 1.0)
    r_m = (-math.exp(-((roadmap.local_x(lane, x) - roadmap.OBSTACLE_X_M) ** 2) / 1000.0)
           if roadmap.is_merge_lane(lane) else 0.0)
    c_h = w.headway_sign * math.log(headway_m / (TAU_S * speed)) if speed > 0 else 0.0
    return -w.collision * float(crashed) + w.speed * r_s + w.merge * r_m + w.headway * min(c_h, 0.0)


def headway_distances(world) -> np.ndarray:
    """The reward's headway distance d [m] of every vehicle (the metrics' gap, obstacle
    ignored)."""
    return gaps_ahead_m(world.x, world.y, world.lane, np.arange(world.n), None)


def neighbours(world, i: int) -> list[int]:
    """i and the CAVs directly ahead/behind on its own path and on its side path."""
    x, lane = world.x, world.lane
    zone, li = divmod(int(lane[i]), roadmap.LANES_PER_ZONE)
    own = {0, 1, 2} if li in (0, 1, 2) else {3, 4, 5}
    side: tuple[int, ...] = ()
    if li == 0 and x[i] - roadmap.zone_offset_m(zone) > 220.0 or li != 0:
        side = _SIDE_PATHS.get(li, ())
    out = [i]
    for local_lanes in (own, set(side)):
        lanes = {roadmap.lane_id(zone, l) for l in local_lanes}
        if not lanes:
            continue
        cands = [j for j in world.cav_ids if j != i and int(lane[j]) in lanes]
        ahead = [j for j in cands if x[j] > x[i]]
        behind = [j for j in cands if x[j] <= x[i]]
        if ahead:
            out.append(min(ahead, key=lambda j: x[j]))
        if behind:
            out.append(max(behind, key=lambda j: x[j]))
    return out


def regional_rewards(world, weights: RewardWeights) -> dict[int, float]:
    """Each CAV's neighbour-averaged reward after a decision."""
    d = headway_distances(world)
    local = {i: local_reward(weights, float(world.speed[i]), float(world.x[i]), int(world.lane[i]),
                             float(d[i]), bool(world.crashed[i])) for i in world.cav_ids}
    return {i: float(np.mean([local[j] for j in neighbours(world, i)])) for i in world.cav_ids}
