"""Property tests of the shield, the spec §3.5 live example, bad input, solver failures."""

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings, strategies as st

from v2x_mass import shield
from v2x_mass.dynamics import DT_S


def test_spec_live_example():
    """Reference spec §3.5: the QP's G and h of a live MASS call."""
    x = [319.32, -0.006, 393.77, 0, 378.21, -0.556, 138.32, 0]
    u = [10.416, 0.007, 1.368, 0, 5.254, -0.617, 0, 0]
    g_e, g_oa = 1.0, 0.8167        # g of the adjacent leader implied by the published h[3]
    eta = 0.03125
    q_lon, q_lona = -15.44, -17.45
    v = 10.416 + 0.4522 - 0.4     # speed implied by h[1] = v_max - v_nom
    rows = [
        shield.Row(g_e * DT_S, eta * (x[2] - x[0] + q_lon) + (u[2] - g_e * u[0]) * DT_S, 1, "cbf", False),
        shield.Row(g_e * DT_S, eta * (x[4] - x[0] + q_lona) + (g_oa * u[4] - g_e * u[0]) * DT_S, 2,
                   "cbf", False),
    ]
    hi, lo = (v + 6 * DT_S) - u[0], max(0, v - 12.5 * DT_S) - u[0]
    _, _, a, b = shield.ClarabelQP().explicit(rows, lo, hi)
    published_g = np.array([[0.0667, -1], [0.0667, -1], [1, 0], [-1, 0]])
    published_h = np.array([1.2407, 0.8867, 0.4522, 0.7811])
    # the spec prints its inputs rounded to 2-3 decimals: its own check line evaluates to 1.24086
    assert a[:4] == pytest.approx(published_g, abs=5e-5)
    assert b[:4] == pytest.approx(published_h, abs=3e-4)
    # our row builder gives the same CBF row as the hand-built one, to 1e-9
    ego = shield.Ego(x[0], 0.0, x[1], v, g_e)
    d0 = -q_lon - 5.0 - shield.TAU_S * v * math.cos(x[1])   # so that c + tau vx = -q_lon
    front = shield.Front(1, x[2], 0.0, 0.0, 1.368, 1.0, 1.368, standstill_gap=d0)
    built = shield.build_rows(ego, u[0], [front])[0]
    assert built.rhs == pytest.approx(rows[0].rhs, abs=1e-9)


fronts_st = st.lists(st.tuples(
    st.floats(2.0, 120.0),      # x gap ahead
    st.floats(0.0, 35.0),       # front speed
    st.floats(0.0, 35.0),       # front next speed (clamped below)
    st.floats(0.9, 1.0),        # g
    st.booleans(),              # cooperative
    st.booleans(),              # optional
), min_size=0, max_size=5)


def _make(ego_v, fronts):
    ego = shield.Ego(100.0, 0.0, 0.0, ego_v, 1.0)
    fs = []
    for k, (dx, v, nv, g, coop, opt) in enumerate(fronts):
        nv = min(max(nv, max(0.0, v - 12.5 * DT_S)), v + 6 * DT_S)
        fs.append(shield.Front(k, 100.0 + dx, 0.0, 0.0, v, g, nv, cooperative=coop, optional=opt))
    return ego, fs


@settings(max_examples=300, deadline=None)
@given(ego_v=st.floats(0.0, 35.0), a_nom=st.floats(-12.5, 6.0), fronts=fronts_st)
def test_result_satisfies_every_row_or_reports_slack(ego_v, a_nom, fronts):
    ego, fs = _make(ego_v, fronts)
    r = shield.safe_input(ego, a_nom, fs)
    v_min, v_max = max(0.0, ego_v - 12.5 * DT_S), ego_v + 6 * DT_S
    assert v_min - 1e-9 <= r.next_speed <= v_max + 1e-9          # hard bounds
    rows = [row for row in shield.build_rows(ego, r.nominal_next_speed, fs)]
    dv = r.next_speed - r.nominal_next_speed
    lo = v_min - r.nominal_next_speed
    for row in rows:
        if row.optional and row.rhs / row.coef < lo:
            continue                                             # dropped yield row
        assert row.coef * dv - r.slack <= row.rhs + 1e-9
    if r.slack > 0:
        assert not r.feasible and r.next_speed == pytest.approx(v_min) and r.fallback.startswith("infeasible")
    else:
        assert r.feasible
        # the braking barrier holds at the chosen speed for every mandatory front
        for f in fs:
            gap = shield.next_gap(ego.x, ego.speed, ego.g, ego.length, ego.width, f)
            h = shield.braking_barrier(gap, r.next_speed, f.g * f.next_speed, f.standstill_gap)
            if not f.optional:
                assert h >= -1e-7


