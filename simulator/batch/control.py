"""Vectorised CAV control and lane topology for the batched simulator.

This module owns the elementwise numpy equivalents of the scalar per-vehicle code the batched
simulator would otherwise call in Python loops:

* `v2x_mass.control`: `speed_control`, `steering_control`, `follow_road`, `apply_meta_action`,
  `initial_target_speed` (the speed of `initial_targets`), `nominal_command`, and the helpers
  they need (`speed_to_index`, `not_zero`, `wrap_to_pi`);
* `v2x_mass.roadmap` geometry over lane ids: `centre_y`, `heading_at`, `local_coordinates`,
  `is_reachable_from`, `after_end`, `next_lane`, `side_lane`, read from per-lane tables built
  from `roadmap.info` (so zone offsets and each lane's own rounding of x0 and length are the
  scalar ones);
* `v2x_mass.dynamics`: `slip_angle`, `course_cos`;
* lane-set membership as boolean arrays: `downstream`, `adjacent`, `upstream` (roadmap's
  DOWNSTREAM, ADJACENT, UPSTREAM tables), `is_changing_lane` and `merging_into` (`topology`, with
  a known target lane), `is_ramp`, `local_lane`.

Every function takes arrays of any shape (or scalars) and broadcasts them; each result equals
the scalar function's element by element, bit for bit (`==`; tests/test_batch_control.py): the
scalar operation order is kept, Python's round() is np.rint (half to even), float % is np.mod,
min/max are np.minimum/np.maximum, integer ceil/floor/indices stay float where they feed float
arithmetic. Lane ids must be integers in [0, roadmap.N_LANES) (ValueError otherwise); lane
results are int64, speeds, accelerations and angles float64, memberships bool.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import NamedTuple

import numpy as np

from v2x_mass import control as _control
from v2x_mass import roadmap as _roadmap
from v2x_mass.dynamics import A_MAX_MPS2, A_MIN_MPS2, LENGTH_M, MAX_SPEED_MPS, MAX_STEERING_RAD

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = (_control.LANE_LEFT, _control.IDLE,
                                               _control.LANE_RIGHT, _control.FASTER,
                                               _control.SLOWER)
TARGET_SPEEDS_MPS = np.array(_control.TARGET_SPEEDS_MPS, dtype=np.float64)
_N_SPEEDS = len(_control.TARGET_SPEEDS_MPS)
_SPEED_LO = _control.TARGET_SPEEDS_MPS[0]
_SPEED_SPAN = _control.TARGET_SPEEDS_MPS[-1] - _control.TARGET_SPEEDS_MPS[0]

_LPZ = _roadmap.LANES_PER_ZONE
_D = _roadmap.DOWNSTREAM_ZONES
_HALF_LENGTH_M = LENGTH_M / 2.0            # as the scalar code's `LENGTH_M / 2.0 / ...`
_SINE_SLOPE = _roadmap.SINE_AMPLITUDE_M * _roadmap.SINE_PULSATION_PER_M   # heading_at's product
_REACH_R_M = 2.0 * _roadmap.LANE_WIDTH_M


# ------------------------------------------------------------------ lane ids and lane tables

def _lane_ids(lane, name: str = "lane") -> np.ndarray:
    """`lane` as an int64 array; ValueError unless integer ids in [0, roadmap.N_LANES)."""
    a = np.asarray(lane)
    if a.size == 0:
        return a.astype(np.int64)
    if a.dtype.kind not in "iu":
        raise ValueError(f"{name}: lane ids must be integers, got dtype {a.dtype}")
    lo, hi = int(a.min()), int(a.max())
    if lo < 0 or hi >= _roadmap.N_LANES:
        bad = lo if lo < 0 else hi
        raise ValueError(f"{name}: lane id {bad} outside 0..{_roadmap.N_LANES - 1}")
    return a.astype(np.int64, copy=False)


class LaneTables(NamedTuple):
    """Per-lane arrays indexed by global lane id (length roadmap.N_LANES), from roadmap.info."""

    x0: np.ndarray          # float64
    y: np.ndarray           # float64, centre line (sine lane: base line)
    sine: np.ndarray        # bool
    forbidden: np.ndarray   # bool
    length: np.ndarray      # float64, info(lane).length (x1 - x0 of the shifted lane)
    next: np.ndarray        # int64, roadmap.next_lane
    side_left: np.ndarray   # int64, roadmap.side_lane(lane, -1), -1 for None
    side_right: np.ndarray  # int64, roadmap.side_lane(lane, +1), -1 for None


@lru_cache(maxsize=1)
def lane_tables() -> LaneTables:
    """The per-lane tables (built once, read-only)."""
    infos = [_roadmap.info(lane) for lane in range(_roadmap.N_LANES)]

    def side(lane: int, direction: int) -> int:
        s = _roadmap.side_lane(lane, direction)
        return -1 if s is None else s

    cols = (
        np.array([ln.x0 for ln in infos], dtype=np.float64),
        np.array([ln.y for ln in infos], dtype=np.float64),
        np.array([ln.sine for ln in infos], dtype=bool),
        np.array([ln.forbidden for ln in infos], dtype=bool),
        np.array([ln.length for ln in infos], dtype=np.float64),
        np.array([ln.next for ln in infos], dtype=np.int64),
        np.array([side(ln.id, -1) for ln in infos], dtype=np.int64),
        np.array([side(ln.id, +1) for ln in infos], dtype=np.int64),
    )
    for c in cols:
        c.flags.writeable = False
    return LaneTables(*cols)


def next_lane(lane) -> np.ndarray:
    """Vectorised `roadmap.next_lane` (int64)."""
    return lane_tables().next[_lane_ids(lane)]


def side_lane(lane, direction: int) -> np.ndarray:
    """Vectorised `roadmap.side_lane` for one direction (-1 left, +1 right); -1 where None."""
    t = lane_tables()
    if direction == -1:
        return t.side_left[_lane_ids(lane)]
    if direction == +1:
        return t.side_right[_lane_ids(lane)]
    raise ValueError(f"direction must be -1 or +1, got {direction!r}")


def _centre_y(t: LaneTables, lane: np.ndarray, s: np.ndarray) -> np.ndarray:
    """centre_y of (validated) `lane` at s = x - x0."""
    base = t.y[lane]
    wave = base + _roadmap.SINE_AMPLITUDE_M * np.sin(_roadmap.SINE_PULSATION_PER_M * s
                                                       + _roadmap.SINE_PHASE_RAD)
    return np.where(t.sine[lane], wave, base)


def centre_y(lane, x) -> np.ndarray:
    """Vectorised `roadmap.centre_y` (float64)."""
    t = lane_tables()
    lane = _lane_ids(lane)
    x = np.asarray(x, dtype=np.float64)
    return _centre_y(t, lane, x - t.x0[lane])


def _heading_at(t: LaneTables, lane: np.ndarray, s) -> np.ndarray:
    wave = np.arctan(_SINE_SLOPE * np.cos(_roadmap.SINE_PULSATION_PER_M * s
                                          + _roadmap.SINE_PHASE_RAD))
    return np.where(t.sine[lane], wave, 0.0)


def heading_at(lane, s) -> np.ndarray:
    """Vectorised `roadmap.heading_at` (float64)."""
    return _heading_at(lane_tables(), _lane_ids(lane), np.asarray(s, dtype=np.float64))


def local_coordinates(lane, x, y) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised `roadmap.local_coordinates`: (s, r), float64."""
    t = lane_tables()
    lane = _lane_ids(lane)
    s = np.asarray(x, dtype=np.float64) - t.x0[lane]
    return s, np.asarray(y, dtype=np.float64) - _centre_y(t, lane, s)


