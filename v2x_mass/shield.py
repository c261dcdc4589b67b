"""Control-barrier-function safety shields HSS and MASS: barriers, the QP and its solvers.

One call per CAV per tick. Plain numbers in, a safe input and diagnostics out; the same function
serves the in-process runner and the distributed agents.

Decision variable: the ego's next speed u = v_nom + dv (v_nom = v + a_nom dt), plus a slack eps
penalised with weight 1e9 (reference: 1e18, needlessly ill-conditioned). Hard bounds from the
acceleration limits: u in [max(0, v - 12.5 dt), v + 6 dt].

Each vehicle j ahead of the ego that the ego must stay behind (a "front") contributes two rows:

1. **The paper's CBF row** (spec §3.5, reproduced literally): h = x_j - x_e - tau vx_e - c,
   c = (L_e + L_j)/2 + d0, and h(x+) >= (1 - eta) h(x) - eps with x+ = x + g u dt for ego and
   front. HSS takes the front's worst-case next speed (braking at 12.5 m/s^2); MASS takes a
   parent's actual safe next speed and g-parameter from its messages.
2. **The braking barrier** (ours; this is what makes the promise provable). The world integrates
   positions with the speed at the start of a tick, so the ego's next position is already fixed;
   u decides the future. H(x+) >= 0 requires that if from the next tick the front brakes at
   12.5 m/s^2 and the ego does too, the bumper gap stays >= tau v_e + d0 at every future instant:
       A = gap+ - d0 - m,   H = A - tau u - max(0, u - w - tau b)(u + w - tau b) / (2 b),
   w = g_j v_j+ the front's x-speed, b = 12.5 m/s^2, m = u_max dt / 2 + b dt^2 the explicit-Euler
   excess of a discrete braking run over the continuous one. H is decreasing in u, so the row is
   u <= U_b with U_b = A / tau if A / tau <= w + tau b, else sqrt(w^2 + 2 b A - (b tau)^2).
   If H >= 0 held at the last tick, braking at the maximum keeps it >= 0 (the braking run from
   the next tick is the tail of the one already proven), so the row is always feasible as long as
   every front behaves no worse than the prediction: it never brakes harder than 12.5 m/s^2
   (HSS) or it applies the safe input it announced (MASS).
   H >= 0 implies bumper gap >= tau v + d0, i.e. a time headway >= tau = 0.5 s.

Rows with `optional=True` (MASS yielding to a vehicle that requests a lane change into the
ego's lane; the obstacle's 10 m stop gap) are dropped when even the strongest braking cannot
satisfy them: yielding is cooperation, not safety. A yield front is the CBF row only
(`barrier=False`), with a standstill gap widened by `yield_buffer`; the braking barrier stays on
every real front.

Reference bugs (spec §9) fixed, not copied:
* standstill trap: the reference clamps vx >= 1 m/s in the nominal input, so a CAV below
  0.6 m/s can never restart; here v_nom = v + a_nom dt, unclamped, and a stopped CAV restarts.
* unshielded first ticks: the reference skips the shield while its history has < 2 entries; here
  the shield runs from tick 0 (it needs no history: fronts are read at the current tick).
* corner-test override (HEAD): not used; MASS yields to an adjacent leader that requests (State
  `target_lane`: the policy's request, kept through an aborted permission, as the reference's
  trigger on the requested action) a lane change into the ego's lane.
* magic numbers: ADJ_BUFFER 2.0134 (no derivation given) replaced by the derived `yield_buffer`;
  buffer without the 0.1; the
  181 m virtual vehicles become one stopped virtual front at the perception edge (180 m + 1 m);
  the obstacle stop gap is derived from the steering room needed to leave the merge lane.

The closed form: with every row of the form coef * dv - eps <= rhs (coef > 0), the optimum is
dv = min(0, min_j rhs_j / coef_j, hi) if that is >= lo, eps = 0; else dv = lo (strongest
braking) and eps = max_j (coef_j lo - rhs_j). Clarabel stays selectable: it solves the problem
lexicographically (least slack, then least change of speed; `ClarabelQP`), and a property test
shows it equal to the closed form on random feasible and infeasible instances (1e-6).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from .dynamics import A_MAX_MPS2, A_MIN_MPS2, DT_S, LENGTH_M
from .geometry import half_extent_x

TAU_S = 0.5                                 # time headway
ETA = 0.03125                               # CBF decay per tick (reference configs)
BRAKE_MPS2 = -A_MIN_MPS2                    # 12.5
# The reference's buffer is (a_max + 0.1) dt tau with an unexplained 0.1; ours is the growth of
# tau v in one tick at maximum acceleration, tau a_max dt = 0.2 m.
BUFFER_M = TAU_S * A_MAX_MPS2 * DT_S
STANDSTILL_GAP_M = LENGTH_M + BUFFER_M      # d0 for vehicles: the reference's d_safe at v = 0
# The obstacle at the merge lane's end: a CAV that is not changing lane stops 10 m short of it,
# room enough to steer out later (reaching 2.5 m lateral offset takes ~8 m of travel with the
# lane controller); while a permitted lane change is under way the gap may shrink to 2 m. The 2 m
# barrier is the safety row, always present; the 10 m one is an optional row: after an abort
# (target back to the ramp within 10 m of it) no input can meet it, and it is dropped instead of
# making the barrier infeasible.
OBSTACLE_STOP_GAP_M = 10.0
# The pass gap is what the promise's headway needs: the metric measures the obstacle from the
# CAV's centre less one vehicle length, (d - 5 m) / max(vx, 1 m/s), while the bumper gap is
# d - 3.5 m (half the CAV, half the 2 m obstacle); headway >= tau then needs a bumper gap
# >= tau max(vx, 1) + 1.5 m, which gap >= tau v + 2 m implies. (1 m let the metric go to -0.16 s
# with no collision.)
OBSTACLE_PASS_GAP_M = 2.0
SLACK_WEIGHT = 1e9
YIELD_SLACK_M = 0.1                         # a yield row's equilibrium, strictly inside [m]
TOL = 1e-9
STAGE2_SCALE = 1e4    # stage 2's objective scale: an absolute gap TOL then means ~3e-7 m/s
MIN_COEF = 1e-3 * DT_S


class ShieldInputError(ValueError):
    """Bad input to the shield: NaN, inf, negative speed, unknown lane, ..."""


@dataclass(frozen=True, slots=True)
class Ego:
    x: float
    y: float
    heading: float
    speed: float
    g: float                  # cos(psi + beta) with this tick's steering
    length: float = LENGTH_M
    width: float = 2.0


@dataclass(frozen=True, slots=True)
class Front:
    """A vehicle (or the obstacle) ahead that the ego must stay behind."""

    id: int
    x: float
    y: float
    heading: float
    speed: float
    g: float                  # its x-speed share this tick (GParam or measured course)
    next_speed: float         # its next speed: announced safe input, or worst case
    standstill_gap: float = STANDSTILL_GAP_M
    length: float = LENGTH_M
    width: float = 2.0
    cooperative: bool = False  # next_speed and g come from its own messages (MASS)
    optional: bool = False     # a yield row (cooperation), dropped when infeasible
    role: str = "leader"
    barrier: bool = True       # also a braking-barrier row (False: the CBF row only, a yield)


@dataclass(slots=True)
class Row:
    coef: float
    rhs: float
    front: int
    kind: str                 # "cbf" | "brake"
    optional: bool


@dataclass(slots=True)
class SafeResult:
    accel: float              # m/s^2, applied this tick
    next_speed: float         # m/s
    nominal_next_speed: float
    slack: float
    feasible: bool
    active: list = field(default_factory=list)     # [(front id, kind)]
    cooperative: dict = field(default_factory=dict)  # front id -> used cooperatively?
    fallback: str | None = None                     # why the strongest braking was used


def worst_case_next_speed(speed: float) -> float:
    """A vehicle's next speed if it brakes as hard as a CAV can."""
    return max(0.0, speed - BRAKE_MPS2 * DT_S)


