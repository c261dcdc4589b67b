"""The on-ramp merging road map, described once and read by the world and the vehicles.

Geometry of the reference (spec §1.2), in metres, x along the road, y towards the ramp:

    lane 0  a-b-0  main road            x 0 -> 320      y = 0
    lane 1  b-c-0  main, merge section  x 320 -> 420    y = 0
    lane 2  c-d-0  main road            x 420 -> 1420   y = 0
    lane 3  j-k-0  ramp, straight       x 0 -> 220      y = 10.5           (forbidden)
    lane 4  k-b-0  ramp, sine           x 220 -> 320    y = 7.25 + 3.25 cos(pi s / 100)
    lane 5  b-c-1  merge lane           x 320 -> 420    y = 4              (forbidden)

plus a 2 m x 2 m obstacle at (420, 4), the end of the merge lane. Every lane runs in +x, so a
lane's longitudinal coordinate is s = x - x_start and its lateral coordinate is r = y - y_c(x)
(for the sine lane this is exactly highway-env's SineLane convention; tests check both against
highway-env lanes built from this description).

"Forbidden" lanes cannot be the target of a lane change (highway-env semantics), so the only lane
change that exists is LANE_LEFT from the merge lane (5) to the main merge section (1).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

LANE_WIDTH_M = 4.0
MERGE_START_M = 320.0
MERGE_END_M = 420.0
ROAD_END_M = 1420.0
OBSTACLE_X_M = 420.0
OBSTACLE_Y_M = 4.0
OBSTACLE_SIZE_M = 2.0

SINE_X0_M = 220.0
SINE_BASE_Y_M = 7.25
SINE_AMPLITUDE_M = 3.25
SINE_PULSATION_PER_M = 2.0 * math.pi / 200.0
SINE_PHASE_RAD = math.pi / 2.0


@dataclass(frozen=True)
class Lane:
    """One lane: a straight segment or the ramp's sine segment, running in +x."""

    id: int
    name: str           # highway-env lane index "from-to-k"
    x0: float
    x1: float
    y: float            # centre line y of a straight lane (base line of the sine lane)
    sine: bool
    forbidden: bool
    next: int           # the lane a vehicle continues on after x1 (itself at the road's end)

    @property
    def length(self) -> float:
        return self.x1 - self.x0


LANES: tuple[Lane, ...] = (
    Lane(0, "a-b-0", 0.0, MERGE_START_M, 0.0, False, False, 1),
    Lane(1, "b-c-0", MERGE_START_M, MERGE_END_M, 0.0, False, False, 2),
    Lane(2, "c-d-0", MERGE_END_M, ROAD_END_M, 0.0, False, False, 2),
    Lane(3, "j-k-0", 0.0, SINE_X0_M, SINE_BASE_Y_M + SINE_AMPLITUDE_M, False, True, 4),
    Lane(4, "k-b-0", SINE_X0_M, MERGE_START_M, SINE_BASE_Y_M, True, True, 5),
    Lane(5, "b-c-1", MERGE_START_M, MERGE_END_M, LANE_WIDTH_M, False, True, 2),
)
N_LANES = len(LANES)
RAMP_LANES = frozenset({3, 4, 5})          # a CAV still here has not merged
MERGE_LANE = 5

# Lanes that share a road with lane l and lie one lane id to its left (-1) or right (+1).
_SIDE = {(1, +1): 5, (5, -1): 1}

def _walk(lane: int) -> frozenset[int]:
    out = [lane]
    while LANES[out[-1]].next != out[-1]:
        out.append(LANES[out[-1]].next)
    return frozenset(out)


# Every lane downstream of lane l on its path (l included): where l's leader may be.
DOWNSTREAM = tuple(_walk(l) for l in range(N_LANES))

# Lanes adjacent to lane l or to l's next lane (reference `is_adj_lane`): where l's adjacent
# leader and adjacent rear vehicle may be.
ADJACENT: tuple[frozenset[int], ...] = (
    frozenset({5}), frozenset({5}), frozenset(), frozenset(), frozenset({1}), frozenset({1}),
)

def side_lane(lane: int, direction: int) -> int | None:
    """The lane one id to the left (direction -1) or right (+1) on the same road, if any."""
    return _SIDE.get((lane, direction))


def centre_y(lane: int, x: float) -> float:
    """Centre-line y of `lane` at longitudinal position x [m]."""
    ln = LANES[lane]
    if ln.sine:
        s = x - ln.x0
        return ln.y + SINE_AMPLITUDE_M * math.sin(SINE_PULSATION_PER_M * s + SINE_PHASE_RAD)
    return ln.y


def heading_at(lane: int, s: float) -> float:
    """Lane heading [rad] at longitudinal coordinate s [m] of `lane`."""
    ln = LANES[lane]
    if ln.sine:
        return math.atan(SINE_AMPLITUDE_M * SINE_PULSATION_PER_M
                         * math.cos(SINE_PULSATION_PER_M * s + SINE_PHASE_RAD))
    return 0.0


def local_coordinates(lane: int, x: float, y: float) -> tuple[float, float]:
    """(s, r) of a point in `lane`'s frame [m]."""
    ln = LANES[lane]
    return x - ln.x0, y - centre_y(lane, x)


def after_end(lane: int, x: float, vehicle_length: float) -> bool:
    """highway-env `after_end`: the point is past the lane's end minus half a vehicle."""
    ln = LANES[lane]
    return x - ln.x0 > ln.length - vehicle_length / 2.0


def is_reachable_from(lane: int, x: float, y: float) -> bool:
    """Whether `lane` may be the target of a lane change from (x, y) (highway-env rule)."""
    ln = LANES[lane]
    if ln.forbidden:
        return False
    s, r = local_coordinates(lane, x, y)
    return abs(r) <= 2.0 * LANE_WIDTH_M and 0.0 <= s < ln.length + 5.0


def lane_distance(lane: int, x: float, y: float) -> float:
    """highway-env `lane.distance`: |r| plus how far the point lies outside [0, length]."""
    ln = LANES[lane]
    s, r = local_coordinates(lane, x, y)
    return abs(r) + max(s - ln.length, 0.0) + max(-s, 0.0)


def closest_lane(x: float, y: float) -> int:
    """The lane whose `lane_distance` to (x, y) is smallest (ties: lowest id)."""
    best, best_d = 0, math.inf
    for lane in range(N_LANES):
        d = lane_distance(lane, x, y)
        if d < best_d:
            best, best_d = lane, d
    return best


def closest_lanes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Vectorised `closest_lane` for arrays of positions."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    dist = np.empty((N_LANES,) + x.shape)
    for ln in LANES:
        s = x - ln.x0
        if ln.sine:
            yc = ln.y + SINE_AMPLITUDE_M * np.sin(SINE_PULSATION_PER_M * s + SINE_PHASE_RAD)
        else:
            yc = ln.y
        dist[ln.id] = np.abs(y - yc) + np.maximum(s - ln.length, 0.0) + np.maximum(-s, 0.0)
    return np.argmin(dist, axis=0)
