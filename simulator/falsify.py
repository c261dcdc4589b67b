"""Falsification: an optimiser searching for counterexamples to the promise.

The search space is adversarial behaviour *within the assumptions the promise makes*:
* the dense scene (its seed) and every CAV's random lane-change policy (its seed);
* hard-braking events: a chosen CAV (by rank from the front) tracks 0 m/s from a chosen tick for
  a chosen duration, so it brakes at up to 12.5 m/s^2 while its own shield still applies and its
  announcements stay true (the behaviour HSS and MASS assume of a front);
* lane-change requests: a chosen CAV asks LANE_LEFT at a chosen decision (cut-ins; the shield's
  permission aborts them when unsafe);
* the V2V channel, within the fault grammar: Bernoulli loss, constant latency, Gilbert-Elliott
  bursts; each is 0 on half of its axis, so that a third of the candidates have a perfect
  channel (where MASS cooperates: the link rule turns cooperation off from moderate loss on);
* awareness: sensing on (180 m) or V2V-only; V2V-only candidates get a perfect channel and no
  insider (its documented limits: under loss, or with a CAV lying about where it is, it cannot
  keep the promise, README);
* one insider (`v2x_mass.insider`) on half of the sensing candidates: an attack and a CAV by
  rank; its own barrier and its announcements are outside the promise, the honest CAVs' are in.
A candidate is a point of [0, 1]^D (`decode`). Its robustness is the smallest of the invariant
margins the observer measures on ground truth (`simulator.invariants`) for the honest CAVs: the
braking barrier [m], and minus the largest gap between an honest CAV's announced and applied
next speed [m/s]; a robustness < 0 is a counterexample.

The optimiser is scipy's differential evolution: derivative-free and global (the objective is
piecewise and discontinuous in the event times), seeded (same seed, same search), with a map
over worker processes. `cma` would add a dependency for no gain on 23 bounded dimensions.
Resumable: every evaluated candidate is appended to `evaluations.jsonl` in the output folder;
a rerun with the same settings reads them back instead of re-simulating, so DE retraces its
path up to where it stopped.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from v2x_mass import control, insider, topology
from v2x_mass.config import parse_faults, parse_insider
from v2x_mass.dynamics import TICKS_PER_DECISION, TICKS_PER_EPISODE
from v2x_mass.observation import PERCEPTION_M
from v2x_mass.policy import RandomPolicy

from .runner import Episode, EpisodeConfig
from v2x_mass.errors import UserError

N_BRAKES = 3
N_LANE_REQUESTS = 3
MAX_CAVS = 11
MAX_BRAKE_TICKS = 45                 # 3 s
MAX_LATENCY_S = 0.1
DIMENSIONS = 2 + 3 * N_BRAKES + 2 * N_LANE_REQUESTS + 4 + 1 + 2
MIN_BUDGET = 2 * 2 * DIMENSIONS      # two generations at the default population (2 per dimension)
SEED_SPACE = 1_000_000
ANNOUNCE_TOL_MPS = 1e-9              # announced vs applied next speed: float rounding only


class FalsifyError(UserError, ValueError):
    """A bad scenario file or falsification setting."""


@dataclass
class Scenario:
    """One candidate: everything needed to re-run it bit for bit."""

    shield: str = "mass"
    traffic: str = "dense"
    seed: int = 0
    policy_seed: int = 0
    ticks: int = TICKS_PER_EPISODE
    faults: str = ""
    brakes: list = field(default_factory=list)         # [[cav rank, start tick, ticks]]
    lane_requests: list = field(default_factory=list)  # [[cav rank, decision]]
    sensing_range: float = PERCEPTION_M                # [m]; 0: V2V-only
    insider: list = field(default_factory=list)        # [cav rank, attack name] or []

    def to_json(self) -> str:
        return json.dumps(asdict(self))

    @classmethod
    def from_json(cls, text: str) -> "Scenario":
        try:
            d = json.loads(text)
            sc = cls(**d)
        except (ValueError, TypeError) as e:
            raise FalsifyError(f"not a scenario: {e}") from None
        parse_faults(sc.faults)
        if sc.insider and (len(sc.insider) != 2 or sc.insider[1] not in insider.IN_PROCESS):
            raise FalsifyError(f"not a scenario: insider {sc.insider!r} is not [rank, attack]")
        return sc


def decode(x, shield: str, traffic: str = "dense", ticks: int = TICKS_PER_EPISODE) -> Scenario:
    """A point of [0, 1]^DIMENSIONS as a scenario."""
    x = np.clip(np.asarray(x, dtype=float), 0.0, 1.0)
    it = iter(x.tolist())

    def pick(n):                 # an integer in [0, n)
        return min(int(next(it) * n), n - 1)
    seed, pseed = pick(SEED_SPACE), pick(SEED_SPACE)
    brakes = [[pick(MAX_CAVS), pick(ticks), 1 + pick(MAX_BRAKE_TICKS)] for _ in range(N_BRAKES)]
    decisions = max(1, ticks // TICKS_PER_DECISION)
    lanes = [[pick(MAX_CAVS), pick(decisions)] for _ in range(N_LANE_REQUESTS)]
    def half(v):                 # 0 on [0, 0.5], then linear to 1
        return max(0.0, 2.0 * v - 1.0)
    drop, lat = half(next(it)), half(next(it)) * MAX_LATENCY_S
    ge_p, ge_r = 0.2 * half(next(it)), 0.05 + 0.95 * next(it)
    faults = ",".join(f for f in (f"drop={drop:.3f}" if drop else "",
                                  f"latency={lat * 1000:.1f}ms" if lat else "",
                                  f"ge={ge_p:.4f}:{ge_r:.4f}" if ge_p else "") if f)
    sensing = 0.0 if next(it) < 0.25 else PERCEPTION_M
    if sensing == 0.0:
        faults = ""
    attacks = list(insider.IN_PROCESS)
    a, rank = pick(2 * len(attacks)), pick(MAX_CAVS)
    liar = [rank, attacks[a]] if a < len(attacks) and sensing > 0.0 else []
    return Scenario(shield, traffic, seed, pseed, ticks, faults, brakes, lanes, sensing, liar)


def _ranks(sc: Scenario) -> list[int]:
    """The scenario's CAVs from the front at the start (rank r: index r mod their number)."""
    w = Episode(sc.seed, EpisodeConfig(traffic=sc.traffic, shield="none")).world
    return topology.topological_order((i, w.x[i]) for i in w.cav_ids)