def after_end(lane, x, vehicle_length: float = LENGTH_M) -> np.ndarray:
    """Vectorised `roadmap.after_end` (bool)."""
    t = lane_tables()
    lane = _lane_ids(lane)
    return np.asarray(x, dtype=np.float64) - t.x0[lane] > t.length[lane] - vehicle_length / 2.0


def is_reachable_from(lane, x, y) -> np.ndarray:
    """Vectorised `roadmap.is_reachable_from` (bool)."""
    t = lane_tables()
    lane = _lane_ids(lane)
    s, r = local_coordinates(lane, x, y)
    return (~t.forbidden[lane] & (np.abs(r) <= _REACH_R_M)
            & (0.0 <= s) & (s < t.length[lane] + 5.0))


# ------------------------------------------------------------------ control

def not_zero(v, eps: float = 1e-2) -> np.ndarray:
    """Vectorised `control._not_zero`."""
    v = np.asarray(v, dtype=np.float64)
    return np.where(np.abs(v) > eps, v, np.where(v >= 0, eps, -eps))


def wrap_to_pi(a) -> np.ndarray:
    """Vectorised `control._wrap_to_pi` (np.mod takes the divisor's sign, as Python's %)."""
    return np.mod(np.asarray(a, dtype=np.float64) + math.pi, 2.0 * math.pi) - math.pi


