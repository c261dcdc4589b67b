"""The road map against highway-env lanes built from the same description."""


import numpy as np
import pytest

from v2x_mass.simulator.render import build_highway_road
from v2x_mass import roadmap


def test_lane_lengths_and_merge_section():
    lengths = {ln.name: ln.length for ln in roadmap.LANES}
    assert lengths == {"a-b-0": 320, "b-c-0": 100, "c-d-0": 1000, "j-k-0": 220, "k-b-0": 100,
                       "b-c-1": 100}
    assert (roadmap.MERGE_START_M, roadmap.MERGE_END_M) == (320, 420)
    assert roadmap.centre_y(4, 220.0) == pytest.approx(10.5)
    assert roadmap.centre_y(4, 320.0) == pytest.approx(4.0)
    # the only lane change that exists: merge lane -> main merge section
    assert roadmap.side_lane(5, -1) == 1 and not roadmap.is_reachable_from(5, 350.0, 0.0)
    assert roadmap.is_reachable_from(1, 350.0, 4.0)
    assert not roadmap.is_reachable_from(1, 310.0, 4.0)   # s < 0 before the merge section


def test_geometry_equals_highway_env():
    road = build_highway_road()
    rng = np.random.default_rng(0)
    for ln in roadmap.LANES:
        a, b, k = ln.name.split("-")
        he = road.network.get_lane((a, b, int(k)))
        assert he.length == pytest.approx(ln.length)
        for _ in range(50):
            x = rng.uniform(ln.x0, ln.x1)
            y = rng.uniform(-2, 12)
            s, r = he.local_coordinates(np.array([x, y]))
            s2, r2 = roadmap.local_coordinates(ln.id, x, y)
            assert (s, r) == pytest.approx((s2, r2), abs=1e-9)
            assert he.heading_at(s) == pytest.approx(roadmap.heading_at(ln.id, s), abs=1e-12)
            assert bool(he.is_reachable_from(np.array([x, y]))) == roadmap.is_reachable_from(ln.id, x, y)


def test_closest_lane_vectorised_matches_scalar():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 600, 500)
    y = rng.uniform(-2, 11, 500)
    vec = roadmap.closest_lanes(x, y)
    assert [roadmap.closest_lane(a, b) for a, b in zip(x, y)] == vec.tolist()
    assert roadmap.closest_lane(330.0, 1.9) == 1 and roadmap.closest_lane(330.0, 2.1) == 5