def scenario_config(sc: Scenario, by_rank: list[int] | None = None) -> EpisodeConfig:
    """The run configuration of a scenario (its liar named by vehicle id)."""
    by_rank = _ranks(sc) if by_rank is None else by_rank
    attacks = ()
    if sc.insider:
        attacks = parse_insider(
            f"{by_rank[sc.insider[0] % len(by_rank)]}:{sc.insider[1]}")
    return EpisodeConfig(traffic=sc.traffic, shield=sc.shield,
                         faults=sc.faults, sensing_range=sc.sensing_range,
                         insider=attacks)


def run_scenario(sc: Scenario, tap=None) -> dict:
    """Simulate one scenario in-process; its metrics and robustness (`tap` as Episode.tap)."""
    by_rank = _ranks(sc)
    ep = Episode(sc.seed, scenario_config(sc, by_rank))
    ep.tap = tap
    w = ep.world
    pols = {}
    for i in w.cav_ids:
        p = RandomPolicy()
        p.reset(sc.policy_seed, i)
        pols[i] = p
    brakes = [(by_rank[r % len(by_rank)], t0, t0 + n) for r, t0, n in sc.brakes]
    requests = {}
    for r, d in sc.lane_requests:
        requests.setdefault(d, set()).add(by_rank[r % len(by_rank)])
    mon = ep.metrics.invariants

    def on_tick(e):
        t = e.world.tick
        held = {i for i, t0, t1 in brakes if t0 <= t < t1}    # for the coming tick
        for i, _, _ in brakes:
            e.cores[i].hold_target_speed(0.0 if i in held else None)
    decision = 0
    while not ep.done and w.tick < sc.ticks:
        obs = ep.observations()
        actions = {i: pols[i].act(obs[k]) for k, i in enumerate(w.cav_ids)}
        for i in requests.get(decision, ()):
            actions[i] = control.LANE_LEFT
        on_tick(ep)
        ep.step_decision(actions, on_tick)
        decision += 1
    m = ep.finish()
    barrier = m.min_barrier_m if m.min_barrier_m is not None else math.inf
    err = mon.max_honest_announce_error_mps
    robustness = barrier if err <= ANNOUNCE_TOL_MPS else min(barrier, -err)
    return {"robustness": robustness, "min_barrier_m": m.min_barrier_m,
            "max_announce_error_mps": mon.max_announce_error_mps, "collisions": m.collisions,
            "min_headway_tick_s": m.min_headway_tick_s, "barrier_violations": m.barrier_violations,
            "ticks": m.ticks, "digest": m.digest}


