"""Batched observations, headways, barrier invariants and rewards: B episodes x n vehicles.

This module owns the array versions of four per-tick read-outs of the scalar simulator, each
bit for bit (==) equal to its scalar original on the same state:

* `observations`      <- `v2x_mass.observation.observe` with perfect knowledge (every other
  vehicle of the episode, exact): 5 rows x 6 features, PERCEPTION_M = 180 m Euclidean range,
  rows sorted by (|dx|, id), x / 150 m, y / 12 m, v / 45 m/s, heading / (pi/2) rad, float32.
* `headways`          <- `simulator.metrics.headways`: (gap - 5 m) / max(vx, 1 m/s) [s], the gap
  the centre-to-centre x distance [m] to the nearest front on the lane or its next lane, capped
  at HEADWAY_CAP_M = 60 m, or to the obstacle (420 m of each 1,420 m zone, y = 4 m) when ahead
  within |dy| <= OBSTACLE_WINDOW_M = 2 m.
* `invariant_margins` <- what `simulator.invariants.InvariantMonitor.after_tick` takes from
  `pair_margins` for one tick: the braking-barrier margins [m] (both brake at 12.5 m/s^2 on the
  world's explicit-Euler run, dt = 1/15 s, tau = 0.5 s, d0 = 5.2 m for vehicles and 2 m for the
  obstacle; fronts within LOOKAHEAD_M = 120 m; the run simulated, as there, only for pairs whose
  lower bound is <= 0 m, the others at their upper bound), their minimum, the gap margins [m],
  the counts below -VIOLATION_TOL_M = -1e-9 m and the first violation's pair.
* `regional_rewards`  <- `simulator.rewards.regional_rewards`: each CAV's local reward averaged
  over itself and its nearest CAVs ahead/behind on its own and its side path.

Conventions: every per-vehicle input is a (B, n) array (x, y [m], heading, steering [rad],
speed [m/s] float64; lane int64 global roadmap ids; crashed bool). All vehicles are CAVs (pure
CAV traffic), vehicle id = column index, so `world.cav_ids` order is column order; every
episode of a call has the same n (no padding). Corridor zones (lane = 6 k + l) are handled.

How exactness is kept: every value is computed with the scalar code's elementwise operations in
its order (IEEE operations are exact-rounded, so the same operations give the same bits);
reductions that could reorder sums are written out (the reward's neighbour mean is numpy's
sequential sum v0 + v1 + ... of up to 5 values, then / count); min/argmin/sort ties follow the
scalar code's first-index rules; the pair pre-filter of `geometry.pairs_within_x` is reproduced
as its own comparisons x_j <= x_i + reach, x_j >= x_i - reach (not |x_j - x_i| <= reach, which
rounds differently); Python's `** 2` is libm `pow`, not x * x, so `np.power` with an array
exponent (also libm `pow`) stands for it. The elementwise transcendental functions (cos, sin,
tan, arctan, exp, log, pow) are numpy's on arrays; they equal Python's `math` on the machine
this was checked on (numpy 2.4, AVX2, glibc); a numpy build whose SIMD versions differ from
libm would break the equality of `regional_rewards` (scalar: `math.exp`/`math.log`) first.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from v2x_mass import roadmap
from v2x_mass.dynamics import LENGTH_M, WIDTH_M
from v2x_mass.observation import (N_FEATURES, N_ROWS, OBS_SIZE, PERCEPTION_M, _RELATIVE,
                                  _SCALE)
from v2x_mass.shield import OBSTACLE_PASS_GAP_M, STANDSTILL_GAP_M, TAU_S

from ..invariants import (BRAKE_STEP_MPS, DT_S, LOOKAHEAD_M, VIOLATION_TOL_M,
                          _extent_x, _extent_y, braking_run_margin)
from ..metrics import HEADWAY_CAP_M, OBSTACLE_WINDOW_M

_LPZ = roadmap.LANES_PER_ZONE
_OB_Y_M = roadmap.OBSTACLE_Y_M                 # the World's default Obstacle: (420 m, 4 m), 2 x 2 m
_OB_HALF_M = roadmap.OBSTACLE_SIZE_M / 2.0
NO_FRONT = -2                                  # `first_front` where no barrier is broken


def _f(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def _zone_offset_m(lane: np.ndarray) -> np.ndarray:
    """`roadmap.zone_offset_m(roadmap.zone_of(lane))` [m]: int zone times 1,420.0."""
    return (lane // _LPZ).astype(np.float64) * roadmap.ZONE_LENGTH_M


def _obstacle_x_m(x: np.ndarray) -> np.ndarray:
    """`World.obstacle_x`: the obstacle's x [m] of the zone containing each x."""
    return roadmap.zone_at(x) * roadmap.ZONE_LENGTH_M + roadmap.OBSTACLE_X_M


