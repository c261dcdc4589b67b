"""The shield's proven invariants, checked on the world's ground truth at every tick.

An observer independent of the shield: it uses neither the vehicle cores' knowledge nor the
shield's gap, barrier or margin helpers, only the world's true state and its own brute-force run
of the world's explicit-Euler integrator. For every CAV e (the ego) and every vehicle j it must
stay behind by ground truth (ahead of it on its lane or the lane it continues on, or overlapping
its footprint laterally), plus the obstacle when e overlaps it laterally:

* **braking barrier** (the barrier the shield proves): if from now both e and j brake at
  12.5 m/s^2, tick by tick on the world's integrator (position advances with the speed at the start
  of the tick; e moves straight along x, the worst case; j keeps its current x-speed share), the
  bumper gap stays >= tau * v_e + d0 at every tick. Its margin is the smallest
  gap_k - tau v_e,k - d0 over the run [m]; it is < 0 iff the barrier is broken.
* **gap**: the bumper gap now is >= tau * v_e + d0 (implied by the barrier; checked on its own).

d0 is the standstill gap (5.2 m) for vehicles and the obstacle's pass gap (2 m, the smallest gap
the shield ever allows it) for the obstacle. A CAV whose shield reported slack or a fallback on
the tick before is an "explained" exception (the shield said it could not meet every row).
"""

from __future__ import annotations

import math

import numpy as np

from v2x_mass import roadmap
from v2x_mass.geometry import pairs_ahead_of
from v2x_mass.dynamics import A_MIN_MPS2, DT_S, LENGTH_M, WIDTH_M
from v2x_mass.shield import OBSTACLE_PASS_GAP_M, STANDSTILL_GAP_M, TAU_S

BRAKE_STEP_MPS = -A_MIN_MPS2 * DT_S      # speed lost per tick braking at the maximum [m/s]
LOOKAHEAD_M = 120.0                      # beyond this a front can never bind (stopping 36 m)
RUN_TICKS = 50                           # > 40 m/s / 0.833 m/s: every braking run has ended
VIOLATION_TOL_M = 1e-9


def _extent_x(heading: np.ndarray, length: float, width: float) -> np.ndarray:
    return 0.5 * (length * np.abs(np.cos(heading)) + width * np.abs(np.sin(heading)))


def _extent_y(heading: np.ndarray, length: float, width: float) -> np.ndarray:
    return 0.5 * (length * np.abs(np.sin(heading)) + width * np.abs(np.cos(heading)))


def braking_run_margin(gap_m, ego_speed, front_speed, front_share, d0_m) -> np.ndarray:
    """min over the discrete braking run of gap_k - tau v_e,k - d0 [m] (arrays broadcast).

    Both brake at 12.5 m/s^2 from now on the world's integrator; the ego moves along x with its
    full speed, the front with its speed times `front_share` (its x-speed share, kept)."""
    gap = np.array(gap_m, dtype=float)
    ve = np.array(ego_speed, dtype=float)
    vf = np.array(front_speed, dtype=float)
    share = np.array(front_share, dtype=float)
    if gap.ndim == 1 and len(gap) <= _SCALAR_PAIRS:      # the same sums, in Python floats
        d0 = np.broadcast_to(np.asarray(d0_m, dtype=float), gap.shape)
        return np.array([_run_margin(*a) for a in zip(gap.tolist(), ve.tolist(), vf.tolist(),
                                                       share.tolist(), d0.tolist())])
    worst = gap - TAU_S * ve - d0_m
    top = float(np.max(np.maximum(ve, vf), initial=0.0))
    for _ in range(min(RUN_TICKS, int(math.ceil(top / BRAKE_STEP_MPS)) + 1)):
        gap = gap + (vf * share - ve) * DT_S
        ve = np.maximum(ve - BRAKE_STEP_MPS, 0.0)
        vf = np.maximum(vf - BRAKE_STEP_MPS, 0.0)
        worst = np.minimum(worst, gap - TAU_S * ve - d0_m)
    return worst


_SCALAR_PAIRS = 8       # up to this many pairs a Python loop is cheaper than numpy's