def braking_bound(gap_next: float, w_front: float, d0: float, margin: float) -> float:
    """Largest follower next speed u with H >= 0 (see module docstring)."""
    a = gap_next - d0 - margin
    w = max(w_front, 0.0)
    u1 = a / TAU_S
    if u1 <= w + TAU_S * BRAKE_MPS2:
        return u1
    return math.sqrt(w * w + 2.0 * BRAKE_MPS2 * a - (BRAKE_MPS2 * TAU_S) ** 2)


def braking_barrier(gap_next: float, u: float, w_front: float, d0: float, margin: float) -> float:
    """H for follower next speed u: >= 0 iff both can brake with the headway kept."""
    w = max(w_front, 0.0)
    tb = TAU_S * BRAKE_MPS2
    return (gap_next - d0 - margin - TAU_S * u
            - max(0.0, u - w - tb) * (u + w - tb) / (2.0 * BRAKE_MPS2))


def yield_buffer(rear_speed: float, merger_speed: float) -> float:
    """Extra standstill gap [m] of a MASS yield row, so that its equilibrium admits the merger.

    A yielding rear settles where its CBF row binds: bumper gap = tau v_r + d0 + buffer. The
    merger's permission needs the rear's braking barrier to hold with the rear accelerating for
    one tick (+a_max dt, i.e. tau a_max dt more headway) while the merger brakes at the maximum,
    after both move one tick (the gap shrinks by (v_r - v_m) dt), with the Euler margin m(v_r).
    Within tau b of closing speed (always, here) that is
        gap >= d0 + m(v_r) + tau (v_r + a_max dt) + (v_r - v_m) dt,
    so the buffer must exceed m(v_r) + tau a_max dt + max(0, v_r - v_m) dt (1.10 m at 25/25 m/s;
    without it the equilibrium leaves the permission short and merging deadlocks). A further
    0.1 m keeps it strictly inside.
    The reference's unexplained 2.0134 m plays this role for its own (looser) permission."""
    return (discretisation_margin(rear_speed) + TAU_S * A_MAX_MPS2 * DT_S
            + max(0.0, rear_speed - merger_speed) * DT_S + YIELD_SLACK_M)


