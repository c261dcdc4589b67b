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
2. **The braking barrier** (ours; this is what makes the promise provable), exact on the world's
   integrator. The world advances positions with the speed at the start of a tick, so the gap
   after this tick, G_0 = gap+, is already fixed; u (the ego's next speed) decides the future.
   The braking run from the next tick: both brake at b = 12.5 m/s^2, tick by tick, speeds
   u_k = max(0, u - k beta) and w_k = max(0, w - k beta) (beta = b dt, w = g_j v_j+ the front's
   next x-speed), G_{k+1} = G_k + dt (w_k - u_k). H(u) = min_k (G_k - tau u_k) - d0: the bumper
   gap stays >= tau v_e + d0 at every tick of the run (the promise is per tick). Closed form
   (`braking_barrier`): the increments dt (w_k - u_k) + tau (u_k - u_{k+1}) never decrease while
   the ego closes in, so
   * u <= w + tau b: the minimum is at k = 0, H = gap+ - d0 - tau u;
   * u > w + tau b: it is at k0 = max(p, ceil((u - tau b) / beta)), after the front has stopped
     (p = ceil(w / beta) ticks, distance S_w = dt (p w - beta p (p - 1) / 2)) and once the ego
     is down to tau b: H = gap+ + S_w - F_k0(u) - d0 with F_k(u) = dt (k u - beta k (k - 1) / 2)
     + tau (u - k beta), linear in u.
   H is decreasing in u, so the row is u <= U_b (`braking_bound`): U_b = (gap+ - d0) / tau if
   that is <= w + tau b, else min over integers k >= p of (R + dt beta k (k - 1) / 2 + tau k beta)
   / (dt k + tau), R = gap+ + S_w - d0 (each line F_k <= R; the minimum of this convex function
   of k is at the floor or ceiling of its stationary point). A property test checks both against
   a brute-force run (tests/test_shield.py).
   Recursive feasibility: if H(u) >= 0 held for the speed applied at the last tick, then braking
   at the maximum now (next speed max(0, u - beta)) has as its braking run the tail of the run
   already proven, if the front behaves no worse than predicted: it never brakes harder than
   12.5 m/s^2, which no vehicle can; so the strongest braking always meets the row.
   Conservative choices that keep it so: the ego moves along x with its full speed, the front's
   x-speed loses beta per tick (its true loss is g beta <= beta).
   **One compromised CAV** (or any number): the barrier rows take every front from its own
   sensed state alone, worst case, whatever it announced (`barrier_terms`): next speed
   max(0, v - beta), g the smaller of its announced g and its sensed course's cosine. A MASS
   parent's announced next speed and g enter only the paper's CBF row (and no permission), so a
   lie, plausible or not, can loosen only a row the proof does not use: with sensing on, the
   argument above holds for every honest CAV whatever a neighbour announces within the schema's
   bounds. The price is nil where the closing speed is below tau b (then H does not depend on
   w at all: case k = 0), i.e. almost always; the measured cooperation gain is unchanged
   (docs/results/insider.md). A lie is still seen (`plausibility`): an implausible announcement is never
   used, and a plausible one is caught at the next tick (announced next speed against the
   speed sensed), after which the sender loses cooperation for `plausibility.QUIET_TICKS`.
   What sensing does not cover (V2V-only awareness) is not covered: a vehicle known only from
   its own States is where it says it is.
   H >= 0 implies bumper gap >= tau v + d0, i.e. a time headway >= tau = 0.5 s. d0 carries
   `ROUNDING_M` (1 um) against floating-point rounding.
   (Before this, H was the continuous run less a fixed explicit-Euler margin of
   (u_max dt / 2 + b dt^2), 0.90 m at 25 m/s: it kept MASS 0.9 m behind where its parents'
   announcements would allow.)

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

from .dynamics import A_MAX_MPS2, A_MIN_MPS2, DT_S, LENGTH_M, WIDTH_M
from .geometry import half_diagonal

TAU_S = 0.5                                 # time headway
ETA = 0.03125                               # CBF decay per tick (reference configs)
BRAKE_MPS2 = -A_MIN_MPS2                    # 12.5
BETA_MPS = BRAKE_MPS2 * DT_S                # speed lost per tick braking at the maximum [m/s]
# The exact barrier binds at equality; this much [m] is kept in hand against floating-point
# rounding of the world's sums (without it the ground-truth observer saw -8e-9 m)
ROUNDING_M = 1e-6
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
# what two footprints' half diagonals add to their half lengths (the barrier's gap, `next_gap`)
EXTENT_ALLOWANCE_M = 2.0 * (half_diagonal(LENGTH_M, WIDTH_M) - LENGTH_M / 2.0)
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
    course_g: float | None = None  # cos(course) as sensed (or last stated): the barrier's g for a
                                   # cooperative front (None: `g`, which then is that already)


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


def stopping_ticks(speed: float) -> int:
    """Ticks a vehicle braking at the maximum still moves: ceil(v / beta)."""
    return math.ceil(speed / BETA_MPS - 1e-12) if speed > 0.0 else 0


def run_distance(speed: float, ticks: int) -> float:
    """Distance [m] the world's integrator moves a vehicle braking at the maximum from `speed`
    in `ticks` ticks, unclipped: dt (k v - beta k (k - 1) / 2)."""
    return DT_S * (ticks * speed - BETA_MPS * ticks * (ticks - 1) / 2.0)


def braking_barrier(gap_next: float, u: float, w_front: float, d0: float) -> float:
    """H for follower next speed u [m]: >= 0 iff both can brake, tick by tick, with the
    headway kept (module docstring)."""
    w = max(w_front, 0.0)
    tb = TAU_S * BRAKE_MPS2
    d0 = d0 + ROUNDING_M
    if u <= w + tb:
        return gap_next - d0 - TAU_S * u
    k = max(stopping_ticks(w), math.ceil((u - tb) / BETA_MPS - 1e-12))
    return (gap_next + run_distance(w, stopping_ticks(w)) - run_distance(u, k)
            - TAU_S * (u - k * BETA_MPS) - d0)


def braking_bound_k(gap_next: float, w_front: float, d0: float) -> tuple[float, int | None]:
    """(U_b, k): the largest follower next speed with H >= 0, and the tick of the run where the
    headway binds (None: the next tick, k = 0, where U_b does not depend on w)."""
    w = max(w_front, 0.0)
    d0 = d0 + ROUNDING_M
    u1 = (gap_next - d0) / TAU_S
    if u1 <= w + TAU_S * BRAKE_MPS2:
        return u1, None
    p = stopping_ticks(w)
    r = gap_next + run_distance(w, p) - d0
    a, c = DT_S * BETA_MPS / 2.0, TAU_S * BETA_MPS - DT_S * BETA_MPS / 2.0

    def line(k: int) -> float:        # F_k(u) <= R  <=>  u <= line(k)
        return (r + a * k * k + c * k) / (DT_S * k + TAU_S)
    disc = (a * TAU_S) ** 2 - a * DT_S * (c * TAU_S - DT_S * r)
    ks = {p}
    if disc >= 0.0:
        k_star = (-a * TAU_S + math.sqrt(disc)) / (a * DT_S)
        ks |= {max(p, math.floor(k_star)), max(p, math.ceil(k_star))}
    best = min(ks, key=line)
    return line(best), best


def braking_bound(gap_next: float, w_front: float, d0: float) -> float:
    """Largest follower next speed u with H >= 0 (module docstring)."""
    return braking_bound_k(gap_next, w_front, d0)[0]


def yield_buffer(rear_speed: float, merger_speed: float) -> float:
    """Extra standstill gap [m] of a MASS yield row, so that its equilibrium admits the merger.

    A yielding rear settles where its CBF row binds: bumper gap = tau v_r + d0 + buffer. The
    merger's permission needs the rear's braking barrier to hold with the rear accelerating for
    one tick (+a_max dt, i.e. tau a_max dt more headway) while the merger brakes at the maximum,
    after both move one tick (the gap shrinks by (v_r - v_m) dt). Within tau b of closing speed
    (always, here) the exact barrier binds at the next tick, and it measures the gap with half
    diagonals (`next_gap`) where the CBF row uses half lengths, so that is
        gap >= d0 + tau (v_r + a_max dt) + (v_r - v_m) dt + 2 (diagonal - length) / 2,
    and the buffer must exceed tau a_max dt + max(0, v_r - v_m) dt + 0.385 m (0.585 m at
    25/25 m/s; without it the equilibrium leaves the permission short and merging deadlocks).
    A further 0.1 m keeps it strictly inside.
    The reference's unexplained 2.0134 m plays this role for its own (looser) permission."""
    return (TAU_S * A_MAX_MPS2 * DT_S + max(0.0, rear_speed - merger_speed) * DT_S
            + EXTENT_ALLOWANCE_M + YIELD_SLACK_M)


def barrier_terms(f: Front) -> tuple[float, float]:
    """(g, next speed) of front f as the braking barrier takes them: from f's own state alone,
    never from what it announced. A cooperative front's announced next speed and g loosen only
    the paper's CBF row; the barrier takes its worst case (braking at the maximum, and the
    smaller of its announced g and its sensed course's), so no announcement, true or false, can
    move the barrier (module docstring, "One compromised CAV")."""
    if not f.cooperative:
        return f.g, f.next_speed
    g = f.g if f.course_g is None else min(f.g, f.course_g)
    return g, worst_case_next_speed(f.speed)


def next_gap(rear_x: float, rear_speed: float, rear_g: float, rear_length: float,
             rear_width: float, f: Front, front_g: float | None = None) -> float:
    """Bumper gap [m] between a rear vehicle and front f after this tick (positions are fixed),
    each footprint's x-extent taken as its largest at any heading, half its diagonal: a vehicle
    that turns during the braking run cannot bring its bumper closer than this gap says (with
    the extents of the current headings the ground-truth gap fell 3.6 cm below a barrier that
    bound, for a CAV steering back from an aborted merge at 3 m/s)."""
    xr = rear_x + rear_speed * rear_g * DT_S
    xf = f.x + f.speed * (f.g if front_g is None else front_g) * DT_S
    return xf - xr - half_diagonal(rear_length, rear_width) - half_diagonal(f.length, f.width)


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
        g, w = barrier_terms(f)
        gap = next_gap(ego.x, ego.speed, ego.g, ego.length, ego.width, f, g)
        ub = braking_bound(gap, g * w, f.standstill_gap)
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
               qp: ClarabelQP | None = None, speed_cap: float | None = None) -> SafeResult:
    """The safe acceleration of one CAV this tick (HSS or MASS: the fronts say which).
    `speed_cap`: a yield commitment the CAV announced this tick (its next speed will not exceed
    it); always >= its current speed, so the strongest braking still meets it."""
    _check((nominal_accel,))
    v = ego.speed
    v_min = max(0.0, v + A_MIN_MPS2 * DT_S)
    v_max = v + A_MAX_MPS2 * DT_S
    if speed_cap is not None:
        v_max = max(min(v_max, speed_cap), v_min)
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
        g, w = barrier_terms(adj_front)
        gap = next_gap(ego.x, ego.speed, ego.g, ego.length, ego.width, adj_front, g)
        h = braking_barrier(gap, v_min, g * w, adj_front.standstill_gap)
        if h < 0.0:
            return False, "adjacent-front"
    if adj_rear is not None:
        me = Front(id=-2, x=ego.x, y=ego.y, heading=ego.heading, speed=ego.speed, g=ego.g,
                   next_speed=v_min, length=ego.length, width=ego.width)
        gap = next_gap(adj_rear.x, adj_rear.speed, adj_rear.g,
                       adj_rear.length, adj_rear.width, me)
        h = braking_barrier(gap, adj_rear.next_speed, ego.g * v_min, adj_rear.standstill_gap)
        if h < 0.0:
            return False, "adjacent-rear"
    return True, "ok"