def _clip(v, lo, hi):
    return np.minimum(np.maximum(v, lo), hi)


def speed_to_index(speed) -> np.ndarray:
    """Vectorised `control.speed_to_index` (int64; round half to even)."""
    speed = np.asarray(speed, dtype=np.float64)
    idx = np.rint((speed - _SPEED_LO) / _SPEED_SPAN * (_N_SPEEDS - 1))
    return _clip(idx, 0, _N_SPEEDS - 1).astype(np.int64)


def initial_target_speed(speed) -> np.ndarray:
    """Vectorised `control.initial_targets(lane, speed).speed` (float64)."""
    return TARGET_SPEEDS_MPS[speed_to_index(speed)]


def apply_meta_action(target_lane, target_speed, action, x, y,
                      speed) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised `control.apply_meta_action`: (target lane int64, target speed float64).
    ValueError for an action outside 0..4 (the scalar raises for it)."""
    tl = _lane_ids(target_lane, "target_lane")
    act = np.asarray(action)
    if act.size and (act.dtype.kind not in "iu" or act.min() < 0
                     or act.max() >= _control.N_ACTIONS):
        raise ValueError(f"unknown meta-action in {np.unique(act)!r}")
    ts = np.asarray(target_speed, dtype=np.float64)
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    speed = np.asarray(speed, dtype=np.float64)
    tl, ts, act, x, y, speed = np.broadcast_arrays(tl, ts, act, x, y, speed)
    # FASTER / SLOWER
    step = np.where(act == FASTER, 1, -1)
    idx = _clip(speed_to_index(speed) + step, 0, _N_SPEEDS - 1)
    new_speed = np.where((act == FASTER) | (act == SLOWER), TARGET_SPEEDS_MPS[idx], ts)
    # LANE_LEFT / LANE_RIGHT
    return requested_lane(tl, act, x, y), new_speed


def requested_lane(lane, action, x, y) -> np.ndarray:
    """The lane a lane-change meta-action moves `lane` to where that lane is reachable from
    (x, y), else `lane` (int64): `control.apply_meta_action`'s lane and
    `paper_shield.requested_lane`."""
    t = lane_tables()
    lane = _lane_ids(lane)
    cand = np.where(action == LANE_LEFT, t.side_left[lane],
                    np.where(action == LANE_RIGHT, t.side_right[lane], -1))
    has = cand >= 0
    ok = has & is_reachable_from(np.where(has, cand, 0), x, y)
    return np.where(ok, cand, lane).astype(np.int64, copy=False)


def follow_road(target_lane, x) -> np.ndarray:
    """Vectorised `control.follow_road` (int64)."""
    t = lane_tables()
    tl = _lane_ids(target_lane, "target_lane")
    x = np.asarray(x, dtype=np.float64)
    after = x - t.x0[tl] > t.length[tl] - LENGTH_M / 2.0
    return np.where(after, t.next[tl], tl)


def speed_control(speed, target_speed) -> np.ndarray:
    """Vectorised `control.speed_control` (float64)."""
    speed = np.asarray(speed, dtype=np.float64)
    a = _control.KP_A * (np.asarray(target_speed, dtype=np.float64) - speed)
    a = _clip(a, A_MIN_MPS2, A_MAX_MPS2)
    return np.where(speed > MAX_SPEED_MPS, np.minimum(a, MAX_SPEED_MPS - speed), a)


def steering_control(lane, x, y, heading, speed) -> np.ndarray:
    """Vectorised `control.steering_control` (float64)."""
    t = lane_tables()
    lane = _lane_ids(lane)
    speed = np.asarray(speed, dtype=np.float64)
    s, r = local_coordinates(lane, x, y)
    future_heading = _heading_at(t, lane, s + speed * _control.TAU_PURSUIT_S)
    v_lat = -_control.KP_LATERAL * r
    nz = not_zero(speed)
    heading_cmd = np.arcsin(_clip(v_lat / nz, -1.0, 1.0))
    heading_ref = future_heading + _clip(heading_cmd, -_control.MAX_HEADING_CMD_RAD,
                                         _control.MAX_HEADING_CMD_RAD)
    rate_cmd = _control.KP_HEADING * wrap_to_pi(heading_ref - np.asarray(heading, np.float64))
    slip = np.arcsin(_clip(_HALF_LENGTH_M / nz * rate_cmd, -1.0, 1.0))
    steer = np.arctan(2.0 * np.tan(slip))
    return _clip(steer, -MAX_STEERING_RAD, MAX_STEERING_RAD)


def nominal_command(target_lane, target_speed, x, y, heading,
                    speed) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised `control.nominal_command` with Targets(target_lane, target_speed):
    (acceleration, steering), float64."""
    return (speed_control(speed, target_speed),
            steering_control(target_lane, x, y, heading, speed))


