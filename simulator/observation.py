"""Per-CAV observations (spec §4.1), vectorised in numpy for all CAVs at once.

5 rows x 6 features [presence, x, y, vx, vy, heading]: row 0 the ego in absolute values, rows
1-4 the 4 nearest vehicles within 180 m (Euclidean), sorted by |dx| (all lanes run along x, so
this is highway-env's lane distance), with x, y, vx, vy relative to the ego and heading absolute.
Normalised by x/150, y/12, v/45, heading/(pi/2), unclipped (reference). vx, vy = speed times the
heading direction (highway-env `velocity`, slip ignored). Flattened to 30 values.
"""

from __future__ import annotations

import math

import numpy as np

N_ROWS = 5
N_FEATURES = 6
OBS_SIZE = N_ROWS * N_FEATURES
RANGE_M = 180.0
_SCALE = np.array([1.0, 150.0, 12.0, 45.0, 45.0, math.pi / 2.0])


def observe(world, sensor_range: float = RANGE_M) -> np.ndarray:
    """(n_cavs, 30) float32 observations in `world.cav_ids` order."""
    x, y, v, h = world.x, world.y, world.speed, world.heading
    feats = np.stack([np.ones_like(x), x, y, v * np.cos(h), v * np.sin(h), h], axis=1)
    ids = np.asarray(world.cav_ids)
    n = world.n
    dx = x[None, :] - x[ids][:, None]
    dy = y[None, :] - y[ids][:, None]
    within = dx * dx + dy * dy < sensor_range * sensor_range
    within[np.arange(len(ids)), ids] = False
    key = np.where(within, np.abs(dx), np.inf)
    order = np.argsort(key, axis=1, kind="stable")[:, : N_ROWS - 1]
    out = np.zeros((len(ids), N_ROWS, N_FEATURES))
    out[:, 0] = feats[ids]
    if n > 1:
        rel = feats[order] - feats[ids][:, None, :] * np.array([0, 1, 1, 1, 1, 0])
        rel[..., 0] = 1.0
        present = np.take_along_axis(key, order, axis=1) < np.inf
        rel[~present] = 0.0
        k = rel.shape[1]
        out[:, 1:1 + k] = rel
    out /= _SCALE
    return out.reshape(len(ids), OBS_SIZE).astype(np.float32)