def discretisation_margin(speed: float) -> float:
    """Explicit-Euler excess of a discrete braking run from speed <= speed + a_max dt [m]."""
    return (speed + A_MAX_MPS2 * DT_S) * DT_S / 2.0 + BRAKE_MPS2 * DT_S * DT_S


def next_gap(rear_x: float, rear_heading: float, rear_speed: float, rear_g: float,
             rear_length: float, rear_width: float, f: Front) -> float:
    """Bumper gap [m] between a rear vehicle and front f after this tick (positions are fixed)."""
    xr = rear_x + rear_speed * rear_g * DT_S
    xf = f.x + f.speed * f.g * DT_S
    return (xf - xr - half_extent_x(rear_heading, rear_length, rear_width)
            - half_extent_x(f.heading, f.length, f.width))


def _check(values: Sequence[float]) -> None:
    # inf or NaN in any term propagates to the sum (so would an absurd, overflowing value)
    if not math.isfinite(sum(values)):
        raise ShieldInputError(f"non-finite shield input in {tuple(values)!r}")


def build_rows(ego: Ego, nominal_next_speed: float, fronts: Sequence[Front]) -> list[Row]:
    """Every barrier row, each of the form coef * dv - eps <= rhs."""
    _check((ego.x, ego.y, ego.heading, ego.speed, ego.g, nominal_next_speed))
    if ego.speed < 0.0:
        raise ShieldInputError(f"negative ego speed {ego.speed}")
    coef = max(ego.g, 0.0) * DT_S
    coef = coef if coef > MIN_COEF else MIN_COEF
    vx = ego.speed * math.cos(ego.heading)
    margin = discretisation_margin(ego.speed)
    rows: list[Row] = []
    for f in fronts:
        _check((f.x, f.y, f.heading, f.speed, f.g, f.next_speed))
        if f.speed < 0.0 or f.next_speed < 0.0:
            raise ShieldInputError(f"negative speed of vehicle {f.id}")
        c = (ego.length + f.length) / 2.0 + f.standstill_gap
        h = f.x - ego.x - TAU_S * vx - c
        rhs = ETA * h + (f.g * f.next_speed - ego.g * nominal_next_speed) * DT_S
        rows.append(Row(coef, rhs, f.id, "cbf", f.optional))
        if not f.barrier:
            continue
        gap = next_gap(ego.x, ego.heading, ego.speed, ego.g, ego.length, ego.width, f)
        ub = braking_bound(gap, f.g * f.next_speed, f.standstill_gap, margin)
        rows.append(Row(1.0, ub - nominal_next_speed, f.id, "brake", f.optional))
    return rows


def solve_closed_form(rows: Sequence[Row], lo: float, hi: float) -> tuple[float, float]:
    """(dv, eps) minimising dv^2 + K eps^2 subject to the rows and lo <= dv <= hi."""
    ub = hi
    for r in rows:
        b = r.rhs / r.coef
        if b < ub:
            ub = b
    if ub >= lo:
        return (0.0 if ub >= 0.0 else ub), 0.0
    eps = max(r.coef * lo - r.rhs for r in rows)
    return lo, max(eps, 0.0)