# ------------------------------------------------------------------ dynamics

def slip_angle(steering) -> np.ndarray:
    """Vectorised `dynamics.slip_angle` (float64)."""
    return np.arctan(0.5 * np.tan(np.asarray(steering, dtype=np.float64)))


def course_cos(heading, steering) -> np.ndarray:
    """Vectorised `dynamics.course_cos` (float64)."""
    return np.cos(np.asarray(heading, dtype=np.float64) + slip_angle(steering))


# ------------------------------------------------------------------ lane-set membership

_TABLES = {"downstream": _roadmap.DOWNSTREAM, "adjacent": _roadmap.ADJACENT,
           "upstream": _roadmap.UPSTREAM}


@lru_cache(maxsize=None)
def _membership(name: str) -> np.ndarray:
    """bool (N_LANES, 2 D + 1, LANES_PER_ZONE): [l, dz + D, m] = lane_id(zone(l) + dz, m) in
    table[l]. Every set holds lanes within D zones of l (checked here), so that is all of it."""
    table = _TABLES[name]
    out = np.zeros((_roadmap.N_LANES, 2 * _D + 1, _LPZ), dtype=bool)
    for lane in range(_roadmap.N_LANES):
        zone = lane // _LPZ
        for other in table[lane]:
            dz = other // _LPZ - zone
            if abs(dz) > _D:
                raise AssertionError(f"{name}[{lane}] holds lane {other}, {dz} zones away")
            out[lane, dz + _D, other % _LPZ] = True
    out.flags.writeable = False
    return out


def _member(name: str, lane, other, lane_name: str, other_name: str) -> np.ndarray:
    lane = _lane_ids(lane, lane_name)
    other = _lane_ids(other, other_name)
    dz = other // _LPZ - lane // _LPZ
    hit = _membership(name)[lane, np.clip(dz + _D, 0, 2 * _D), other % _LPZ]
    return hit & (np.abs(dz) <= _D)


def downstream(lane, other_lane) -> np.ndarray:
    """other_lane in roadmap.DOWNSTREAM[lane] (bool)."""
    return _member("downstream", lane, other_lane, "lane", "other_lane")


def adjacent(lane, other_lane) -> np.ndarray:
    """other_lane in roadmap.ADJACENT[lane] (bool)."""
    return _member("adjacent", lane, other_lane, "lane", "other_lane")


def upstream(lane, other_lane) -> np.ndarray:
    """other_lane in roadmap.UPSTREAM[lane] (bool)."""
    return _member("upstream", lane, other_lane, "lane", "other_lane")


def is_changing_lane(lane, target_lane) -> np.ndarray:
    """topology.is_changing_lane(Node(lane=lane, target_lane=target_lane)), target known (bool)."""
    return ~_member("downstream", lane, target_lane, "lane", "target_lane")


def merging_into(lane, target_lane, into_lane) -> np.ndarray:
    """topology.merging_into(Node(lane=lane, target_lane=target_lane), into_lane), target known
    (bool)."""
    target_lane = _lane_ids(target_lane, "target_lane")
    into = _lane_ids(into_lane, "into_lane")
    into_downstream = _member("downstream", into, target_lane, "into_lane", "target_lane")
    return is_changing_lane(lane, target_lane) & ((target_lane == into) | into_downstream)


def is_ramp(lane) -> np.ndarray:
    """Vectorised `roadmap.is_ramp` (bool)."""
    return _lane_ids(lane) % _LPZ >= _roadmap.FIRST_RAMP_LANE


def local_lane(lane) -> np.ndarray:
    """Vectorised `roadmap.local` (int64)."""
    return _lane_ids(lane) % _LPZ
