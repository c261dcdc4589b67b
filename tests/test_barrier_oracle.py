"""The barrier's inputs against an independent oracle (issue #31).

The oracle knows nothing of the shield's helpers: it moves both vehicles one tick with the
world's own integrator (`dynamics.bicycle_step`), measures the bumper gap from the footprints'
x-extents at their headings, and simulates the braking run tick by tick with the same
integrator. The shield's braking row says the largest safe next speed U_b; the oracle checks,
on random pairs concentrated where the barrier binds at high closing speed, that U_b is safe
(the run keeps gap >= tau v + d0 at every tick) and tight (U_b + 1 cm/s is not safe, once the
shield's stated conservatism, its half-diagonal extents, is accounted for).
"""

import math

import numpy as np
import pytest
from hypothesis import example, given, settings, strategies as st

from v2x_mass import shield
from v2x_mass.dynamics import A_MIN_MPS2, DT_S, LENGTH_M, WIDTH_M, bicycle_step


def _extent_x(heading):
    return 0.5 * (LENGTH_M * abs(math.cos(heading)) + WIDTH_M * abs(math.sin(heading)))


def oracle_margin(xe, ve, u, xf, vf, w, d0, heading_f=0.0):
    """min over the braking run of gap - tau v_e - d0 [m], the ego applying next speed u this
    tick and the front w, then both braking at the maximum, all on the world's integrator."""
    ae, af = (u - ve) / DT_S, (w - vf) / DT_S
    xe, _, _, ve = bicycle_step(xe, 0.0, 0.0, ve, ae, 0.0)
    xf, _, _, vf = bicycle_step(xf, 0.0, heading_f, vf, af, 0.0)
    worst = math.inf
    for _ in range(200):
        gap = xf - xe - _extent_x(0.0) - _extent_x(heading_f)
        worst = min(worst, gap - shield.TAU_S * ve - d0)
        if ve == 0.0 and vf == 0.0:
            break
        xe, _, _, ve = bicycle_step(xe, 0.0, 0.0, ve, A_MIN_MPS2, 0.0)
        xf, _, _, vf = bicycle_step(xf, 0.0, heading_f, vf, A_MIN_MPS2, 0.0)
    return worst


def shield_bound(ve, xf, vf, w):
    """U_b from the shield's own row builder (ego at x = 0, both straight)."""
    ego = shield.Ego(0.0, 0.0, 0.0, ve, 1.0)
    f = shield.Front(1, xf, 0.0, 0.0, vf, 1.0, w)
    (brake,) = [r for r in shield.build_rows(ego, ve, [f]) if r.kind == "brake"]
    return ve + brake.rhs


pairs = st.tuples(st.floats(5.0, 40.0),        # ego speed [m/s]
                  st.floats(0.0, 1.0),          # front speed as a share of the ego's
                  st.floats(0.0, 1.0))          # where the bound falls in the ego's range


@settings(max_examples=400, deadline=None)
@given(pairs)
@example((30.0, 0.0, 0.5))       # closing on a stopped front at 30 m/s
@example((35.0, 0.3, 0.5))       # closing at 24.5 m/s: the run binds after the front stops
@example((25.0, 0.95, 0.5))      # nearly equal speeds: the next tick binds (k = 0)
def test_the_braking_bound_is_safe_and_tight_on_the_worlds_integrator(pair):
    ve, share, where = pair
    vf = share * ve
    w = max(0.0, vf + A_MIN_MPS2 * DT_S)         # the front brakes (worst case)
    d0 = shield.STANDSTILL_GAP_M
    # place the front so that U_b falls inside the ego's reachable speeds: bisection on x_f
    lo_u, hi_u = max(0.0, ve - shield.BETA_MPS), ve + 6.0 * DT_S
    target = lo_u + where * (hi_u - lo_u)
    a, b = 0.0, 400.0
    for _ in range(80):
        mid = (a + b) / 2
        a, b = (a, mid) if shield_bound(ve, mid, vf, w) >= target else (mid, b)
    xf = b
    ub = shield_bound(ve, xf, vf, w)
    allowance = shield.EXTENT_ALLOWANCE_M + shield.ROUNDING_M
    safe = oracle_margin(0.0, ve, ub, xf, vf, w, d0)
    assert safe >= allowance - 1e-7, (ve, vf, xf, ub, safe)
    assert safe <= allowance + 1e-6          # tight: the conservatism is the extents only
    over = oracle_margin(0.0, ve, ub + 0.01, xf, vf, w, d0)
    assert over < allowance


def test_the_gap_after_this_tick_is_the_integrators():
    """`next_gap` against both vehicles moved one tick by the world's integrator, headings and
    course shares included (a front turning at 0.3 rad)."""
    rng = np.random.default_rng(0)
    for _ in range(200):
        xe, ve, ge = 0.0, rng.uniform(0, 35), 1.0
        xf, vf, hf = rng.uniform(6, 80), rng.uniform(0, 35), rng.uniform(-0.3, 0.3)
        f = shield.Front(1, xf, 0.0, hf, vf, math.cos(hf), 0.0)
        got = shield.next_gap(xe, ve, ge, LENGTH_M, WIDTH_M, f)
        xe1, _, _, _ = bicycle_step(xe, 0.0, 0.0, ve, 0.0, 0.0)
        xf1, _, _, _ = bicycle_step(xf, 0.0, hf, vf, 0.0, 0.0)
        true_gap = xf1 - xe1 - _extent_x(0.0) - _extent_x(hf)
        # conservative by the half-diagonal extents, never more
        assert true_gap - got == pytest.approx(
            2 * shield.half_diagonal(LENGTH_M, WIDTH_M) - _extent_x(0.0) - _extent_x(hf),
            abs=1e-9)
        assert got <= true_gap + 1e-12
