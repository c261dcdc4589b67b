"""The shield's proven invariants, checked independently of the shield's own helpers.

The brute-force checks run the world's integrator (`dynamics.bicycle_step`) and the observer of
`simulator.invariants`; neither uses the shield's gap, barrier or margin functions, so a bug in
those is caught here rather than reproduced.
"""

import math

import numpy as np
import pytest

from simulator import invariants
from v2x_mass import shield
from v2x_mass.dynamics import A_MAX_MPS2, DT_S, bicycle_step
from v2x_mass.messages import State
from v2x_mass.vehicle import Observed, VehicleCore

B = 12.5


def _extent_x(heading, length, width):
    return 0.5 * (length * abs(math.cos(heading)) + width * abs(math.sin(heading)))


def test_observer_braking_run_of_known_cases():
    # equal speeds: the gap stays, the ego's speed falls, so the run is tightest now
    m = invariants.braking_run_margin(20.0, 25.0, 25.0, 1.0, 5.2)
    assert m == pytest.approx(20.0 - 0.5 * 25.0 - 5.2, abs=1e-12)
    # a stopped ego behind a stopped front: the gap alone
    assert invariants.braking_run_margin(7.0, 0.0, 0.0, 1.0, 5.2) == pytest.approx(1.8)
    # closing on a stopped front: the explicit-Euler run, summed by hand
    gap, v, worst = 40.0, 20.0, 40.0 - 10.0 - 5.2
    while v > 0:
        gap -= v * DT_S
        v = max(0.0, v - B * DT_S)
        worst = min(worst, gap - 0.5 * v - 5.2)
    assert invariants.braking_run_margin(40.0, 20.0, 0.0, 1.0, 5.2) == pytest.approx(worst)


def _random_pairs(n, seed):
    """Random geometry: headings, steering, lengths, widths, speeds and gaps (a lane-free
    description: the pair is one ego and one front it must stay behind)."""
    rng = np.random.default_rng(seed)
    for _ in range(n):
        he, hf = rng.uniform(-0.35, 0.35, 2)
        de, df = rng.uniform(-0.15, 0.15, 2)          # steering this tick [rad]
        le, lf = rng.uniform(3.5, 12.0, 2)
        we, wf = rng.uniform(1.6, 2.6, 2)
        ve, vf = rng.uniform(0.0, 35.0, 2)
        gap = rng.uniform(0.0, 70.0)
        yield he, hf, de, df, le, lf, we, wf, ve, vf, gap


def test_barrier_rows_keep_the_braking_barrier_on_the_worlds_integrator():
    """The safe input the shield returns (pressing against the bound: nominal +6 m/s^2) keeps the
    braking barrier on the world's own integrator, over random geometry (18,000 cases)."""
    worst, checked = math.inf, 0
    for he, hf, de, df, le, lf, we, wf, ve, vf, gap in _random_pairs(18_000, 7):
        xe = 0.0
        xf = xe + _extent_x(he, le, we) + _extent_x(hf, lf, wf) + gap
        ge = math.cos(he + math.atan(0.5 * math.tan(de)))
        gf = math.cos(hf + math.atan(0.5 * math.tan(df)))
        wf_next = max(0.0, vf - B * DT_S)                 # HSS: the front brakes at the maximum
        ego = shield.Ego(xe, 0.0, he, ve, ge, le, we)
        front = shield.Front(1, xf, 0.0, hf, vf, gf, wf_next, length=lf, width=wf)
        r = shield.safe_input(ego, A_MAX_MPS2, [front])
        if not r.feasible:
            continue
        checked += 1
        # the world integrates both; then both brake at the maximum
        xe1, _, he1, _ = bicycle_step(xe, 0.0, he, ve, r.accel, de)
        xf1, _, hf1, _ = bicycle_step(xf, 0.0, hf, vf, (wf_next - vf) / DT_S, df)
        gap1 = xf1 - xe1 - _extent_x(he1, le, we) - _extent_x(hf1, lf, wf)
        m = invariants.braking_run_margin(gap1, r.next_speed, wf_next, gf, shield.STANDSTILL_GAP_M)
        worst = min(worst, float(m))
    assert checked > 9_000
    assert worst >= -1e-9, f"barrier broken by {worst:.4f} m"


def test_hss_takes_every_front_at_its_strongest_braking():
    core = VehicleCore(2, "hss")
    core.sense(5, Observed(2, 300.0, 0.0, 0.0, 25.0, 0.0, 1), [Observed(1, 330.0, 0.0, 0.0, 25.0,
                                                                        0.0, 1)])
    core.prepare()
    core.resolve()
    (front,) = [f for f in core.last_call[2] if f.id == 1]
    assert front.next_speed == pytest.approx(25.0 - B * DT_S, abs=1e-12)
    assert not front.cooperative


def test_an_aged_neighbour_is_predicted_braking_over_its_age():
    """Known only from a State 5 ticks old, a front is where it could be had it braked at the
    maximum since (the worst case for a follower), at the speed it would have."""
    core = VehicleCore(2, "mass")
    core.on_message(State(sender=1, tick=10, seq=1, send_time=10 * DT_S, x=330.0, y=0.0,
                          heading=0.0, speed=20.0, course=0.0, lane=1, hl_action=1, target_lane=1))
    core.sense(15, Observed(2, 300.0, 0.0, 0.0, 20.0, 0.0, 1), [])    # sensing sees nothing
    core.prepare()
    core.resolve()
    (front,) = [f for f in core.last_call[2] if f.id == 1]
    x, v = 330.0, 20.0
    for _ in range(5):
        x += v * DT_S
        v = max(0.0, v - B * DT_S)
    assert front.x == pytest.approx(x, abs=1e-9) and front.speed == pytest.approx(v, abs=1e-9)
    assert front.next_speed == pytest.approx(max(0.0, v - B * DT_S), abs=1e-9)


def test_observer_sees_a_broken_barrier():
    """The observer is not blind: a follower placed inside the barrier is counted."""
    from simulator.scenario import Spawn
    from simulator.world import World
    from v2x_mass import roadmap
    spawns = [Spawn(0, True, 0, 100.0, roadmap.centre_y(0, 100.0), 25.0, False),
              Spawn(1, True, 0, 120.0, roadmap.centre_y(0, 120.0), 25.0, False)]
    w = World(spawns=spawns)
    mon = invariants.InvariantMonitor(w)
    mon.after_tick()
    # bumper gap 15 m < tau 25 + 5.2 = 17.7 m
    assert mon.barrier_violations == 1 and mon.gap_violations == 1
    assert mon.min_barrier_m == pytest.approx(15.0 - 17.7)
    assert mon.first_violation["ego"] == 0 and mon.first_violation["front"] == 1
