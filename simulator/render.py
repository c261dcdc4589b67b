"""Headless rendering with highway-env: our road map and vehicles drawn by its viewer.

A highway-env `Road` is built from `v2x_mass.roadmap` (StraightLane / SineLane with the same
geometry) and mirrored each frame from the world's arrays; highway-env's `rgb_array` renderer
draws it (SDL offscreen driver; the `dummy` driver gives black frames); Pillow adds the labels,
the banner and the legend. Colours by role (`COLOURS`).
"""

from __future__ import annotations

import os
import warnings
from types import SimpleNamespace

import numpy as np

from v2x_mass import roadmap
from v2x_mass.dynamics import DT_S


def build_highway_road(np_random=None, zones: int = 1):
    """A highway-env Road (network + obstacles) with the road map's lanes of `zones` merge zones
    (zone 0 keeps the reference's lane names, zone k's carry k: "a3-b3-0")."""
    from highway_env.road.lane import LineType, SineLane, StraightLane
    from highway_env.road.road import Road, RoadNetwork
    from highway_env.vehicle.objects import Obstacle

    c, s, n = LineType.CONTINUOUS_LINE, LineType.STRIPED, LineType.NONE
    lines = {0: (c, c), 1: (c, s), 2: (c, c), 3: (c, c), 4: (c, c), 5: (n, c)}
    net = RoadNetwork()
    for zone in range(zones):
        tag = str(zone) if zone else ""
        for local in range(roadmap.LANES_PER_ZONE):
            ln = roadmap.info(roadmap.lane_id(zone, local))
            a, b, _ = ln.name.split("-")
            if ln.sine:
                lane = SineLane([ln.x0, ln.y], [ln.x1, ln.y], roadmap.SINE_AMPLITUDE_M,
                                roadmap.SINE_PULSATION_PER_M, roadmap.SINE_PHASE_RAD,
                                line_types=lines[local], forbidden=ln.forbidden)
            else:
                lane = StraightLane([ln.x0, ln.y], [ln.x1, ln.y], line_types=lines[local],
                                    forbidden=ln.forbidden)
            net.add_lane(a + tag, b + tag, lane)
    road = Road(network=net, np_random=np_random or np.random.default_rng(0),
                record_history=False)
    for zone in range(zones):
        road.objects.append(Obstacle(road, [roadmap.OBSTACLE_X_M + roadmap.zone_offset_m(zone),
                                            roadmap.OBSTACLE_Y_M]))
    return road


# colours by role [RGB]; a shield that brakes or yields overrides the role
COLOURS = {"main-lane CAV": (60, 120, 230), "ramp CAV": (245, 150, 40), "HDV": (150, 150, 150),
           "shield braking hard": (205, 40, 205), "yielding": (30, 200, 200),
           "crashed": (230, 40, 40), "obstacle": (200, 200, 0)}   # highway-env's obstacle
WIDE_SCALING = 3.0            # [px/m]: 1600 px show ~530 m around the CAVs
CLOSE_SCALING = 7.0           # [px/m]: 1600 px show ~230 m around the merge section
CLOSE_CENTRE_M = ((roadmap.MERGE_START_M + roadmap.OBSTACLE_X_M) / 2, 5.0)  # ramp to obstacle
BANNER_PX, LEGEND_PX = 34, 30
WIDE_PX, CLOSE_PX = 90, 130   # rows kept of each view (around the road) [px]
LABEL_DX_PX = 22              # a speed label starts this far ahead of its vehicle's centre,
LABEL_DY_PX = 7               # ... and this far above it: inside the lane, off its lines


def role(world, i: int, core=None) -> str:
    """The colour key of vehicle i (`core`: its vehicle core, for the shield's state)."""
    if world.crashed[i]:
        return "crashed"
    if not world.is_cav[i]:
        return "HDV"
    if core is not None:
        d = core.diagnostics
        if d.fallback is not None:
            return "shield braking hard"
        if d.counts().get("yield_binding"):
            return "yielding"
    return "ramp CAV" if roadmap.is_ramp(int(world.lane[i])) else "main-lane CAV"


