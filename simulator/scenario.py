"""Traffic generation for the on-ramp merge (reference spec §1.3).

Densities draw (#CAV, #HDV) uniformly; in pure-CAV traffic (the paper's setting) every HDV
becomes a CAV, so `dense` gives 7-11 CAVs. Half of the CAVs (N // 2) start on the main road, the
rest on the ramp; points are drawn without replacement, then +-4 m of noise and an initial speed
of U(25, 27) m/s. All draws come from one numpy Generator seeded with the episode seed, in the
reference's order: #CAV, #HDV, spawn points, speeds, noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from v2x_mass import roadmap

TRAFFIC = {"light": ((1, 3), (1, 3)), "moderate": ((2, 4), (2, 4)), "dense": ((4, 6), (3, 5))}
MAIN_POINTS_M = (10.0, 60.0, 110.0, 160.0, 210.0, 260.0)   # on lane 0 (a-b-0)
RAMP_POINTS_M = (5.0, 55.0, 105.0, 155.0, 205.0, 255.0)    # on lane 3 (j-k-0)
NOISE_M = 4.0
SPEED_RANGE_MPS = (25.0, 27.0)


class ScenarioError(ValueError):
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


def generate(traffic: str, seed: int, mixed: bool = False) -> list[Spawn]:
    """The vehicles of one episode: CAVs first (main, then ramp), then HDVs (main, then ramp)."""
    if traffic not in TRAFFIC:
        raise ScenarioError(f"unknown traffic {traffic!r}; choose one of {', '.join(TRAFFIC)}")
    rng = np.random.default_rng(seed)
    (c_lo, c_hi), (h_lo, h_hi) = TRAFFIC[traffic]
    n_cav = int(rng.integers(c_lo, c_hi + 1))
    n_hdv = int(rng.integers(h_lo, h_hi + 1))
    if not mixed:
        n_cav, n_hdv = n_cav + n_hdv, 0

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
        lane = 3 if on_ramp else 0
        x = p + float(n)
        out.append(Spawn(i, is_cav, lane, x, roadmap.centre_y(lane, x), float(v), on_ramp))
    return out
