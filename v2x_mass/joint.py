"""The joint QP over all CAVs of one tick: the yardstick for leader-to-follower resolution.

minimise sum_i (u_i - n_i)^2 over every CAV's next speed u_i, subject to every CAV's rows at
once. A cooperative front j enters CAV i's rows through u_j: the paper's CBF row is linear in
(u_i, u_j); the braking bound u_i <= U_b(g_j u_j) is convex in u_j, so it is replaced by its
tangent at the decentralised u_j (a conservative linear row that the decentralised solution
meets with equality). Ticks where the decentralised solution needed slack are skipped.

`joint_gap` = decentralised cost - joint cost >= 0: the price of decentralisation. The
decentralised solution must be feasible for the joint problem (tested).
"""

from __future__ import annotations

import math

import numpy as np

from . import shield
from .dynamics import A_MAX_MPS2, A_MIN_MPS2, DT_S


def _rows_of(i: int, call, index: dict, u_dec: np.ndarray):
    """Linear rows (coefficients dict var->coef, rhs) of CAV i's shield call."""
    ego, a_nom, fronts, res = call
    v = ego.speed
    v_nom = res.nominal_next_speed
    coef = max(max(ego.g, 0.0) * DT_S, shield.MIN_COEF)
    vx = ego.speed * math.cos(ego.heading)
    rows = []
    lo = v_nom + (max(0.0, v + A_MIN_MPS2 * DT_S) - v_nom)
    for f in fronts:
        j = index.get(f.id) if f.cooperative else None
        c = (ego.length + f.length) / 2.0 + f.standstill_gap
        h = f.x - ego.x - shield.TAU_S * vx - c
        gap = shield.next_gap(ego.x, ego.speed, ego.g, ego.length, ego.width, f)
        if j is None:
            rhs = shield.ETA * h + (f.g * f.next_speed - ego.g * v_nom) * DT_S
            cbf = ({i: coef}, rhs + coef * v_nom)
            ub = shield.braking_bound(gap, f.g * f.next_speed, f.standstill_gap)
            brk = ({i: 1.0}, ub)
        else:
            rhs = shield.ETA * h - ego.g * v_nom * DT_S
            cbf = ({i: coef, j: -f.g * DT_S}, rhs + coef * v_nom)
            w0 = f.g * u_dec[j]
            ub0, k = shield.braking_bound_k(gap, w0, f.standstill_gap)
            # dU_b/dw: 0 where the next tick binds; else dR/dw / (dt k + tau), R's S_w(w)
            slope = 0.0 if k is None else (DT_S * shield.stopping_ticks(w0)
                                           / (DT_S * k + shield.TAU_S))
            brk = ({i: 1.0, j: -slope * f.g}, ub0 - slope * w0)
        for row in ((cbf, brk) if f.barrier else (cbf,)):    # a yield front: the CBF row only
            if f.optional and row[1] - sum(cf * (lo if k == i else u_dec[k])
                                           for k, cf in row[0].items()) < -1e-12:
                continue      # a yield row the decentralised CAV dropped as infeasible
            rows.append(row)
    return rows


def joint_problem(calls: dict[int, tuple]):
    """(ids, nominal, lo, hi, rows, u_dec) for one tick's shield calls {cav id: last_call}."""
    ids = sorted(calls)
    index = {vid: k for k, vid in enumerate(ids)}
    u_dec = np.array([calls[v][3].next_speed for v in ids])
    nominal = np.array([calls[v][3].nominal_next_speed for v in ids])
    lo = np.array([max(0.0, calls[v][0].speed + A_MIN_MPS2 * DT_S) for v in ids])
    hi = np.array([calls[v][0].speed + A_MAX_MPS2 * DT_S for v in ids])
    rows = []
    for v in ids:
        rows += _rows_of(index[v], calls[v], index, u_dec)
    return ids, nominal, lo, hi, rows, u_dec


def solve_joint(nominal, lo, hi, rows) -> np.ndarray | None:
    """Clarabel solution of the joint QP, or None if it is not Solved."""
    import clarabel
    import scipy.sparse as sp

    n = len(nominal)
    m = len(rows) + 2 * n
    a = np.zeros((m, n))
    b = np.zeros(m)
    for r, (coefs, rhs) in enumerate(rows):
        for k, c in coefs.items():
            a[r, k] = c
        b[r] = rhs
    a[len(rows):len(rows) + n] = np.eye(n)
    b[len(rows):len(rows) + n] = hi
    a[len(rows) + n:] = -np.eye(n)
    b[len(rows) + n:] = -lo
    st = clarabel.DefaultSettings()
    st.verbose = False
    solver = clarabel.DefaultSolver(sp.csc_matrix(2.0 * np.eye(n)), -2.0 * nominal,
                                    sp.csc_matrix(a), b, [clarabel.NonnegativeConeT(m)], st)
    sol = solver.solve()
    if sol.status != clarabel.SolverStatus.Solved:
        return None
    return np.array(sol.x)


def max_violation(u: np.ndarray, lo, hi, rows) -> float:
    """Largest violation of the joint constraints by u (<= 0 means feasible)."""
    worst = float(max((lo - u).max(), (u - hi).max()))
    for coefs, rhs in rows:
        worst = max(worst, sum(c * u[k] for k, c in coefs.items()) - rhs)
    return worst


def tick_gap(calls: dict[int, tuple]) -> tuple[float, float] | None:
    """(decentralised cost - joint cost, decentralised violation), None if skipped."""
    if not calls or any(c[3].slack > 1e-9 or c[3].fallback for c in calls.values()):
        return None
    _, nominal, lo, hi, rows, u_dec = joint_problem(calls)
    u = solve_joint(nominal, lo, hi, rows)
    if u is None:
        return None
    dec = float(((u_dec - nominal) ** 2).sum())
    jnt = float(((u - nominal) ** 2).sum())
    return dec - jnt, max_violation(u_dec, lo, hi, rows)