def _within_x(x: np.ndarray, reach_m: float) -> np.ndarray:
    """(B, n, n) [b, i, j]: j != i is a pair of `geometry.pairs_within_x(x, reach_m)` (its
    searchsorted bounds are x_i - reach <= x_j <= x_i + reach, rounded as written)."""
    xi, xj = x[:, :, None], x[:, None, :]
    out = (xj >= xi - reach_m) & (xj <= xi + reach_m)
    n = x.shape[1]
    out &= ~np.eye(n, dtype=bool)
    return out


def _gaps_ahead_m(x: np.ndarray, lane: np.ndarray) -> np.ndarray:
    """`metrics.gaps_ahead_m(x, y, lane, arange(n), None)`: (B, n) centre-to-centre x distance
    [m] to the nearest front on the lane or its next lane (not from the merge lane), capped at
    60 m, obstacle ignored."""
    dx = x[:, None, :] - x[:, :, None]                     # [b, ego i, front j] = x_j - x_i
    ok = (_within_x(x, HEADWAY_CAP_M) & roadmap.on_path(lane[:, :, None], lane[:, None, :])
          & (dx > 0))
    return np.where(ok, dx, HEADWAY_CAP_M).min(axis=2, initial=HEADWAY_CAP_M)


# -- 1. observations ---------------------------------------------------------------------------
def observations(x, y, heading, speed, lane, range_m: float = PERCEPTION_M) -> np.ndarray:
    """(B, n, 30) float32: [b, i] = `observe(own_i, every other vehicle of episode b, exact)`.

    Row 0 the ego absolute (x in its zone's frame), rows 1-4 the 4 nearest others within
    `range_m` [m] (dx^2 + dy^2 < range^2) by (|dx|, id), relative x, y, vx, vy, absolute heading;
    absent rows 0; each row [presence, x/150 m, y/12 m, vx/45 m/s, vy/45 m/s, heading/(pi/2)]."""
    x, y, h, v = _f(x), _f(y), _f(heading), _f(speed)
    lane = np.asarray(lane, dtype=np.int64)
    b_, n = x.shape
    feats = np.stack([np.ones_like(x), x, y, v * np.cos(h), v * np.sin(h), h], axis=-1)
    out = np.zeros((b_, n, N_ROWS, N_FEATURES))
    out[:, :, 0] = feats
    out[:, :, 0, 1] -= _zone_offset_m(lane)
    if n > 1:
        dx = x[:, None, :] - x[:, :, None]                 # o.x - own.x
        dy = y[:, None, :] - y[:, :, None]
        near = (dx * dx + dy * dy < range_m * range_m) & ~np.eye(n, dtype=bool)
        key = np.where(near, np.abs(dx), np.inf)
        k = min(N_ROWS - 1, n - 1)
        order = np.argsort(key, axis=2, kind="stable")[:, :, :k]   # ties: the lower id
        present = np.take_along_axis(near, order, axis=2)             # (B, n, k)
        others = feats[np.arange(b_)[:, None, None], order]           # (B, n, k, 6)
        rel = others - feats[:, :, None, :] * _RELATIVE
        out[:, :, 1:1 + k] = np.where(present[..., None], rel, 0.0)
    out /= _SCALE
    return out.reshape(b_, n, OBS_SIZE).astype(np.float32)


