"""Footprints and collision tests: rotated rectangles by the separating-axis theorem."""

from __future__ import annotations

import math


def corners(x: float, y: float, heading: float, length: float, width: float):
    c, s = math.cos(heading), math.sin(heading)
    hl, hw = length / 2.0, width / 2.0
    return [(x + dx * c - dy * s, y + dx * s + dy * c)
            for dx, dy in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))]


def rectangles_overlap(a: tuple, b: tuple) -> bool:
    """Whether two rectangles (x, y, heading, length, width) intersect (touching counts)."""
    ca, cb = corners(*a), corners(*b)
    for heading in (a[2], b[2]):
        for ax, ay in ((math.cos(heading), math.sin(heading)),
                       (-math.sin(heading), math.cos(heading))):
            pa = [px * ax + py * ay for px, py in ca]
            pb = [px * ax + py * ay for px, py in cb]
            if max(pa) < min(pb) or max(pb) < min(pa):
                return False
    return True


def half_diagonal(length: float, width: float) -> float:
    """The largest half extent of a footprint along any axis, at any heading [m]."""
    return 0.5 * math.hypot(length, width)


def half_extent_y(heading: float, length: float, width: float) -> float:
    """Half the footprint's extent along y [m]."""
    return abs(length / 2.0 * math.sin(heading)) + abs(width / 2.0 * math.cos(heading))


def pairs_within_x(x, reach_m: float):
    """(i, j) index arrays of every ordered pair i != j with |x_j - x_i| <= reach_m [m],
    sorted by i then j: the candidates of a pairwise test in O(N log N + pairs) instead of N^2
    (every road here runs along x, so a distance test needs only these)."""
    import numpy as np
    x = np.asarray(x, dtype=float)
    n = len(x)
    order = np.argsort(x, kind="stable")
    xs = x[order]
    lo = np.searchsorted(xs, xs - reach_m, "left")
    hi = np.searchsorted(xs, xs + reach_m, "right")
    counts = hi - lo
    starts = np.cumsum(counts) - counts
    rows = np.repeat(np.arange(n), counts)
    cols = np.arange(int(counts.sum())) - np.repeat(starts, counts) + np.repeat(lo, counts)
    i, j = order[rows], order[cols]
    keep = i != j
    i, j = i[keep], j[keep]
    k = np.lexsort((j, i))
    return i[k], j[k]


def pairs_ahead_of(x, ids, reach_m: float):
    """(row, ego, other) index arrays of the pairs of `pairs_within_x` whose ego is one of `ids`
    (row: the ego's position in `ids`), sorted by ego then other."""
    import numpy as np
    ids = np.asarray(ids)
    row = np.full(len(x), -1)
    row[ids] = np.arange(len(ids))
    a, f = pairs_within_x(x, reach_m)
    keep = row[a] >= 0
    return row[a[keep]], a[keep], f[keep]
