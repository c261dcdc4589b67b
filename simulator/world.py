"""The world: every vehicle's true state, physics, lane membership, collisions and sensing.

The world is driven per tick by external (acceleration, steering) commands for the CAVs
(DESIGN §3); HDVs (mixed traffic) are driven by the world's own IDM model. After all vehicles
moved, every pair and the obstacle are checked for collision with exact rotated rectangles
(L x W = 5 m x 2 m; the reference shrinks them to 0.9 L x 0.9 W, we do not). Colliding vehicles
are marked crashed and take the slower speed; a crashed vehicle then steers 0 and brakes with
a = -v (reference behaviour).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass

import numpy as np

from v2x_mass import control, roadmap
from v2x_mass.dynamics import (A_MAX_MPS2, A_MIN_MPS2, DT_S, LENGTH_M, MAX_STEERING_RAD, WIDTH_M,
                               bicycle_step, slip_angle)
from v2x_mass.geometry import pairs_within_x, rectangles_overlap
from v2x_mass.messages import Observed
from v2x_mass.observation import PERCEPTION_M
from v2x_mass.vehicle import OBSTACLE_ID

from . import hdv, scenario

_COLLISION_PRECHECK_M = math.hypot(LENGTH_M, WIDTH_M)   # two footprints' half diagonals


def actuate(accel: float, steering: float) -> tuple[float, float]:
    """What a CAV's actuators do with a command: saturate at their limits; a non-finite command
    brakes at the maximum, straight ahead."""
    if not (math.isfinite(accel) and math.isfinite(steering)):
        return A_MIN_MPS2, 0.0
    return (min(max(accel, A_MIN_MPS2), A_MAX_MPS2),
            min(max(steering, -MAX_STEERING_RAD), MAX_STEERING_RAD))


@dataclass
class Obstacle:
    x: float = roadmap.OBSTACLE_X_M
    y: float = roadmap.OBSTACLE_Y_M
    length: float = roadmap.OBSTACLE_SIZE_M
    width: float = roadmap.OBSTACLE_SIZE_M


class World:
    """The true state of one episode. Arrays are indexed by vehicle id."""

    def __init__(self, traffic: str = "dense", seed: int = 0, mixed: bool = False,
                 spawns: list[scenario.Spawn] | None = None):
        """A generated episode, or a constructed scene when `spawns` is given."""
        if spawns is None:
            spawns = scenario.generate(traffic, seed, mixed)
        self.seed = seed
        self.traffic = traffic
        n = len(spawns)
        self.n = n
        self.is_cav = np.array([s.is_cav for s in spawns], dtype=bool)
        self.cav_ids = [s.id for s in spawns if s.is_cav]
        self.on_ramp_at_start = np.array([s.on_ramp for s in spawns], dtype=bool)
        self.x = np.array([s.x for s in spawns], dtype=float)
        self.y = np.array([s.y for s in spawns], dtype=float)
        self.heading = np.zeros(n)
        self.speed = np.array([s.speed for s in spawns], dtype=float)
        self.steering = np.zeros(n)
        self.accel = np.zeros(n)
        self.lane = np.array([s.lane for s in spawns], dtype=np.int64)
        self.crashed = np.zeros(n, dtype=bool)
        self.obstacle = Obstacle()            # zone 0's; zone k's lies k * ZONE_LENGTH_M on
        self.zones = 1 + max((roadmap.zone_of(s.lane) for s in spawns), default=0)
        self.tick = 0
        self.collisions = 0
        self.hdv_targets = {s.id: control.initial_targets(s.lane, s.speed)
                            for s in spawns if not s.is_cav}
        self.hdv_speed = {s.id: s.speed for s in spawns if not s.is_cav}
        self.paper_steering = False  # the HDVs' lane keeping (the paper profile's switch)
        self._digest = hashlib.sha256()
        self._hash_state()

    # -- physics -----------------------------------------------------------------------------
    def step(self, commands: dict[int, tuple[float, float]]) -> int:
        """Advance one tick with {cav_id: (acceleration, steering)}; returns new collisions."""
        a = self.accel
        d = self.steering
        for i in self.cav_ids:
            a[i], d[i] = actuate(*commands[i])
        if len(self.hdv_targets):
            self._hdv_commands()
        crashed = self.crashed
        if crashed.any():
            d[crashed] = 0.0
            a[crashed] = -self.speed[crashed]
        self.x, self.y, self.heading, self.speed = bicycle_step(
            self.x, self.y, self.heading, self.speed, a, d, DT_S)
        self.lane = roadmap.closest_lanes(self.x, self.y)
        self.tick += 1
        new = self._collide()
        self.collisions += new
        self._hash_state()
        return new

    def _hdv_commands(self) -> None:
        others = list(zip(self.x.tolist(), self.lane.tolist(), self.speed.tolist()))
        for i, targets in self.hdv_targets.items():
            others_i = others[:i] + others[i + 1:]
            t, a, d = hdv.hdv_command(targets, self.x[i], self.y[i], self.heading[i],
                                      self.speed[i], int(self.lane[i]), self.hdv_speed[i], others_i,
                                      self.paper_steering)
            self.hdv_targets[i] = t
            self.accel[i], self.steering[i] = a, d

    def _footprint(self, i: int) -> tuple:
        return (self.x[i], self.y[i], self.heading[i], LENGTH_M, WIDTH_M)

    def obstacle_x(self, x):
        """x [m] of the obstacle of the zone containing each x [m] (array or float)."""
        return roadmap.zone_at(x) * roadmap.ZONE_LENGTH_M + self.obstacle.x

    def _collide(self) -> int:
        x, y = self.x, self.y
        i, j = pairs_within_x(x, _COLLISION_PRECHECK_M)
        up = i < j
        i, j = i[up], j[up]
        dx, dy = x[i] - x[j], y[i] - y[j]
        close = dx * dx + dy * dy <= _COLLISION_PRECHECK_M ** 2
        new = 0
        for i, j in zip(i[close].tolist(), j[close].tolist()):
            if (self.crashed[i] and self.crashed[j]) or not rectangles_overlap(
                    self._footprint(i), self._footprint(j)):
                continue
            new += 1
            v = min(self.speed[i], self.speed[j])
            self.crashed[i] = self.crashed[j] = True
            self.speed[i] = self.speed[j] = v
        ob = self.obstacle
        ob_x = self.obstacle_x(x)
        near = np.nonzero(np.abs(x - ob_x) + np.abs(y - ob.y) <= LENGTH_M + ob.length)[0]
        for i in near.tolist():
            if not self.crashed[i] and rectangles_overlap(
                    self._footprint(i), (ob_x[i], ob.y, 0.0, ob.length, ob.width)):
                new += 1
                self.crashed[i] = True
                self.speed[i] = 0.0
        return new

    def _hash_state(self) -> None:
        state = np.round(np.stack([self.x, self.y, self.heading, self.speed]), 9) + 0.0
        self._digest.update(state.tobytes())

    @property
    def digest(self) -> str:
        """sha256 over every vehicle's per-tick state rounded to 1e-9."""
        return self._digest.hexdigest()

    # -- sensing -----------------------------------------------------------------------------
    def observed(self, i: int, age_ticks: int = 0) -> Observed:
        """Vehicle i's exact state as a sensor (or the vehicle itself) sees it."""
        return Observed(
            id=i, x=float(self.x[i]), y=float(self.y[i]), heading=float(self.heading[i]),
            speed=float(self.speed[i]),
            course=float(self.heading[i] + slip_angle(float(self.steering[i]))),
            lane=int(self.lane[i]), length=LENGTH_M, width=WIDTH_M,
            is_cav=bool(self.is_cav[i]), age_ticks=age_ticks)

    def obstacle_observed(self, zone: int = 0) -> Observed:
        """The obstacle ending zone `zone`'s merge lane, as every vehicle of the zone knows it."""
        ob = self.obstacle
        return Observed(id=OBSTACLE_ID, x=ob.x + roadmap.zone_offset_m(zone), y=ob.y,
                        heading=0.0, speed=0.0, course=0.0,
                        lane=roadmap.lane_id(zone, roadmap.MERGE_LANE), length=ob.length,
                        width=ob.width, is_cav=False, age_ticks=0)

    def sense_all(self, sensor_range: float = PERCEPTION_M) -> dict[int, list[Observed]]:
        """For each CAV, the exact states of the vehicles within range, plus the obstacle (a fixed
        part of the road map, known at any range)."""
        obs = [self.observed(i) for i in range(self.n)]
        i, j = pairs_within_x(self.x, sensor_range)
        dx, dy = self.x[i] - self.x[j], self.y[i] - self.y[j]
        within = (dx * dx + dy * dy) < sensor_range * sensor_range
        i, j = i[within].tolist(), j[within].tolist()
        seen: dict[int, list[Observed]] = {k: [] for k in range(self.n)}
        for a, b in zip(i, j):
            seen[a].append(obs[b])
        obstacles: dict[int, Observed] = {}
        out = {}
        for k in self.cav_ids:
            zone = roadmap.zone_of(int(self.lane[k]))
            if zone not in obstacles:
                obstacles[zone] = self.obstacle_observed(zone)
            s = seen[k]
            s.append(obstacles[zone])
            out[k] = s
        return out

    # -- episode state -----------------------------------------------------------------------
    @property
    def any_cav_crashed(self) -> bool:
        return bool(self.crashed[self.is_cav].any())

    def merge_percent(self) -> float:
        """(ramp CAVs - CAVs still on the ramp lanes) / ramp CAVs * 100 (100 with none)."""
        ramp_cavs = self.on_ramp_at_start & self.is_cav
        n_merge = int(ramp_cavs.sum())
        if n_merge == 0:
            return 100.0
        still = int(roadmap.is_ramp_array(self.lane[self.is_cav]).sum())
        return (n_merge - still) / n_merge * 100.0
