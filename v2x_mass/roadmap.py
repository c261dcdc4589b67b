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

Merge zones (the corridor, `simulator.scenario`): the road repeats every ZONE_LENGTH_M = 1,420 m
(the reference road's length), zone k being the reference road shifted by k * 1,420 m along x,
with its own ramp and obstacle; zone k's lane 2 (c-d) continues on zone k+1's lane 0. Lane ids
are global: lane = 6 k + l, l the zone-local lane above. The dense merge is zone 0 alone, so its
lanes, coordinates and tables are the reference's exactly. Every function here takes global lane
ids; `local(lane)` gives l, `zone_of(lane)` gives k.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import numpy as np

LANE_WIDTH_M = 4.0
MERGE_START_M = 320.0
MERGE_END_M = 420.0
ROAD_END_M = 1420.0
OBSTACLE_X_M = 420.0
OBSTACLE_Y_M = 4.0
OBSTACLE_SIZE_M = 2.0

ZONE_LENGTH_M = ROAD_END_M        # one merge zone: the reference road [m]
LANES_PER_ZONE = 6
MAX_ZONES = 500                   # 710 km of corridor: lane ids 0 .. 2,999
DOWNSTREAM_ZONES = 2              # how far `DOWNSTREAM` looks into later zones (2,840 m: beyond
                                  # every sensor's and radio's reach)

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
N_LANES = LANES_PER_ZONE * MAX_ZONES     # valid lane ids: 0 .. N_LANES - 1
FIRST_RAMP_LANE = 3                      # zone-local lanes 3, 4, 5: the ramp (not merged yet)
MERGE_LANE = 5                           # zone-local id of the merge lane
MAIN_MERGE_LANE = 1                      # zone-local id of the main road's merge section
_SIDE = {(1, +1): 5, (5, -1): 1}         # (local lane, direction) -> local lane beside it
_ADJACENT_LOCAL = ({5}, {5}, set(), set(), {1}, {1})   # reference `is_adj_lane` (local ids)


def zone_of(lane: int) -> int:
    """The merge zone of a (global) lane id."""
    return lane // LANES_PER_ZONE


def local(lane: int) -> int:
    """The zone-local lane id (0..5, the reference's) of a global lane id."""
    return lane % LANES_PER_ZONE


def lane_id(zone: int, local_lane: int) -> int:
    """The global id of zone `zone`'s local lane."""
    return zone * LANES_PER_ZONE + local_lane


def zone_offset_m(zone: int) -> float:
    """Where zone `zone` starts along x [m]."""
    return zone * ZONE_LENGTH_M


def is_ramp(lane: int) -> bool:
    """On a ramp lane (not merged yet)."""
    return lane % LANES_PER_ZONE >= FIRST_RAMP_LANE


def is_merge_lane(lane: int) -> bool:
    return lane % LANES_PER_ZONE == MERGE_LANE


def main_merge_lane_of(lane: int) -> int:
    """The main road's merge section of `lane`'s zone."""
    return lane_id(zone_of(lane), MAIN_MERGE_LANE)


def local_x(lane: int, x: float) -> float:
    """x [m] in the frame of `lane`'s zone."""
    return x - zone_offset_m(zone_of(lane))


def obstacle_x_m(lane: int) -> float:
    """x [m] of the obstacle ending the merge lane of `lane`'s zone."""
    return zone_offset_m(zone_of(lane)) + OBSTACLE_X_M


@lru_cache(maxsize=None)
def info(lane: int) -> Lane:
    """The lane with global id `lane`: its zone-local template shifted along x."""
    zone, ln = divmod(lane, LANES_PER_ZONE)
    if ln == 2 and zone + 1 < MAX_ZONES:
        nxt = lane_id(zone + 1, 0)         # the main road goes on into the next zone
    else:
        nxt = lane_id(zone, LANES[ln].next)
    off = zone_offset_m(zone)
    return replace(LANES[ln], id=lane, x0=LANES[ln].x0 + off, x1=LANES[ln].x1 + off, next=nxt)


def next_lane(lane: int) -> int:
    """The lane a vehicle continues on after `lane`'s end (itself at the corridor's end)."""
    return info(lane).next


@lru_cache(maxsize=1)
def _next_table() -> np.ndarray:
    return np.array([next_lane(lane) for lane in range(N_LANES)])


def next_lanes(lanes: np.ndarray) -> np.ndarray:
    """Vectorised `next_lane` for an integer array of lane ids."""
    return _next_table()[np.asarray(lanes, dtype=np.int64)]


def on_path(ego_lanes: np.ndarray, lanes: np.ndarray) -> np.ndarray:
    """Vectorised: whether each of `lanes` is its ego's lane or the ego lane's next lane (not
    through the merge lane: it ends at the obstacle) — where the headway metric and the barrier
    invariants look for a front."""
    ego_lanes = np.asarray(ego_lanes)
    nxt = np.where(ego_lanes % LANES_PER_ZONE == MERGE_LANE, -1, next_lanes(ego_lanes))
    return (lanes == ego_lanes) | (lanes == nxt)


def is_ramp_array(lanes: np.ndarray) -> np.ndarray:
    """Vectorised `is_ramp`."""
    return np.asarray(lanes) % LANES_PER_ZONE >= FIRST_RAMP_LANE


def _walk(start: int) -> list[int]:
    """`start` and the lanes after it on its path, up to DOWNSTREAM_ZONES zones on."""
    out = [start]
    nxt = next_lane(start)
    while nxt != out[-1] and zone_of(nxt) <= zone_of(start) + DOWNSTREAM_ZONES:
        out.append(nxt)
        nxt = next_lane(nxt)
    return out


class _Table:
    """A lazily computed, cached frozenset per global lane id (indexable like a tuple)."""

    def __init__(self, build):
        self._build = lru_cache(maxsize=None)(build)

    def __getitem__(self, lane_: int) -> frozenset[int]:
        return self._build(lane_)


# Every lane downstream of lane l on its path (l included), up to DOWNSTREAM_ZONES zones on:
# where l's leader may be.
DOWNSTREAM = _Table(lambda l: frozenset(_walk(l)))

# Lanes adjacent to lane l or to l's next lane (reference `is_adj_lane`): where l's adjacent
# leader and adjacent rear vehicle may be.
ADJACENT = _Table(lambda l: frozenset(lane_id(zone_of(l), a) for a in _ADJACENT_LOCAL[local(l)]))

# The lanes that have l downstream (l included): where a rear vehicle on l's path may be.
UPSTREAM = _Table(lambda l: frozenset(
    u for z in range(max(0, zone_of(l) - DOWNSTREAM_ZONES), zone_of(l) + 1)
    for u in range(lane_id(z, 0), lane_id(z + 1, 0)) if l in DOWNSTREAM[u]))


def side_lane(lane: int, direction: int) -> int | None:
    """The lane one id to the left (direction -1) or right (+1) on the same road, if any."""
    s = _SIDE.get((local(lane), direction))
    return None if s is None else lane_id(zone_of(lane), s)


def centre_y(lane: int, x: float) -> float:
    """Centre-line y of `lane` at longitudinal position x [m]."""
    ln = info(lane)
    if ln.sine:
        s = x - ln.x0
        return ln.y + SINE_AMPLITUDE_M * math.sin(SINE_PULSATION_PER_M * s + SINE_PHASE_RAD)
    return ln.y


def heading_at(lane: int, s: float) -> float:
    """Lane heading [rad] at longitudinal coordinate s [m] of `lane`."""
    ln = info(lane)
    if ln.sine:
        return math.atan(SINE_AMPLITUDE_M * SINE_PULSATION_PER_M
                         * math.cos(SINE_PULSATION_PER_M * s + SINE_PHASE_RAD))
    return 0.0


def local_coordinates(lane: int, x: float, y: float) -> tuple[float, float]:
    """(s, r) of a point in `lane`'s frame [m]."""
    ln = info(lane)
    return x - ln.x0, y - centre_y(lane, x)


def after_end(lane: int, x: float, vehicle_length: float) -> bool:
    """highway-env `after_end`: the point is past the lane's end minus half a vehicle."""
    ln = info(lane)
    return x - ln.x0 > ln.length - vehicle_length / 2.0


def is_reachable_from(lane: int, x: float, y: float) -> bool:
    """Whether `lane` may be the target of a lane change from (x, y) (highway-env rule)."""
    ln = info(lane)
    if ln.forbidden:
        return False
    s, r = local_coordinates(lane, x, y)
    return abs(r) <= 2.0 * LANE_WIDTH_M and 0.0 <= s < ln.length + 5.0


def lane_distance(lane: int, x: float, y: float) -> float:
    """highway-env `lane.distance`: |r| plus how far the point lies outside [0, length]."""
    ln = info(lane)
    s, r = local_coordinates(lane, x, y)
    return abs(r) + max(s - ln.length, 0.0) + max(-s, 0.0)


def zone_at(x):
    """The merge zone whose stretch of road contains x [m] (x before the corridor: zone 0);
    a float gives an int, an array an array."""
    z = np.clip(np.floor(np.asarray(x, dtype=float) / ZONE_LENGTH_M), 0, MAX_ZONES - 1)
    return int(z) if np.ndim(z) == 0 else z.astype(np.int64)


def closest_lane(x: float, y: float) -> int:
    """The lane whose `lane_distance` to (x, y) is smallest among the lanes of the zone
    containing x (ties: lowest id)."""
    base = lane_id(zone_at(x), 0)
    best, best_d = base, math.inf
    for lane in range(base, base + LANES_PER_ZONE):
        d = lane_distance(lane, x, y)
        if d < best_d:
            best, best_d = lane, d
    return best


def closest_lanes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Vectorised `closest_lane` for arrays of positions."""
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    zone = zone_at(x)
    xl = x - zone * ZONE_LENGTH_M
    dist = np.empty((LANES_PER_ZONE,) + x.shape)
    for ln in LANES:
        s = xl - ln.x0
        if ln.sine:
            yc = ln.y + SINE_AMPLITUDE_M * np.sin(SINE_PULSATION_PER_M * s + SINE_PHASE_RAD)
        else:
            yc = ln.y
        dist[ln.id] = np.abs(y - yc) + np.maximum(s - ln.length, 0.0) + np.maximum(-s, 0.0)
    return np.argmin(dist, axis=0) + zone * LANES_PER_ZONE