def _run_margin(gap: float, ve: float, vf: float, share: float, d0: float) -> float:
    """`braking_run_margin` of one pair, operation for operation (so bit for bit) the same."""
    worst = gap - TAU_S * ve - d0
    top = max(ve, vf, 0.0)
    for _ in range(min(RUN_TICKS, int(math.ceil(top / BRAKE_STEP_MPS)) + 1)):
        gap = gap + (vf * share - ve) * DT_S
        ve = max(ve - BRAKE_STEP_MPS, 0.0)
        vf = max(vf - BRAKE_STEP_MPS, 0.0)
        worst = min(worst, gap - TAU_S * ve - d0)
    return worst


def pair_margins(world, exclude=frozenset()) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                      np.ndarray]:
    """(ego ids, front ids (-1 the obstacle), barrier margins [m], gap margins [m]) of every
    ego/front pair the invariant covers at the world's current state. The braking run is
    simulated for the pairs that could hold the minimum or break the barrier; for the others
    (whose lower bound exceeds both) the barrier margin reported is its upper bound, the gap
    margin now. `exclude`: CAVs not checked as egos (insiders; they stay fronts)."""
    ids = np.array([i for i in world.cav_ids if not world.crashed[i] and i not in exclude],
                   dtype=np.int64)
    x, y, h, v, lane = world.x, world.y, world.heading, world.speed, world.lane
    course = h + np.arctan(0.5 * np.tan(world.steering))
    xe, ye, he, ve, le = x[ids], y[ids], h[ids], v[ids], lane[ids]
    e_idx, a, f = pairs_ahead_of(x, ids, LOOKAHEAD_M)   # within the lookahead, by (ego, front)
    dx = x[f] - x[a]
    in_lane = roadmap.on_path(lane[a], lane[f])
    overlap = np.abs(y[f] - y[a]) < (_extent_y(h[a], LENGTH_M, WIDTH_M)
                                     + _extent_y(h[f], LENGTH_M, WIDTH_M))
    pick = (dx > 0) & (dx < LOOKAHEAD_M) & (in_lane | overlap) & ~world.crashed[f]
    e_idx, f, dx = e_idx[pick], f[pick], dx[pick]
    gap = (dx - _extent_x(he[e_idx], LENGTH_M, WIDTH_M)
           - _extent_x(h[f], LENGTH_M, WIDTH_M))
    ego_ids, front_ids = ids[e_idx], f
    ev = ve[e_idx]
    wv, ws = v[f], np.cos(course[f])
    d0 = np.full(len(f), STANDSTILL_GAP_M)
    # the obstacle, for the egos overlapping it laterally
    ob = world.obstacle
    ob_x = world.obstacle_x(xe)
    near = (ob_x - xe > 0) & (np.abs(ob.y - ye) < _extent_y(he, LENGTH_M, WIDTH_M) + ob.width / 2)
    if near.any():
        k = np.nonzero(near)[0]
        ob_gap = ob_x[k] - xe[k] - _extent_x(he[k], LENGTH_M, WIDTH_M) - ob.length / 2
        ego_ids = np.concatenate([ego_ids, ids[k]])
        front_ids = np.concatenate([front_ids, np.full(len(k), -1)])
        gap = np.concatenate([gap, ob_gap])
        ev = np.concatenate([ev, ve[k]])
        wv = np.concatenate([wv, np.zeros(len(k))])
        ws = np.concatenate([ws, np.zeros(len(k))])
        d0 = np.concatenate([d0, np.full(len(k), OBSTACLE_PASS_GAP_M)])
    now = gap - TAU_S * ev - d0                # the run's first term: an upper bound
    # a lower bound: the front never moves back, the ego travels at most its stopping distance
    n = np.ceil(ev / BRAKE_STEP_MPS)
    low = now - DT_S * (n * ev - BRAKE_STEP_MPS * n * (n - 1) / 2)
    barrier = now.copy()
    run = low <= max(float(now.min(initial=np.inf)), 0.0)  # only these can be the minimum or < 0
    if run.any():
        barrier[run] = braking_run_margin(gap[run], ev[run], wv[run], ws[run], d0[run])
    return ego_ids, front_ids, barrier, now