def _evaluate(args) -> float:
    x, shield, traffic, ticks = args
    r = run_scenario(decode(x, shield, traffic, ticks))
    return float(r["robustness"]) if math.isfinite(r["robustness"]) else 1e6


class Search:
    """One resumable differential-evolution search over scenarios for one shield."""

    def __init__(self, shield: str, budget: int, seed: int, out: Path, workers: int = 1,
                 traffic: str = "dense", ticks: int = TICKS_PER_EPISODE, popsize: int = 2,
                 on_batch=None):
        if budget < DIMENSIONS * popsize * 2:
            raise FalsifyError(f"--budget must be >= {DIMENSIONS * popsize * 2} scenarios "
                               f"(two generations of {DIMENSIONS * popsize}), got {budget}")
        # (the default popsize gives MIN_BUDGET, which `falsify --help` quotes)
        self.shield, self.budget, self.seed, self.workers = shield, budget, seed, workers
        self.traffic, self.ticks, self.popsize, self.on_batch = traffic, ticks, popsize, on_batch
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.log = self.out / f"evaluations-{shield}.jsonl"
        self.cache: dict[tuple, float] = {}
        self.resumed = 0
        if self.log.exists():
            for line in self.log.read_text().splitlines():
                try:
                    d = json.loads(line)
                    self.cache[tuple(d["x"])] = float(d["robustness"])
                except (ValueError, KeyError, TypeError):
                    continue            # a line cut by a kill: evaluated again
            self.resumed = len(self.cache)
        self.evaluated = 0
        self.best: tuple[float, list] = (math.inf, [])

    def _map(self, func, xs):
        xs = [tuple(float(v) for v in x) for x in xs]
        todo = [x for x in xs if x not in self.cache]
        args = [(x, self.shield, self.traffic, self.ticks) for x in todo]
        if self.workers > 1 and len(args) > 1:
            import multiprocessing as mp
            with mp.get_context("spawn").Pool(self.workers) as pool:
                values = pool.map(_evaluate, args)
        else:
            values = [_evaluate(a) for a in args]
        with self.log.open("a") as fh:
            for x, v in zip(todo, values):
                self.cache[x] = v
                fh.write(json.dumps({"x": list(x), "robustness": v}) + "\n")
        self.evaluated += len(xs)
        out = [self.cache[x] for x in xs]
        for x, v in zip(xs, out):
            if v < self.best[0]:
                self.best = (v, list(x))
        if self.on_batch is not None:
            self.on_batch(self.evaluated, self.best[0])
        return out

    def run(self) -> dict:
        from scipy.optimize import differential_evolution

        per_gen = self.popsize * DIMENSIONS
        maxiter = max(1, math.ceil(self.budget / per_gen))
        differential_evolution(_evaluate, [(0.0, 1.0)] * DIMENSIONS, seed=self.seed,
                               popsize=self.popsize, maxiter=maxiter, tol=0.0, polish=False,
                               init="latinhypercube", updating="deferred", workers=self._map)
        worst = decode(self.best[1], self.shield, self.traffic, self.ticks)
        return {"shield": self.shield, "scenarios": self.evaluated, "resumed": self.resumed,
                "worst_robustness": self.best[0], "worst": asdict(worst)}