QP = shield.ClarabelQP()


@settings(max_examples=300, deadline=None)
@given(ego_v=st.floats(0.0, 35.0), a_nom=st.floats(-12.5, 6.0), fronts=fronts_st)
def test_closed_form_equals_clarabel(ego_v, a_nom, fronts):
    ego, fs = _make(ego_v, fronts)
    a = shield.safe_input(ego, a_nom, fs)
    b = shield.safe_input(ego, a_nom, fs, QP)
    assume(b.fallback is None or b.fallback.startswith("infeasible"))
    # Clarabel solves lexicographically (least slack, then least change of speed): it equals
    # the exact closed form on feasible and infeasible instances alike
    assert b.next_speed == pytest.approx(a.next_speed, abs=1e-6)
    assert b.slack == pytest.approx(a.slack, abs=1e-6)
    assert b.feasible == a.feasible
    if not a.feasible:
        assert a.next_speed == pytest.approx(max(0.0, ego_v - 12.5 * DT_S), abs=1e-12)


def _brute_force_run(gap, u, w, d0):
    """min over the discrete braking run of gap_k - tau u_k - d0, tick by tick (no formula)."""
    beta = 12.5 * DT_S
    worst = gap - 0.5 * u - d0
    while u > 0 or w > 0:
        gap += (w - u) * DT_S
        u, w = max(0.0, u - beta), max(0.0, w - beta)
        worst = min(worst, gap - 0.5 * u - d0)
    return worst


@settings(max_examples=400, deadline=None)
@given(gap=st.floats(-5, 150), u=st.floats(0, 42), w=st.floats(0, 40), d0=st.floats(1, 10))
def test_the_braking_barrier_is_exact_on_the_worlds_integrator(gap, u, w, d0):
    assert shield.braking_barrier(gap, u, w, d0) == pytest.approx(
        _brute_force_run(gap, u, w, d0 + shield.ROUNDING_M), abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(gap=st.floats(-5, 150), w=st.floats(0, 40), d0=st.floats(1, 10))
def test_braking_bound_is_the_root_of_the_barrier(gap, w, d0):
    ub = shield.braking_bound(gap, w, d0)
    d = d0 + shield.ROUNDING_M
    if ub >= 0:
        assert _brute_force_run(gap, ub, w, d) == pytest.approx(0.0, abs=1e-7)
        assert _brute_force_run(gap, ub, w, d0) > 0           # 1 um in hand
        assert _brute_force_run(gap, ub + 1e-3, w, d) < 0


@settings(max_examples=300, deadline=None)
@given(gap=st.floats(0, 150), u=st.floats(0, 42), w=st.floats(0, 40), d0=st.floats(1, 10),
       w_next=st.floats(0, 40))
def test_braking_now_keeps_a_barrier_that_held(gap, u, w, d0, w_next):
    """Recursive feasibility: H(u) >= 0 at this tick and a front no worse than predicted (its
    next x-speed >= w - beta) => strongest braking keeps H >= 0 at the next tick."""
    assume(shield.braking_barrier(gap, u, w, d0) >= 0)
    w1 = max(w_next, w - 12.5 * DT_S)
    gap1 = gap + (w - u) * DT_S
    u1 = max(0.0, u - 12.5 * DT_S)
    assert shield.braking_barrier(gap1, u1, w1, d0) >= -1e-9


def test_bad_input_raises_one_exception_type():
    ego = shield.Ego(0.0, 0.0, 0.0, 20.0, 1.0)
    good = shield.Front(1, 50.0, 0.0, 0.0, 20.0, 1.0, 19.0)
    for bad_ego, fronts, a in [
        (shield.Ego(math.nan, 0, 0, 20, 1), [good], 0.0),
        (ego, [good], math.inf),
        (shield.Ego(0, 0, 0, -1.0, 1), [good], 0.0),
        (ego, [shield.Front(1, 50.0, 0, 0, -3.0, 1.0, 0.0)], 0.0),
        (ego, [shield.Front(1, math.inf, 0, 0, 3.0, 1.0, 0.0)], 0.0),
    ]:
        with pytest.raises(shield.ShieldInputError):
            shield.safe_input(bad_ego, a, fronts)


def test_solver_failure_falls_back_to_strongest_braking():
    ego = shield.Ego(0.0, 0.0, 0.0, 20.0, 1.0)
    f = shield.Front(1, 60.0, 0.0, 0.0, 20.0, 1.0, 19.5)
    qp = shield.ClarabelQP(max_iter=1)                 # a real solver that stops early
    r = shield.safe_input(ego, 6.0, [f], qp)
    assert r.fallback == "solver:MaxIterations" and not r.feasible
    assert r.next_speed == pytest.approx(20.0 - 12.5 * DT_S)
