"""The shield's proven invariants, checked independently of the shield's own helpers.

The brute-force checks run the world's integrator (`dynamics.bicycle_step`) and the observer of
`simulator.invariants`; neither uses the shield's gap, barrier or margin functions, so a bug in
those is caught here rather than reproduced.
"""

import math

import numpy as np
import pytest

from v2x_mass.simulator import invariants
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
    from v2x_mass.simulator.scenario import Spawn
    from v2x_mass.simulator.world import World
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


def _fronts(core):
    return {f.id: f for f in core.last_call[2]}


def _hss(own, seen=(), states=(), tick=15):
    core = VehicleCore(2, "hss")
    for st in states:
        core.on_message(st)
    core.sense(tick, own, list(seen))
    return core


def _state(vid, tick, x, y, speed, lane, target=None):
    return State(sender=vid, tick=tick, seq=1, send_time=tick * DT_S, x=x, y=y, heading=0.0,
                 speed=speed, course=0.0, lane=lane, hl_action=1,
                 target_lane=lane if target is None else target)


def test_an_aged_adjacent_rear_is_predicted_accelerating_over_its_age():
    from v2x_mass.vehicle import predict_worst_rear
    o = Observed(3, 300.0, 4.0, 0.0, 20.0, 0.0, 5, age_ticks=4)
    p = predict_worst_rear(o, 4)
    x, v = 300.0, 20.0
    for _ in range(4):
        x += v * DT_S
        v += A_MAX_MPS2 * DT_S
    assert p.x == pytest.approx(x) and p.speed == pytest.approx(v) and p.age_ticks == 0


def test_an_aged_neighbour_may_have_drifted_into_the_lane():
    """A vehicle on the merge lane known from a State 10 ticks old may since have moved up to
    v sin(pi/4) per second sideways: it is a front; a fresh one is not."""
    own = Observed(2, 330.0, 0.0, 0.0, 20.0, 0.0, 1)
    old = _hss(own, states=[_state(1, 5, 345.0, 4.0, 20.0, 5)], tick=15)
    old.prepare()
    old.resolve()
    assert 1 in _fronts(old) and _fronts(old)[1].role == "overlap"
    fresh = _hss(own, seen=[Observed(1, 345.0, 4.0, 0.0, 20.0, 0.0, 5)])
    fresh.prepare()
    fresh.resolve()
    assert 1 not in _fronts(fresh)


def test_a_vehicle_half_across_the_lane_line_is_a_front():
    # 2.2 m to the side (closest to the merge lane's centre): footprints 2 m wide plus 0.5 m
    own = Observed(2, 330.0, 0.0, 0.0, 20.0, 0.0, 1)
    core = _hss(own, seen=[Observed(1, 350.0, 2.2, 0.0, 20.0, 0.0, 5)])
    core.prepare()
    core.resolve()
    assert _fronts(core)[1].role == "overlap"


def test_unknown_traffic_beyond_the_perception_edge_is_a_stopped_front():
    from v2x_mass.vehicle import PERCEPTION_M, VIRTUAL_ID
    core = _hss(Observed(2, 100.0, 0.0, 0.0, 30.0, 0.0, 0))
    core.prepare()
    core.resolve()
    f = _fronts(core)[VIRTUAL_ID]
    assert f.x == pytest.approx(100.0 + PERCEPTION_M + 1.0) and f.speed == 0.0
    assert f.next_speed == 0.0 and not f.optional


def test_the_obstacle_is_a_mandatory_front_during_a_lane_change():
    from v2x_mass import control
    ob = Observed(-1, 420.0, 4.0, 0.0, 0.0, 0.0, 5, length=2.0, width=2.0, is_cav=False)
    core = VehicleCore(2, "hss")
    core.sense(15, Observed(2, 400.0, 4.0, 0.0, 10.0, 0.0, 5), [ob])
    core.decide(control.LANE_LEFT)
    core.prepare()
    core.resolve()
    rows = [(f.role, f.standstill_gap, f.optional) for f in core.last_call[2] if f.id == -1]
    assert ("obstacle", shield.OBSTACLE_PASS_GAP_M, False) in rows
    stay = VehicleCore(3, "hss")
    stay.sense(15, Observed(3, 400.0, 4.0, 0.0, 10.0, 0.0, 5), [ob])
    stay.prepare()
    stay.resolve()
    rows = {(f.role, f.standstill_gap, f.optional) for f in stay.last_call[2] if f.id == -1}
    assert rows == {("obstacle", shield.OBSTACLE_PASS_GAP_M, False),
                    ("obstacle-stop", shield.OBSTACLE_STOP_GAP_M, True)}
