"""Vectorised shield arithmetic for the batched simulator.

This module owns the elementwise numpy equivalents of `v2x_mass.shield`'s numeric kernels:
`worst_case_next_speed`, `stopping_ticks` (as float), `run_distance`, `braking_barrier`,
`braking_bound` (the value U_b of `braking_bound_k`), `next_gap` (with the footprints' half
diagonals passed in), `yield_buffer`, and the closed-form solve of the shield's QP over rows
(`solve_closed_form`, rows along the last axis with a `keep` mask). Row building and the choice of
fronts stay with the caller.

Every function broadcasts arrays of any shape and equals the scalar function element by element,
bit for bit (`==`; tests/test_batch_control.py): the scalar operation order is kept, integer
ceil/floor stay float (an int k times a float is float(k) times it), min/max are
np.minimum/np.maximum. Results are float64.
"""

from __future__ import annotations

import numpy as np

from v2x_mass import shield as _shield
from v2x_mass.dynamics import A_MAX_MPS2, DT_S

TAU_S = _shield.TAU_S
BRAKE_MPS2 = _shield.BRAKE_MPS2
BETA_MPS = _shield.BETA_MPS
ROUNDING_M = _shield.ROUNDING_M

_BRAKE_STEP = BRAKE_MPS2 * DT_S              # worst_case_next_speed's `BRAKE_MPS2 * DT_S`
_TB = TAU_S * BRAKE_MPS2                     # tau b
# braking_bound_k's constants, written as there
_A = DT_S * BETA_MPS / 2.0
_C = TAU_S * BETA_MPS - DT_S * BETA_MPS / 2.0
_A_TAU_SQ = (_A * TAU_S) ** 2
_A_DT = _A * DT_S
_C_TAU = _C * TAU_S
_NEG_A_TAU = -_A * TAU_S
_YIELD_BASE = TAU_S * A_MAX_MPS2 * DT_S


def _f(a) -> np.ndarray:
    return np.asarray(a, dtype=np.float64)


def worst_case_next_speed(speed) -> np.ndarray:
    """Vectorised `shield.worst_case_next_speed`."""
    return np.maximum(0.0, _f(speed) - _BRAKE_STEP)


def stopping_ticks(speed) -> np.ndarray:
    """Vectorised `shield.stopping_ticks`, as float64 (integral values)."""
    speed = _f(speed)
    return np.where(speed > 0.0, np.ceil(speed / BETA_MPS - 1e-12), 0.0)


def run_distance(speed, ticks) -> np.ndarray:
    """Vectorised `shield.run_distance` (ticks: integral values, int or float)."""
    k = _f(ticks)
    return DT_S * (k * _f(speed) - BETA_MPS * k * (k - 1.0) / 2.0)


def braking_barrier(gap_next, u, w_front, d0) -> np.ndarray:
    """Vectorised `shield.braking_barrier`: H [m]."""
    gap_next, u = _f(gap_next), _f(u)
    w = np.maximum(_f(w_front), 0.0)
    d0 = _f(d0) + ROUNDING_M
    near = gap_next - d0 - TAU_S * u
    p = stopping_ticks(w)
    k = np.maximum(p, np.ceil((u - _TB) / BETA_MPS - 1e-12))
    far = (gap_next + run_distance(w, p) - run_distance(u, k)
           - TAU_S * (u - k * BETA_MPS) - d0)
    return np.where(u <= w + _TB, near, far)


def _line(r, k):
    """braking_bound_k's line(k) = (r + a k k + c k) / (dt k + tau)."""
    return (r + _A * k * k + _C * k) / (DT_S * k + TAU_S)


def _bound_beyond(r, p) -> np.ndarray:
    """braking_bound_k's min over its candidate ticks of line(k), given r and p = stopping
    ticks of w (the branch u1 > w + tau b)."""
    disc = _A_TAU_SQ - _A_DT * (_C_TAU - DT_S * r)
    ok = disc >= 0.0
    k_star = (_NEG_A_TAU + np.sqrt(np.where(ok, disc, 0.0))) / _A_DT
    lp = _line(r, p)
    lf = _line(r, np.maximum(p, np.floor(k_star)))
    lc = _line(r, np.maximum(p, np.ceil(k_star)))
    return np.where(ok, np.minimum(np.minimum(lp, lf), lc), lp)


def braking_bound(gap_next, w_front, d0) -> np.ndarray:
    """Vectorised `shield.braking_bound`: U_b [m/s]."""
    gap_next = _f(gap_next)
    w = np.maximum(_f(w_front), 0.0)
    d0 = _f(d0) + ROUNDING_M
    u1 = (gap_next - d0) / TAU_S
    p = stopping_ticks(w)
    r = gap_next + run_distance(w, p) - d0
    return np.where(u1 <= w + _TB, u1, _bound_beyond(r, p))


def next_gap(rear_x, rear_speed, rear_g, front_x, front_speed, front_g, rear_half_diag,
             front_half_diag) -> np.ndarray:
    """Vectorised `shield.next_gap` with the half diagonals (geometry.half_diagonal of each
    footprint) given: xf - xr - hd_r - hd_f after this tick."""
    xr = _f(rear_x) + _f(rear_speed) * _f(rear_g) * DT_S
    xf = _f(front_x) + _f(front_speed) * _f(front_g) * DT_S
    return xf - xr - _f(rear_half_diag) - _f(front_half_diag)


def yield_buffer(rear_speed, merger_speed) -> np.ndarray:
    """Vectorised `shield.yield_buffer` [m]."""
    return (_YIELD_BASE + np.maximum(0.0, _f(rear_speed) - _f(merger_speed)) * DT_S
            + _shield.EXTENT_ALLOWANCE_M + _shield.YIELD_SLACK_M)


def solve_closed_form(coef, rhs, keep, lo, hi) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised closed-form solve: rows along the last axis of coef, rhs, keep (bool; rows
    not kept are absent), lo and hi one per row set (the leading shape). Equals
    `shield.solve_closed_form(kept rows, lo, hi)` where a row set keeps any row, and
    `shield.safe_input`'s (0.0, 0.0) where it keeps none. Returns (dv, eps), float64."""
    coef, rhs = _f(coef), _f(rhs)
    keep = np.asarray(keep, dtype=bool)
    coef, rhs, keep = np.broadcast_arrays(coef, rhs, keep)
    lo, hi = _f(lo), _f(hi)
    with np.errstate(divide="ignore", invalid="ignore"):
        b = np.where(keep, rhs / coef, np.inf)
    if b.shape[-1]:
        ub = np.minimum(hi, np.min(b, axis=-1))
        viol = np.max(np.where(keep, coef * lo[..., None] - rhs, -np.inf), axis=-1)
    else:
        ub = np.broadcast_to(hi, b.shape[:-1]).copy()
        viol = np.full(b.shape[:-1], -np.inf)
    any_row = np.any(keep, axis=-1)
    feasible = ub >= lo
    dv = np.where(feasible, np.where(ub >= 0.0, 0.0, ub), lo)
    eps = np.where(feasible, 0.0, np.maximum(viol, 0.0))
    dv = np.where(any_row, dv, 0.0)
    eps = np.where(any_row, eps, 0.0)
    return dv, eps
