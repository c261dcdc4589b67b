"""Episode metrics (reference spec §7): collisions, time headway, speed, merging, digest.

Time headway of a CAV = (d - L) / max(vx, 1 m/s), d the centre-to-centre x distance to the
nearest vehicle ahead on its lane or its next lane (the next lane is not used on the merge lane),
capped at 60 m, or to the obstacle if it is ahead within |dy| <= 2 m. `min_headway_s` samples it
at decisions (after each decision's 3 ticks) as the paper; `min_headway_tick_s` at every tick.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, asdict, field

import numpy as np

from v2x_mass import roadmap
from v2x_mass.geometry import pairs_ahead_of
from v2x_mass.dynamics import LENGTH_M

from .invariants import InvariantMonitor

HEADWAY_CAP_M = 60.0
OBSTACLE_WINDOW_M = 2.0          # the obstacle counts when |dy| <= this


def gaps_ahead_m(x, y, lane, ids, obstacle: tuple[float, float] | None) -> np.ndarray:
    """Centre-to-centre x distance [m] from each vehicle in `ids` to the nearest vehicle ahead
    (of all in x, y, lane) on its lane or its next lane (not on the merge lane), capped at 60 m;
    or to `obstacle` (x, y) [m] if it is nearer ahead within |dy| <= 2 m (None: ignored)."""
    x, y, lane, ids = np.asarray(x), np.asarray(y), np.asarray(lane), np.asarray(ids)
    r, a, f = pairs_ahead_of(x, ids, HEADWAY_CAP_M)    # beyond the cap a front does not count
    dx = x[f] - x[a]
    ok = roadmap.on_path(lane[a], lane[f]) & (dx > 0)
    d = np.full(len(ids), HEADWAY_CAP_M)
    np.minimum.at(d, r[ok], dx[ok])
    if obstacle is not None:
        dxo = obstacle[0] - x[ids]
        near = (dxo > 0) & (np.abs(obstacle[1] - y[ids]) <= OBSTACLE_WINDOW_M)
        d = np.where(near, np.minimum(d, dxo), d)
    return d


def time_headways_s(gaps_m, speed, heading) -> np.ndarray:
    """Time headway [s] = (gap - L) / max(vx, 1 m/s) for gaps [m], speeds [m/s], headings [rad]."""
    vx = np.asarray(speed) * np.cos(np.asarray(heading))
    return (np.asarray(gaps_m) - LENGTH_M) / np.maximum(vx, 1.0)


def headways(world, exclude=()) -> np.ndarray:
    """Time headway [s] of every CAV (in `world.cav_ids` order) but those in `exclude` (an
    insider's own headway is not the promise's)."""
    ids = np.asarray([i for i in world.cav_ids if i not in exclude])
    d = gaps_ahead_m(world.x, world.y, world.lane, ids,
                     (world.obstacle_x(world.x[ids]), world.obstacle.y))
    return time_headways_s(d, world.speed[ids], world.heading[ids])


@dataclass
class EpisodeMetrics:
    seed: int
    n_cavs: int
    n_ramp_cavs: int
    collisions: int
    min_headway_s: float
    min_headway_tick_s: float
    mean_speed_mps: float
    merge_percent: float
    ticks: int
    digest: str
    # the shield's proven invariants on ground truth (simulator.invariants); None: not observed
    min_barrier_m: float | None = None
    min_gap_margin_m: float | None = None
    barrier_violations: int = 0
    gap_violations: int = 0
    unexplained_violations: int | None = None
    announce_mismatches: int | None = None
    team_reward: float | None = None     # the episode's team reward (evaluations that ask)
    # misbehaviour the CAVs found in their neighbours' announcements (`v2x_mass.plausibility`)
    misbehaviour_reports: int = 0
    misbehaviour_by_reason: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


class MetricsRecorder:
    """Accumulates one episode's metrics tick by tick."""

    def __init__(self, world, invariants: bool = True, exclude=()):
        """`invariants=False`: no barrier invariants (training rollouts; their fields are None).
        `exclude`: CAVs outside the promise (insiders): their own headways and barriers are not
        counted; what they broadcast still is."""
        self.world = world
        self.exclude = frozenset(exclude)
        self.invariants = InvariantMonitor(world, self.exclude) if invariants else None
        self.reports: Counter = Counter()
        self.min_tick = np.inf
        self.min_decision = np.inf
        self.speeds: list[float] = []

    def after_tick(self, decision_boundary: bool, explained: set[int] | None = None,
                   announced: dict[int, float] | None = None,
                   caps: dict[int, float] | None = None, reports=()) -> None:
        """After the world moved: headways, speeds and the invariants (`explained`, `announced`,
        `caps` as `InvariantMonitor.after_tick`); `reports`: this tick's MisbehaviourReports."""
        w = self.world
        if self.invariants is not None:
            self.invariants.after_tick(explained, announced, caps)
        for r in reports:
            self.reports[r.reason] += 1
        h = float(headways(w, self.exclude).min(initial=np.inf))
        self.min_tick = min(self.min_tick, h)
        if decision_boundary:
            self.min_decision = min(self.min_decision, h)
            self.speeds.append(float(w.speed[w.is_cav].mean()))

    def finish(self) -> EpisodeMetrics:
        w = self.world
        if not self.speeds:   # a crash before the first decision ended
            self.speeds.append(float(w.speed[w.is_cav].mean()))
            self.min_decision = self.min_tick
        return EpisodeMetrics(
            seed=w.seed, n_cavs=int(w.is_cav.sum()),
            n_ramp_cavs=int((w.on_ramp_at_start & w.is_cav).sum()),
            collisions=int(w.collisions), min_headway_s=float(self.min_decision),
            min_headway_tick_s=float(self.min_tick), mean_speed_mps=float(np.mean(self.speeds)),
            merge_percent=float(w.merge_percent()), ticks=int(w.tick), digest=w.digest,
            **(self.invariants.summary() if self.invariants is not None
               else dict.fromkeys(InvariantMonitor.SUMMARY_KEYS)),
            misbehaviour_reports=sum(self.reports.values()),
            misbehaviour_by_reason=dict(sorted(self.reports.items())))


