"""One tick of the bicycle model and the controller, against the formulas and highway-env."""

import math

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from v2x_mass.simulator.render import build_highway_road
from v2x_mass import control
from v2x_mass.dynamics import DT_S, bicycle_step


def test_one_tick_against_formula():
    x, y, h, v, a, d = 10.0, 1.0, 0.1, 20.0, 2.0, 0.05
    beta = math.atan(0.5 * math.tan(d))
    xn, yn, hn, vn = bicycle_step(x, y, h, v, a, d)
    assert xn == pytest.approx(x + v * math.cos(h + beta) * DT_S, abs=1e-12)
    assert yn == pytest.approx(y + v * math.sin(h + beta) * DT_S, abs=1e-12)
    assert hn == pytest.approx(h + v * math.sin(beta) / 2.5 * DT_S, abs=1e-12)
    assert vn == pytest.approx(v + a * DT_S, abs=1e-12)
    assert bicycle_step(0, 0, 0, 0.1, -12.5, 0)[3] == 0.0   # speeds never go negative


@settings(max_examples=60, deadline=None)
@given(x=st.floats(0, 600), y=st.floats(-1, 11), h=st.floats(-0.4, 0.4), v=st.floats(0.5, 35),
       lane=st.sampled_from([0, 1, 2, 3, 4, 5]))
def test_step_and_steering_equal_highway_env(x, y, h, v, lane):
    from highway_env.vehicle.controller import ControlledVehicle
    road = build_highway_road()
    ln = control.roadmap.LANES[lane]
    a, b, k = ln.name.split("-")
    veh = ControlledVehicle(road, np.array([x, y]), h, v, target_lane_index=(a, b, int(k)))
    steer = control.steering_control(lane, x, y, h, v)
    assert veh.steering_control((a, b, int(k))) == pytest.approx(steer, abs=1e-9)
    veh.action = {"steering": steer, "acceleration": 1.5}
    veh.step(DT_S)
    xn, yn, hn, vn = bicycle_step(x, y, h, v, 1.5, steer)
    assert tuple(veh.position) == pytest.approx((xn, yn), abs=1e-9)
    assert (veh.heading, veh.speed) == pytest.approx((hn, vn), abs=1e-9)


def test_meta_actions():
    t = control.initial_targets(0, 26.0)
    assert t.speed == 25.0 and t.lane == 0
    assert control.apply_meta_action(t, control.FASTER, 100, 0, 26.0).speed == 30.0
    assert control.apply_meta_action(t, control.SLOWER, 100, 0, 26.0).speed == 20.0
    assert control.apply_meta_action(t, control.LANE_RIGHT, 100, 0, 26.0) == t   # forbidden
    m = control.Targets(5, 25.0)
    assert control.apply_meta_action(m, control.LANE_LEFT, 350, 4, 20.0).lane == 1
    assert control.speed_control(20.0, 30.0) == 6.0 and control.speed_control(30, 10) == -12.5
