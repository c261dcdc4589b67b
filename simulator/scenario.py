"""Traffic generation for the on-ramp merge (reference spec §1.3).

Densities draw (#CAV, #HDV) uniformly; in pure-CAV traffic (the paper's setting) every HDV
becomes a CAV, so `dense` gives 7-11 CAVs. Half of the CAVs (N // 2) start on the main road, the
rest on the ramp; points are drawn without replacement, then +-4 m of noise and an initial speed
of U(25, 27) m/s. All draws come from one numpy Generator seeded with the episode seed, in the
reference's order: #CAV, #HDV, spawn points, speeds, noise.

The corridor (`corridor` or `corridor:N`, N CAVs, default 100): merge zones laid end to end along
one main road (`roadmap`: zone k is the reference road shifted by k * 1,420 m), ceil(N / 9)
zones (9: the dense merge's mean), the N CAVs shared out as evenly as possible (the first N mod
zones get one more; at most 12 per zone, the spawn points there are). Each zone is placed like a
dense merge with its count fixed: half (n // 2) on the main road, the rest on the ramp, drawn
from the zone's own Generator seeded with (seed, zone), ids zone by zone. Pure CAV traffic only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from v2x_mass import roadmap
from v2x_mass.errors import UserError

TRAFFIC = {"light": ((1, 3), (1, 3)), "moderate": ((2, 4), (2, 4)), "dense": ((4, 6), (3, 5))}
MAIN_POINTS_M = (10.0, 60.0, 110.0, 160.0, 210.0, 260.0)   # on lane 0 (a-b-0)
RAMP_POINTS_M = (5.0, 55.0, 105.0, 155.0, 205.0, 255.0)    # on lane 3 (j-k-0)
NOISE_M = 4.0
SPEED_RANGE_MPS = (25.0, 27.0)
CORRIDOR = "corridor"
CORRIDOR_DEFAULT_CAVS = 100
CAVS_PER_ZONE_MEAN = 9               # the dense merge's mean (7-11)
MAX_CORRIDOR_CAVS = (len(MAIN_POINTS_M) + len(RAMP_POINTS_M)) * roadmap.MAX_ZONES
CORRIDOR_RADIO_RANGE_M = 1000.0      # a corridor's radios without `range=`: DSRC's upper end


def radio_range_m(traffic: str, spec_range_m: float | None) -> float | None:
    """The radio range of an episode [m]: the fault spec's `range=`, else 1,000 m on a corridor
    (no radio reaches a whole corridor), else unlimited (None: the dense merge as the paper)."""
    if spec_range_m is not None:
        return spec_range_m
    return CORRIDOR_RADIO_RANGE_M if corridor_cavs(traffic) is not None else None


class ScenarioError(UserError, ValueError):
    """An unknown traffic density or impossible scenario request."""


@dataclass(frozen=True)
class Spawn:
    """One vehicle's initial state."""

    id: int
    is_cav: bool
    lane: int
    x: float
    y: float
    speed: float
    on_ramp: bool


def corridor_cavs(traffic: str) -> int | None:
    """N of `corridor[:N]`, None for another traffic; raises ScenarioError on a bad N."""
    name, _, count = traffic.partition(":")
    if name != CORRIDOR:
        return None
    if not count:
        return CORRIDOR_DEFAULT_CAVS
    if not (count.isascii() and count.isdigit()) or not 1 <= int(count) <= MAX_CORRIDOR_CAVS:
        raise ScenarioError(f"corridor:N needs N in 1..{MAX_CORRIDOR_CAVS}, got {count!r}")
    return int(count)


def check_traffic(traffic: str) -> None:
    """Raise ScenarioError unless `traffic` names a density or a corridor."""
    if traffic not in TRAFFIC and corridor_cavs(traffic) is None:
        raise ScenarioError(f"unknown traffic {traffic!r}; choose one of {', '.join(TRAFFIC)} "
                            f"or {CORRIDOR}[:N]")


def zone_counts(n_cavs: int) -> list[int]:
    """The CAVs of each zone of an N-CAV corridor."""
    zones = -(-n_cavs // CAVS_PER_ZONE_MEAN)
    base, extra = divmod(n_cavs, zones)
    return [base + (k < extra) for k in range(zones)]


def generate(traffic: str, seed: int, mixed: bool = False) -> list[Spawn]:
    """The vehicles of one episode: CAVs first (main, then ramp), then HDVs (main, then ramp);
    on a corridor, zone by zone."""
    check_traffic(traffic)
    n_corridor = corridor_cavs(traffic)
    if n_corridor is not None:
        if mixed:
            raise ScenarioError("the corridor is pure CAV traffic (no --mixed)")
        out: list[Spawn] = []
        for zone, n in enumerate(zone_counts(n_corridor)):
            rng = np.random.default_rng([seed, zone])
            for s in _place(rng, n, 0, zone):
                out.append(Spawn(len(out), s.is_cav, s.lane, s.x, s.y, s.speed, s.on_ramp))
        return out
    rng = np.random.default_rng(seed)
    (c_lo, c_hi), (h_lo, h_hi) = TRAFFIC[traffic]
    n_cav = int(rng.integers(c_lo, c_hi + 1))
    n_hdv = int(rng.integers(h_lo, h_hi + 1))
    if not mixed:
        n_cav, n_hdv = n_cav + n_hdv, 0
    return _place(rng, n_cav, n_hdv, 0)


def _place(rng: np.random.Generator, n_cav: int, n_hdv: int, zone: int) -> list[Spawn]:
    """Spawn points, speeds and noise of one zone's vehicles, in the reference's draw order."""

    def split(n: int) -> tuple[int, int]:
        n_main = n // 2 if n != 1 else int(rng.integers(0, 2))
        return n_main, n - n_main

    main_free = list(MAIN_POINTS_M)
    ramp_free = list(RAMP_POINTS_M)
    placements: list[tuple[bool, bool, float]] = []   # (is_cav, on_ramp, point)
    for is_cav, n in ((True, n_cav), (False, n_hdv)):
        n_main, n_ramp = split(n)
        if n_main > len(main_free) or n_ramp > len(ramp_free):
            raise ScenarioError("not enough spawn points for this traffic")
        mains = rng.choice(len(main_free), size=n_main, replace=False)
        ramps = rng.choice(len(ramp_free), size=n_ramp, replace=False)
        chosen_main = [main_free[i] for i in mains]
        chosen_ramp = [ramp_free[i] for i in ramps]
        main_free = [p for i, p in enumerate(main_free) if i not in set(mains.tolist())]
        ramp_free = [p for i, p in enumerate(ramp_free) if i not in set(ramps.tolist())]
        placements += [(is_cav, False, p) for p in chosen_main]
        placements += [(is_cav, True, p) for p in chosen_ramp]
    speeds = rng.uniform(*SPEED_RANGE_MPS, size=len(placements))
    noise = rng.uniform(-NOISE_M, NOISE_M, size=len(placements))
    out = []
    for i, ((is_cav, on_ramp, p), v, n) in enumerate(zip(placements, speeds, noise)):
        lane = roadmap.lane_id(zone, 3 if on_ramp else 0)
        x = p + float(n) + roadmap.zone_offset_m(zone)
        out.append(Spawn(i, is_cav, lane, x, roadmap.centre_y(lane, x), float(v), on_ramp))
    return out
