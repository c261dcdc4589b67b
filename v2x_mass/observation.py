"""A CAV's policy observation (spec §4.1), computed from its own knowledge only.

The input is what the vehicle core knows at the start of a tick: its own exact state, what its
sensors saw within their range this tick, and the vehicles it knows only from V2V State
messages, aged by the shield's age-of-information prediction (`vehicle.predict_worst_front` for
a vehicle ahead, `predict_worst_rear` behind). Nothing comes from the world's ground truth: with
no sensing and every State lost, rows 1-4 are absent.

5 rows x 6 features [presence, x, y, vx, vy, heading]: row 0 the ego in absolute values (x in
its merge zone's frame, `roadmap.local_x`: every zone of a corridor looks like the merge the
policies were trained on), rows
1-4 the 4 nearest known vehicles within `PERCEPTION_M` (Euclidean), sorted by |dx| then id (all
lanes run along x, so this is highway-env's lane distance), with x, y, vx, vy relative to the
ego and heading absolute; the obstacle (a fixed part of the road map) is not a row. Normalised
by x / 150 m, y / 12 m, v / 45 m/s, heading / (pi/2) rad, unclipped (reference). vx, vy = speed
times the heading direction (highway-env `velocity`, slip ignored). Flattened to 30 float32.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

import numpy as np

from . import roadmap
from .messages import Observed

PERCEPTION_M = 180.0          # the paper's perception / communication distance [m]
N_ROWS = 5
N_FEATURES = 6
OBS_SIZE = N_ROWS * N_FEATURES
X_SCALE_M = 150.0
Y_SCALE_M = 12.0
V_SCALE_MPS = 45.0
HEADING_SCALE_RAD = math.pi / 2.0
_SCALE = np.array([1.0, X_SCALE_M, Y_SCALE_M, V_SCALE_MPS, V_SCALE_MPS, HEADING_SCALE_RAD])
_RELATIVE = np.array([0.0, 1.0, 1.0, 1.0, 1.0, 0.0])   # features taken relative to the ego


def observe(own: Observed, known: Iterable[Observed], range_m: float = PERCEPTION_M) -> np.ndarray:
    """The (30,) float32 observation of the CAV whose state is `own`, knowing `known` (the
    obstacle, negative ids and the ego itself are skipped)."""
    rows = [own]
    near = []
    r2 = range_m * range_m
    for o in known:
        if o.id < 0 or o.id == own.id:
            continue
        dx, dy = o.x - own.x, o.y - own.y
        if dx * dx + dy * dy < r2:
            near.append((abs(dx), o.id, o))
    near.sort(key=lambda t: (t[0], t[1]))
    rows += [o for _, _, o in near[: N_ROWS - 1]]
    s = np.array([[o.x, o.y, o.speed, o.heading] for o in rows])
    x, y, v, h = s[:, 0], s[:, 1], s[:, 2], s[:, 3]
    feats = np.stack([np.ones_like(x), x, y, v * np.cos(h), v * np.sin(h), h], axis=1)
    out = np.zeros((N_ROWS, N_FEATURES))
    out[0] = feats[0]
    out[0, 1] -= roadmap.zone_offset_m(roadmap.zone_of(own.lane))   # x in the ego's merge zone
    out[1:len(rows)] = feats[1:] - feats[0] * _RELATIVE
    out /= _SCALE
    return out.reshape(OBS_SIZE).astype(np.float32)


def ego_position_m(obs: np.ndarray) -> tuple[float, float]:
    """The ego's (x, y) [m] from its observation (row 0: absolute, x in its merge zone)."""
    return float(obs[1]) * X_SCALE_M, float(obs[2]) * Y_SCALE_M
