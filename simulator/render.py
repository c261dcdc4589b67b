"""Headless rendering with highway-env: our road map and vehicles drawn by its viewer.

A highway-env `Road` is built from `v2x_mass.roadmap` (StraightLane / SineLane with the same
geometry) and mirrored each frame from the world's arrays; highway-env's `rgb_array` renderer
draws it (SDL offscreen driver; the `dummy` driver gives black frames). CAVs are green, HDVs
blue, crashed vehicles red, the obstacle yellow.
"""

from __future__ import annotations

import os
from types import SimpleNamespace

import numpy as np

from v2x_mass import roadmap


def build_highway_road(np_random=None):
    """A highway-env Road (network + obstacle) with the road map's lanes and indices."""
    from highway_env.road.lane import LineType, SineLane, StraightLane
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.objects import Obstacle

    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    lines = {0: (c, c), 1: (c, s), 2: (c, c), 3: (c, c), 4: (c, c), 5: (n, c)}
    net = RoadNetwork()
    for ln in roadmap.LANES:
        a, b, _ = ln.name.split("-")
        if ln.sine:
            lane = SineLane([ln.x0, ln.y], [ln.x1, ln.y], roadmap.SINE_AMPLITUDE_M,
                            roadmap.SINE_PULSATION_PER_M, roadmap.SINE_PHASE_RAD,
                            line_types=lines[ln.id], forbidden=ln.forbidden)
        else:
            lane = StraightLane([ln.x0, ln.y], [ln.x1, ln.y], line_types=lines[ln.id],
                                forbidden=ln.forbidden)
        net.add_lane(a, b, lane)
    road = Road(network=net, np_random=np_random or np.random.default_rng(0),
                record_history=False)
    road.objects.append(Obstacle(road, [roadmap.OBSTACLE_X_M, roadmap.OBSTACLE_Y_M]))
    return road


class Renderer:
    """Draws frames of a World with highway-env's viewer."""

    def __init__(self, width: int = 1600, height: int = 200, scaling: float = 3.0):
        os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
        if os.environ.get("SDL_VIDEODRIVER") == "dummy":
            os.environ["SDL_VIDEODRIVER"] = "offscreen"
        import gymnasium as gym
        import highway_env  # noqa: F401  (registers the envs)

        self.env = gym.make("merge-v0", render_mode="rgb_array",
                            config={"screen_width": width, "screen_height": height,
                                    "scaling": scaling, "centering_position": [0.5, 0.5]})
        self.env.reset(seed=0)
        self.u = self.env.unwrapped
        self.u.road = build_highway_road()
        self._vehicles = None

    def frame(self, world) -> np.ndarray:
        from highway_env.vehicle.behavior import IDMVehicle
        from highway_env.vehicle.controller import MDPVehicle

        u = self.u
        if self._vehicles is None:
            self._vehicles = []
            for i in range(world.n):
                cls = MDPVehicle if world.is_cav[i] else IDMVehicle
                v = cls(u.road, [world.x[i], world.y[i]], 0.0, float(world.speed[i]))
                self._vehicles.append(v)
            u.road.vehicles = list(self._vehicles)
            u.controlled_vehicles = [self._vehicles[i] for i in world.cav_ids]
        for i, v in enumerate(self._vehicles):
            v.position = np.array([world.x[i], world.y[i]])
            v.heading = float(world.heading[i])
            v.speed = float(world.speed[i])
            v.crashed = bool(world.crashed[i])
        centre = float(np.clip(np.mean(world.x[world.is_cav]), 260.0, 1200.0))
        if u.viewer is None:
            self.env.render()          # creates the viewer
        u.viewer.observer_vehicle = SimpleNamespace(position=np.array([centre, 5.0]))
        return self.env.render()

    def close(self) -> None:
        self.env.close()


def write_video(path: str, frames: list[np.ndarray], fps: int = 15) -> None:
    """MP4 (ffmpeg) or GIF by file extension."""
    import imageio.v2 as imageio

    if path.endswith(".gif"):
        imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