class ClarabelQP:
    """The same problem through Clarabel, solved lexicographically (two reused solvers).

    The penalised QP min dv^2 + K eps^2 (K = 1e9, `explicit`) is badly conditioned: Clarabel's
    relative gap is taken of an objective ~K, and its interior point stopped up to 1e-2 m/s short
    of the bound on infeasible instances. Its limit K -> infinity is the lexicographic problem
    solved here, each stage well conditioned with tight tolerances:

    1. the least slack: the LP min eps s.t. coef dv - eps <= rhs (every row), lo <= dv <= hi,
       eps >= 0 (variables z = [dv, eps]);
    2. the least change of speed at that slack: min dv^2 s.t. coef dv <= rhs + eps*,
       lo <= dv <= hi (variable dv).

    Rows are padded to `max_rows` with inactive ones; data are updated in place. Tolerances
    TOL = 1e-9, stage 2 scaled by STAGE2_SCALE (tighter settings end AlmostSolved or stall).
    """

    def __init__(self, max_rows: int = 32, max_iter: int = 200):
        import clarabel
        import scipy.sparse as sp

        self._clarabel = clarabel
        self.max_rows = max_rows
        mr = max_rows
        st = clarabel.DefaultSettings()
        st.verbose = False
        st.presolve_enable = False
        st.max_iter = max_iter
        for name in ("tol_gap_abs", "tol_gap_rel", "tol_feas", "tol_ktratio"):
            setattr(st, name, TOL)
        # stage 1: rows [coef, -1], dv <= hi, -dv <= -lo, -eps <= 0
        a1 = np.zeros((mr + 3, 2))
        a1[:mr, 0], a1[:mr, 1] = 1.0, -1.0
        a1[mr, 0], a1[mr + 1, 0], a1[mr + 2, 1] = 1.0, -1.0, -1.0
        self._a1 = sp.csc_matrix(a1)
        self._b1 = np.full(mr + 3, 1e6)
        self._b1[mr + 2] = 0.0
        self._lp = clarabel.DefaultSolver(sp.csc_matrix((2, 2)), np.array([0.0, 1.0]), self._a1,
                                          self._b1, [clarabel.NonnegativeConeT(mr + 3)], st)
        # CSC order: column 0 rows 0..mr+1, then column 1 rows 0..mr-1, mr+2
        self._ad1 = self._a1.data.copy()
        # stage 2: rows [coef], dv <= hi, -dv <= -lo
        a2 = np.ones((mr + 2, 1))
        a2[mr + 1, 0] = -1.0
        self._a2 = sp.csc_matrix(a2)
        self._b2 = np.full(mr + 2, 1e6)
        self._qp = clarabel.DefaultSolver(sp.csc_matrix(np.eye(1)) * STAGE2_SCALE, np.zeros(1), self._a2,
                                          self._b2, [clarabel.NonnegativeConeT(mr + 2)], st)
        self._ad2 = self._a2.data.copy()

    def explicit(self, rows: Sequence[Row], lo: float, hi: float):
        """(P, q, A, b) of the penalised QP (the paper's form) as dense numpy arrays."""
        n = len(rows)
        a = np.zeros((n + 3, 2))
        b = np.zeros(n + 3)
        for k, r in enumerate(rows):
            a[k] = (r.coef, -1.0)
            b[k] = r.rhs
        a[n], b[n] = (1.0, 0.0), hi
        a[n + 1], b[n + 1] = (-1.0, 0.0), -lo
        a[n + 2], b[n + 2] = (0.0, -1.0), 0.0
        return np.diag([1.0, SLACK_WEIGHT]), np.zeros(2), a, b

    def solve(self, rows: Sequence[Row], lo: float, hi: float) -> tuple[float, float, str]:
        """(dv, eps, status): status "Solved" or the first failing stage's Clarabel status."""
        if len(rows) > self.max_rows:
            raise ShieldInputError(f"{len(rows)} barrier rows exceed the solver's {self.max_rows}")
        mr = self.max_rows
        ad1, b1, ad2, b2 = self._ad1, self._b1, self._ad2, self._b2
        ad1[:mr] = 0.0          # inactive padding rows: 0 dv - eps <= 1 (and 0 dv <= 1)
        b1[:mr] = 1.0
        ad2[:mr] = 0.0
        b2[:mr] = 1.0
        for k, r in enumerate(rows):
            ad1[k] = ad2[k] = r.coef
            b1[k] = r.rhs
        b1[mr], b1[mr + 1] = hi, -lo
        if not (np.isfinite(ad1).all() and np.isfinite(b1).all()):
            return lo, 0.0, "NonFinite"
        self._lp.update(A=ad1, b=b1)
        s1 = self._lp.solve()
        if s1.status != self._clarabel.SolverStatus.Solved:
            return lo, 0.0, str(s1.status)
        eps = max(float(s1.x[1]), 0.0)
        relax = 1e-8 * (1.0 + eps)   # room at the least slack (a single point when eps > 0)
        for k, r in enumerate(rows):
            b2[k] = r.rhs + eps + relax
        b2[mr], b2[mr + 1] = hi, -lo
        self._qp.update(A=ad2, b=b2)
        s2 = self._qp.solve()
        if s2.status != self._clarabel.SolverStatus.Solved:
            return lo, 0.0, str(s2.status)
        return float(s2.x[0]), eps, "Solved"