def reported_exception(slack: float, fallback: str | None) -> bool:
    """Whether a shield call said it could not meet every row (slack, or a fallback)."""
    return slack > 1e-9 or fallback is not None


class InvariantMonitor:
    """Accumulates one episode's invariant metrics, tick by tick (after the world moved)."""

    def __init__(self, world, exclude=frozenset()):
        """`exclude`: CAVs outside the promise (insiders), never checked as egos."""
        self.world = world
        self.exclude = frozenset(exclude)
        self.min_barrier_m = math.inf
        self.min_gap_margin_m = math.inf
        self.barrier_violations = 0      # (tick, ego, front) with the braking barrier broken
        self.gap_violations = 0          # (tick, ego, front) with gap < tau v + d0
        self.unexplained_violations: int | None = None   # None: shield reports not seen
        self.announce_mismatches: int | None = None      # None: announcements not seen
        self.max_announce_error_mps = 0.0
        self.max_honest_announce_error_mps = 0.0     # the same, insiders left out
        self.first_violation: dict | None = None

    def after_tick(self, explained: set[int] | None = None,
                   announced: dict[int, float] | None = None,
                   caps: dict[int, float] | None = None) -> None:
        """Check the state the world just reached. `explained`: the CAVs whose last shield call
        reported slack or a fallback; `announced`: each CAV's broadcast next speed [m/s] (its
        SafeInput as its children received it); `caps`: the yield commitments [m/s] the CAVs
        broadcast in their States of the tick. A speed other than announced, or above a
        commitment, is an announce mismatch."""
        w = self.world
        egos, fronts, barrier, gapm = pair_margins(w, self.exclude)
        if len(barrier):
            self.min_barrier_m = min(self.min_barrier_m, float(barrier.min()))
            self.min_gap_margin_m = min(self.min_gap_margin_m, float(gapm.min()))
            bad = barrier < -VIOLATION_TOL_M
            self.barrier_violations += int(bad.sum())
            self.gap_violations += int((gapm < -VIOLATION_TOL_M).sum())
            if bad.any() and self.first_violation is None:
                k = int(np.argmin(barrier))
                self.first_violation = {"tick": int(w.tick), "ego": int(egos[k]),
                                        "front": int(fronts[k]),
                                        "barrier_m": float(barrier[k])}
            if explained is not None:
                self.unexplained_violations = (self.unexplained_violations or 0) + sum(
                    1 for e in egos[bad].tolist() if e not in explained)
        if explained is not None and self.unexplained_violations is None:
            self.unexplained_violations = 0
        if announced is not None:
            err = [abs(float(w.speed[i]) - u) for i, u in announced.items() if not w.crashed[i]]
            ids = [i for i in announced if not w.crashed[i]]
            caps = {i: c for i, c in (caps or {}).items() if not w.crashed[i]}
            ids += list(caps)
            err += [max(0.0, float(w.speed[i]) - c) for i, c in caps.items()]
            self.announce_mismatches = (self.announce_mismatches or 0) + sum(
                1 for e in err if e > 1e-9)
            self.max_announce_error_mps = max([self.max_announce_error_mps, *err])
            self.max_honest_announce_error_mps = max(
                [self.max_honest_announce_error_mps,
                 *(e for i, e in zip(ids, err) if i not in self.exclude)])

    SUMMARY_KEYS = ("min_barrier_m", "min_gap_margin_m", "barrier_violations", "gap_violations",
                    "unexplained_violations", "announce_mismatches")

    def summary(self) -> dict:
        finite = (lambda v: v if math.isfinite(v) else None)   # noqa: E731
        return {"min_barrier_m": finite(self.min_barrier_m),
                "min_gap_margin_m": finite(self.min_gap_margin_m),
                "barrier_violations": self.barrier_violations,
                "gap_violations": self.gap_violations,
                "unexplained_violations": self.unexplained_violations,
                "announce_mismatches": self.announce_mismatches}