# -- 2. headways -------------------------------------------------------------------------------
def headways(x, y, heading, speed, lane) -> np.ndarray:
    """(B, n) float64 time headway [s] of every CAV (`metrics.headways(world)`, no exclusions):
    (gap - 5 m) / max(v cos(heading), 1 m/s), the gap [m] the nearest front on the path within
    60 m or the obstacle if nearer ahead within |dy| <= 2 m."""
    x, y, h, v = _f(x), _f(y), _f(heading), _f(speed)
    lane = np.asarray(lane, dtype=np.int64)
    d = _gaps_ahead_m(x, lane)
    dxo = _obstacle_x_m(x) - x
    near = (dxo > 0) & (np.abs(_OB_Y_M - y) <= OBSTACLE_WINDOW_M)
    d = np.where(near, np.minimum(d, dxo), d)
    vx = v * np.cos(h)
    return (d - LENGTH_M) / np.maximum(vx, 1.0)


# -- 3. invariant margins ----------------------------------------------------------------------
class InvariantTick(NamedTuple):
    """One tick of `InvariantMonitor.after_tick`, per episode (b).

    A caller reproduces the monitor with: if n_pairs[b]: min_barrier = min(min_barrier,
    min_barrier_m[b]), the same for the gap; barrier_violations += barrier_violations[b]; ...;
    unexplained += sum of ego_barrier_violations[b, e] over the egos e not explained; the first
    violation (first_ego, first_front, first_barrier_m) where barrier_violations[b] > 0."""

    n_pairs: np.ndarray                  # (B,) int64 ego/front pairs checked (obstacle included)
    min_barrier_m: np.ndarray            # (B,) float64 min braking-barrier margin [m]; inf: none
    min_gap_margin_m: np.ndarray         # (B,) float64 min gap margin now [m]; inf: no pair
    barrier_violations: np.ndarray       # (B,) int64 pairs with barrier < -1e-9 m
    gap_violations: np.ndarray           # (B,) int64 pairs with gap margin < -1e-9 m
    ego_barrier_violations: np.ndarray   # (B, n) int64 barrier violations per ego
    first_ego: np.ndarray                # (B,) int64 ego of argmin barrier; -1 where no violation
    first_front: np.ndarray              # (B,) int64 its front, -1 the obstacle; NO_FRONT (-2)
                                         # where no violation
    first_barrier_m: np.ndarray          # (B,) float64 its margin [m]; nan where no violation