class Renderer:
    """Frames of a World drawn by highway-env's viewer: a banner (time and live metrics), a wide
    view following the CAVs, a close view of the merge section with each vehicle's id and speed,
    and a colour legend."""

    def __init__(self, width: int = 1600, height: int = 200):
        os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")
        if os.environ.get("SDL_VIDEODRIVER") == "dummy":
            os.environ["SDL_VIDEODRIVER"] = "offscreen"
        import gymnasium as gym
        import highway_env  # noqa: F401  (registers the envs)

        self.width, self.height = width, height
        with warnings.catch_warnings():     # only its viewer is used: its version is moot
            warnings.filterwarnings("ignore", message=".*merge-v0 is out of date")
            self.env = gym.make("merge-v0", render_mode="rgb_array",
                                config={"screen_width": width, "screen_height": height,
                                        "scaling": WIDE_SCALING, "centering_position": [0.5, 0.5]})
        self.env.reset(seed=0)
        self.u = self.env.unwrapped
        self.u.road = build_highway_road()
        self._vehicles = None
        self._legend: list[str] = []      # the roles seen so far this episode (the legend)
        from PIL import ImageFont
        self.font = ImageFont.load_default(size=13)
        self.big = ImageFont.load_default(size=17)

    def _view(self, centre, scaling: float) -> tuple[np.ndarray, object]:
        u = self.u
        if u.viewer is None:
            self.env.render()          # creates the viewer
        u.viewer.sim_surface.scaling = scaling
        u.viewer.observer_vehicle = SimpleNamespace(position=np.array(centre))
        return self.env.render(), u.viewer.sim_surface

    def frame(self, world, cores: dict | None = None) -> np.ndarray:
        """One RGB frame of `world` (`cores`: the vehicle cores, to mark braking and yielding)."""
        from highway_env.vehicle.behavior import IDMVehicle
        from highway_env.vehicle.controller import MDPVehicle
        from PIL import Image, ImageDraw

        u = self.u
        if self._vehicles is None:
            if world.zones > 1:           # a corridor: every zone's road and obstacle
                u.road = build_highway_road(zones=world.zones)
            self._vehicles = []
            for i in range(world.n):
                cls = MDPVehicle if world.is_cav[i] else IDMVehicle
                v = cls(u.road, [world.x[i], world.y[i]], 0.0, float(world.speed[i]))
                self._vehicles.append(v)
            u.road.vehicles = list(self._vehicles)
            u.controlled_vehicles = [self._vehicles[i] for i in world.cav_ids]
            self._legend = ["obstacle"]
        roles = [role(world, i, (cores or {}).get(i)) for i in range(world.n)]
        self._legend += [r for r in dict.fromkeys(roles) if r not in self._legend]
        for i, v in enumerate(self._vehicles):
            v.position = np.array([world.x[i], world.y[i]])
            v.heading = float(world.heading[i])
            v.speed = float(world.speed[i])
            v.crashed = bool(world.crashed[i])
            v.color = COLOURS[roles[i]]
        cavs = world.is_cav
        centre = float(np.clip(np.mean(world.x[cavs]), 400.0, 1100.0))
        wide, _ = self._view((centre, 5.0), WIDE_SCALING)
        close, surface = self._view(CLOSE_CENTRE_M, CLOSE_SCALING)
        top_w, top_c = (self.height - WIDE_PX) // 2, (self.height - CLOSE_PX) // 2
        close_img = Image.fromarray(close[top_c:top_c + CLOSE_PX])
        draw = ImageDraw.Draw(close_img)
        for i in range(world.n):
            px, py = surface.pos2pix(float(world.x[i]), float(world.y[i]))
            if 0 <= px < self.width:
                draw.text((px + LABEL_DX_PX, py - top_c - LABEL_DY_PX),
                          f"{i}: {world.speed[i]:.1f}", fill=(255, 255, 255), font=self.font)
        out = Image.new("RGB", (self.width, BANNER_PX + WIDE_PX + CLOSE_PX + LEGEND_PX), "white")
        banner = ImageDraw.Draw(out)
        from .metrics import headways
        h = headways(world)
        v = world.speed[np.asarray(world.cav_ids)]
        banner.text((8, 8), f"t = {world.tick * DT_S:5.1f} s   tick {world.tick:3d}   CAV speed "
                    f"{v.mean():4.1f} m/s   merged {world.merge_percent():5.1f} %   min time "
                    f"headway now {h.min():.2f} s   crashed {int(world.crashed.sum())}",
                    fill=(0, 0, 0), font=self.big)
        out.paste(Image.fromarray(wide[top_w:top_w + WIDE_PX]), (0, BANNER_PX))
        out.paste(close_img, (0, BANNER_PX + WIDE_PX))
        x = 8
        y = BANNER_PX + WIDE_PX + CLOSE_PX + 7
        for name in sorted(self._legend, key=list(COLOURS).index):
            colour = COLOURS[name]
            banner.rectangle((x, y, x + 22, y + 14), fill=colour)
            banner.text((x + 28, y), name, fill=(0, 0, 0), font=self.font)
            x += 40 + int(banner.textlength(name, font=self.font))
        banner.text((x + 20, y), "close view: id and speed [m/s]", fill=(0, 0, 0),
                    font=self.font)
        return np.asarray(out)

    def close(self) -> None:
        self.env.close()


def write_video(path: str, frames: list[np.ndarray], fps: int = 15) -> None:
    """MP4 (ffmpeg) or GIF by file extension."""
    import imageio.v2 as imageio

    if path.endswith(".gif"):
        imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps, macro_block_size=1)