def summarise(episodes: list[EpisodeMetrics]) -> dict:
    """The `summary` object of the JSON document."""
    if not episodes:
        return {"episodes": 0}
    return {
        "episodes": len(episodes),
        "crashed_episodes": sum(1 for e in episodes if e.collisions > 0),
        "collisions": sum(e.collisions for e in episodes),
        "min_headway_s": min(e.min_headway_s for e in episodes),
        "min_headway_tick_s": min(e.min_headway_tick_s for e in episodes),
        "mean_speed_mps": float(np.mean([e.mean_speed_mps for e in episodes])),
        "merge_percent": float(np.mean([e.merge_percent for e in episodes])),
        "min_barrier_m": _min_known(e.min_barrier_m for e in episodes),
        "barrier_violations": sum(e.barrier_violations for e in episodes),
        "gap_violations": sum(e.gap_violations for e in episodes),
        "unexplained_violations": _sum_known(e.unexplained_violations for e in episodes),
        "announce_mismatches": _sum_known(e.announce_mismatches for e in episodes),
        "misbehaviour_reports": sum(e.misbehaviour_reports for e in episodes),
        "misbehaviour_by_reason": dict(sorted(sum(
            (Counter(e.misbehaviour_by_reason) for e in episodes), Counter()).items())),
    }


def standard_error(values) -> float:
    """Standard error of the mean (0 for fewer than two values)."""
    v = np.asarray(values, dtype=float)
    return float(v.std(ddof=1) / np.sqrt(len(v))) if len(v) > 1 else 0.0


def _min_known(values) -> float | None:
    known = [v for v in values if v is not None]
    return min(known) if known else None


def _sum_known(values) -> int | None:
    """The sum, or None when any episode did not observe it."""
    values = list(values)
    return None if any(v is None for v in values) else sum(values)