def invariant_margins(x, y, heading, speed, steering, lane, crashed) -> InvariantTick:
    """The ground-truth barrier invariants of one tick (`invariants.pair_margins` as
    `InvariantMonitor.after_tick` uses them; no insiders excluded).

    Pairs: every non-crashed ego i and non-crashed vehicle j ahead (0 < dx < 120 m) on i's path
    or overlapping it laterally, plus the obstacle for the non-crashed egos behind it (in their
    zone) overlapping it laterally. As `pair_margins`, the braking run is simulated only for
    the pairs whose lower bound (now minus the ego's stopping distance) is <= 0 m; the others'
    barrier margin is their upper bound, the gap margin now (so a minimum > 0 is the scalar's,
    not always the true run's minimum; the violations, all among the run pairs, are exact).
    Pair order for the argmin: ego-major then front, obstacle pairs after all vehicle pairs,
    as `pair_margins`."""
    x, y, h, v, st = _f(x), _f(y), _f(heading), _f(speed), _f(steering)
    lane = np.asarray(lane, dtype=np.int64)
    crashed = np.asarray(crashed, dtype=bool)
    b_, n = x.shape
    course = h + np.arctan(0.5 * np.tan(st))
    ex = _extent_x(h, LENGTH_M, WIDTH_M)
    ey = _extent_y(h, LENGTH_M, WIDTH_M)
    live = ~crashed
    # vehicle pairs [b, ego i, front j]
    dx = x[:, None, :] - x[:, :, None]
    in_lane = roadmap.on_path(lane[:, :, None], lane[:, None, :])
    overlap = np.abs(y[:, None, :] - y[:, :, None]) < (ey[:, :, None] + ey[:, None, :])
    pick = (_within_x(x, LOOKAHEAD_M) & (dx > 0) & (dx < LOOKAHEAD_M) & (in_lane | overlap)
            & live[:, :, None] & live[:, None, :])
    gap = (dx - ex[:, :, None]) - ex[:, None, :]
    shape = (b_, n, n)
    ev = np.broadcast_to(v[:, :, None], shape)
    wv = np.broadcast_to(v[:, None, :], shape)
    ws = np.broadcast_to(np.cos(course)[:, None, :], shape)
    # the obstacle [b, ego i]
    ob_x = _obstacle_x_m(x)
    near = live & (ob_x - x > 0) & (np.abs(_OB_Y_M - y) < ey + _OB_HALF_M)
    ob_gap = ob_x - x - ex - _OB_HALF_M
    # all candidate pairs in pair_margins' order: (n x n) ego-major, then n obstacle pairs
    valid = np.concatenate([pick.reshape(b_, n * n), near], axis=1)
    g_all = np.concatenate([gap.reshape(b_, n * n), ob_gap], axis=1)
    ev_all = np.concatenate([ev.reshape(b_, n * n), v], axis=1)
    wv_all = np.concatenate([wv.reshape(b_, n * n), np.zeros((b_, n))], axis=1)
    ws_all = np.concatenate([ws.reshape(b_, n * n), np.zeros((b_, n))], axis=1)
    d0_all = np.concatenate([np.full((b_, n * n), STANDSTILL_GAP_M),
                             np.full((b_, n), OBSTACLE_PASS_GAP_M)], axis=1)
    ego_all = np.concatenate([np.repeat(np.arange(n), n), np.arange(n)])
    front_all = np.concatenate([np.tile(np.arange(n), n), np.full(n, -1)])

    flat = np.nonzero(valid.ravel())[0]
    barrier = np.full(valid.size, np.inf)
    gapm = np.full(valid.size, np.inf)
    g, e = g_all.ravel()[flat], ev_all.ravel()[flat]
    d0 = d0_all.ravel()[flat]
    now = g - TAU_S * e - d0                    # the run's first term: an upper bound
    gapm[flat] = now
    # pair_margins' lower bound (the ego travels its stopping distance, the front stays) and
    # its choice of the pairs to run: low <= max(the episode's least `now`, 0) (only those can
    # hold the minimum or be < 0); the others report `now`
    k_stop = np.ceil(e / BRAKE_STEP_MPS)
    low = now - DT_S * (k_stop * e - BRAKE_STEP_MPS * k_stop * (k_stop - 1) / 2)
    least = np.where(valid.ravel(), gapm, np.inf).reshape(valid.shape).min(axis=1)
    run = low <= np.maximum(least, 0.0)[flat // valid.shape[1]]
    margin = now.copy()
    margin[run] = braking_run_margin(g[run], e[run], wv_all.ravel()[flat][run],
                               ws_all.ravel()[flat][run], d0[run])
    barrier[flat] = margin
    barrier = barrier.reshape(valid.shape)
    gapm = gapm.reshape(valid.shape)

    bad = valid & (barrier < -VIOLATION_TOL_M)
    n_bad = bad.sum(axis=1)
    per_ego = np.zeros((b_, n), dtype=np.int64)
    rows, cols = np.nonzero(bad)
    np.add.at(per_ego, (rows, ego_all[cols]), 1)
    k = np.argmin(barrier, axis=1)                          # first index of the minimum
    hit = n_bad > 0
    first_b = barrier[np.arange(b_), k]
    return InvariantTick(
        n_pairs=valid.sum(axis=1).astype(np.int64),
        min_barrier_m=barrier.min(axis=1, initial=np.inf),
        min_gap_margin_m=gapm.min(axis=1, initial=np.inf),
        barrier_violations=n_bad.astype(np.int64),
        gap_violations=(valid & (gapm < -VIOLATION_TOL_M)).sum(axis=1).astype(np.int64),
        ego_barrier_violations=per_ego,
        first_ego=np.where(hit, ego_all[k], -1).astype(np.int64),
        first_front=np.where(hit, front_all[k], NO_FRONT).astype(np.int64),
        first_barrier_m=np.where(hit, first_b, np.nan))


# -- 4. regional rewards -----------------------------------------------------------------------
# zone-local side lanes of each zone-local lane (rewards._SIDE_PATHS; lane 0's only past 220 m)
_SIDE_TABLE = np.zeros((_LPZ, _LPZ), dtype=bool)
for _l, _sides in {0: (4, 5), 1: (5,), 4: (0, 1), 5: (1,)}.items():
    _SIDE_TABLE[_l, list(_sides)] = True
_SIDE_FROM_X_M = 220.0


def _local_rewards(weights, speed, x, lane, headway_m, crashed) -> np.ndarray:
    """`rewards.local_reward` elementwise."""
    r_s = np.minimum(np.maximum((speed - 10.0) / 20.0, 0.0), 1.0)
    lx = x - _zone_offset_m(lane)
    sq = np.power(lx - roadmap.OBSTACLE_X_M, np.full(lx.shape, 2.0))   # libm pow, as `** 2`
    r_m = np.where(lane % _LPZ == roadmap.MERGE_LANE, -np.exp(-sq / 1000.0), 0.0)
    moving = speed > 0
    ratio = headway_m / (TAU_S * np.where(moving, speed, 1.0))
    with np.errstate(divide="ignore", invalid="ignore"):
        c_h = np.where(moving, weights.headway_sign * np.log(np.where(moving, ratio, 1.0)), 0.0)
    return (-weights.collision * crashed.astype(np.float64) + weights.speed * r_s
            + weights.merge * r_m + weights.headway * np.minimum(c_h, 0.0))


def regional_rewards(x, lane, speed, crashed, weights, present=None) -> np.ndarray:
    """(B, n) float64: [b, i] = `rewards.regional_rewards(world_b, weights)[i]`, the mean of the
    local rewards of i, then its nearest CAV ahead and behind on its own path (local lanes 0-2
    or 3-5 of its zone), then ahead and behind on its side path, those that exist, summed in that
    order and divided by their count. `weights`: a `rewards.RewardWeights`; `present` (B, n)
    bool: the episode's vehicles (None: all), an absent one is nobody's neighbour."""
    x, v = _f(x), _f(speed)
    lane = np.asarray(lane, dtype=np.int64)
    crashed = np.asarray(crashed, dtype=bool)
    b_, n = x.shape
    local = _local_rewards(weights, v, x, lane, _gaps_ahead_m(x, lane), crashed)
    zone, li = lane // _LPZ, lane % _LPZ
    others = ~np.eye(n, dtype=bool) if present is None else (
        ~np.eye(n, dtype=bool)[None] & np.asarray(present, dtype=bool)[:, None, :])
    same_zone = (zone[:, :, None] == zone[:, None, :]) & others
    own = same_zone & ((li[:, :, None] < 3) == (li[:, None, :] < 3))
    side_ok = (li != 0) | (x - _zone_offset_m(lane) > _SIDE_FROM_X_M)
    side = same_zone & _SIDE_TABLE[li[:, :, None], li[:, None, :]] & side_ok[:, :, None]
    xi, xj = x[:, :, None], np.broadcast_to(x[:, None, :], (b_, n, n))
    ahead = xj > xi
    total = local.copy()
    count = np.ones((b_, n))
    for cands in (own, side):
        for sel, fill, pick in ((cands & ahead, np.inf, np.argmin),
                                (cands & ~ahead, -np.inf, np.argmax)):
            j = pick(np.where(sel, xj, fill), axis=2)       # first index of the extreme
            has = sel.any(axis=2)
            total = total + np.where(has, np.take_along_axis(local, j, axis=1), -0.0)
            count = count + has
    return total / count