def safe_input(ego: Ego, nominal_accel: float, fronts: Sequence[Front],
               qp: ClarabelQP | None = None) -> SafeResult:
    """The safe acceleration of one CAV this tick (HSS or MASS: the fronts say which)."""
    _check((nominal_accel,))
    v = ego.speed
    v_min = max(0.0, v + A_MIN_MPS2 * DT_S)
    v_max = v + A_MAX_MPS2 * DT_S
    v_nom = min(max(v + nominal_accel * DT_S, v_min), v_max)
    rows = build_rows(ego, v_nom, fronts)
    lo, hi = v_min - v_nom, v_max - v_nom
    rows = [r for r in rows if not r.optional or r.rhs / r.coef >= lo]
    fallback = None
    if qp is None:
        dv, eps = solve_closed_form(rows, lo, hi) if rows else (0.0, 0.0)
    else:
        dv, eps, status = qp.solve(rows, lo, hi)
        if status != "Solved":
            fallback = f"solver:{status}"
            dv, eps = lo, 0.0
    dv = min(max(dv, lo), hi)
    u = v_nom + dv
    feasible = eps <= 1e-9 and fallback is None
    if eps > 1e-9 and fallback is None:
        # which rows no input met: the barrier's (never, while every front behaves no worse than
        # predicted; see the module docstring) or only the paper's CBF rows (not invariant)
        broken = any(r.kind == "brake" and r.coef * lo > r.rhs + 1e-9 for r in rows)
        fallback = "infeasible:barrier" if broken else "infeasible:cbf"
    active = [(r.front, r.kind) for r in rows if r.coef * dv - eps >= r.rhs - 1e-9]
    coop = {f.id: f.cooperative for f in fronts}
    return SafeResult(accel=(u - v) / DT_S, next_speed=u, nominal_next_speed=v_nom,
                      slack=eps, feasible=feasible, active=active, cooperative=coop,
                      fallback=fallback)


def lane_change_allowed(ego: Ego, adj_front: Front | None,
                        adj_rear: Front | None) -> tuple[bool, str]:
    """Lane-change permission: adjacent front and adjacent rear barriers safe and viable.

    `adj_rear` describes the rear vehicle in the target lane (its own kinematics, with
    next_speed = its worst case for us: accelerating at +6 m/s^2). The ego is assumed to brake at
    the maximum (the worst case for its rear), the adjacent front to brake at the maximum.
    """
    v_min = worst_case_next_speed(ego.speed)
    if adj_front is not None:
        gap = next_gap(ego.x, ego.heading, ego.speed, ego.g, ego.length, ego.width, adj_front)
        h = braking_barrier(gap, v_min, adj_front.g * adj_front.next_speed,
                            adj_front.standstill_gap, discretisation_margin(ego.speed))
        if h < 0.0:
            return False, "adjacent-front"
    if adj_rear is not None:
        me = Front(id=-2, x=ego.x, y=ego.y, heading=ego.heading, speed=ego.speed, g=ego.g,
                   next_speed=v_min, length=ego.length, width=ego.width)
        gap = next_gap(adj_rear.x, adj_rear.heading, adj_rear.speed, adj_rear.g,
                       adj_rear.length, adj_rear.width, me)
        h = braking_barrier(gap, adj_rear.next_speed, ego.g * v_min, adj_rear.standstill_gap,
                            discretisation_margin(adj_rear.speed))
        if h < 0.0:
            return False, "adjacent-rear"
    return True, "ok"
