"""MAPPO (Yu et al. 2022) for the on-ramp merge, in one readable file.

One actor shared by all CAVs (obs 30 -> 64 -> 64 -> 5 logits); a centralised critic that copes
with 7-11 agents: V(own obs, mean and max of every CAV's obs) -> value. Rollouts of
`episodes_per_update` episodes, GAE(gamma, lambda), clipped surrogate, `epochs` passes of
`minibatches` minibatches, entropy bonus, value normalisation (running mean/std of returns),
gradient clipping, Adam. The reference's "MAPPO" (one update per episode, no entropy, a local
Q critic, RMSprop) is the thing to beat, not to copy.

Determinism: episode k of run seed S uses env seed S * 1_000_003 + k; actions are sampled with a
numpy Generator keyed by (S, update); torch runs single-threaded with the run seed. A run is
checkpointed after every update (actor, critic, optimisers, value normaliser, update counter),
so a killed run resumes exactly where it stopped.
"""

from __future__ import annotations

import csv
import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from v2x_mass.control import N_ACTIONS
from v2x_mass.observation import OBS_SIZE, PERCEPTION_M

from . import controllers
from .acting import Buffer, act
from .rewards import REWARDS
from v2x_mass.errors import UserError

OBS = OBS_SIZE
CKPT_FORMAT = "v2x-mass-mappo-1"


@dataclass(frozen=True)
class TrainConfig:
    controller: str = "marl-mass"
    seed: int = 0
    episodes: int = 1200
    episodes_per_update: int = 4
    gamma: float = 0.99
    gae_lambda: float = 0.95
    clip: float = 0.2
    epochs: int = 5
    minibatches: int = 4
    lr: float = 5e-4
    entropy: float = 0.01
    value_coef: float = 1.0
    max_grad_norm: float = 10.0
    hidden: int = 64
    reward_scale: float = 20.0          # rewards / 20 (reference)
    eval_every: int = 200               # episodes (paper)
    eval_episodes: int = 20
    faults: str = ""                    # V2V fault spec of training and its evaluations
    sensing_range: float = PERCEPTION_M  # onboard sensor range [m]; 0: V2V-only awareness
    profile: str = "provable"           # the shields: "provable" or "paper" (paper-time)

    def __post_init__(self):
        # its text (a parsed `config.Profile` is a str): a checkpoint holds plain data only
        # (torch.load(weights_only=True) refuses any other class)
        object.__setattr__(self, "profile", str(self.profile))

    @property
    def shield(self) -> str:
        return controllers.get(self.controller).shield

    @property
    def reward(self) -> str:
        return controllers.get(self.controller).reward


class CheckpointError(UserError, ValueError):
    """A checkpoint that cannot be loaded: missing, corrupt, truncated or incompatible."""


class LockstepError(UserError, RuntimeError):
    """A process of a lockstep training ended (killed, or stopped by a SIGTERM of its own)
    before its runs finished: each run keeps its last checkpoint."""


def _torch():
    import torch
    torch.set_num_threads(1)
    return torch


def build_nets(hidden: int):
    torch = _torch()
    nn = torch.nn
    actor = nn.Sequential(nn.Linear(OBS, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(),
                          nn.Linear(hidden, N_ACTIONS))
    critic = nn.Sequential(nn.Linear(3 * OBS, 2 * hidden), nn.ReLU(),
                           nn.Linear(2 * hidden, 2 * hidden), nn.ReLU(), nn.Linear(2 * hidden, 1))
    return actor, critic


def export_actor(actor, path: Path) -> None:
    """Write the actor as numpy weights (`v2x_mass.policy` format)."""
    from v2x_mass.policy import save_actor
    save_actor(path, _layers(actor))


@dataclass
class RunState:
    update: int = 0
    episodes: int = 0
    ret_mean: float = 0.0
    ret_var: float = 1.0
    ret_count: float = 1e-4
    best_eval_reward: float = -math.inf      # the best evaluation score (actor-best.npz)
    best_eval_team_reward: float = -math.inf  # the best mean evaluation reward (actor-best-reward)
    history: list = field(default_factory=list)


def _layers(net) -> list[tuple[np.ndarray, np.ndarray]]:
    """A torch MLP's (weight.T, bias) pairs as float64 numpy arrays."""
    return [(m.weight.detach().double().numpy().T.copy(), m.bias.detach().double().numpy().copy())
            for m in net if hasattr(m, "weight")]


def rollout(job) -> tuple[dict, dict]:
    """One training episode: (buffer, episode info). `job` = (TrainConfig, actor layers, critic
    layers, env seed, action-sampling seed); pure, so it runs in any process with the same
    result (numpy forward passes, float64)."""
    from .env import make_env

    c, actor, critic, env_seed, rng_seed = job
    rng = np.random.default_rng(rng_seed)
    env = make_env(traffic="dense", shield=c.shield, reward=c.reward, seed=env_seed,
                   sensing_range=c.sensing_range, faults=c.faults, profile=c.profile,
                   invariants=False)
    obs, _ = env.reset()
    buf = Buffer()
    info = None
    while env.agents:
        agents = list(env.agents)
        o = np.stack([obs[a] for a in agents])
        step = act(actor, critic, o, rng)
        obs, rew, term, trunc, infos = env.step({a: int(x) for a, x in zip(agents, step[1])})
        done = not env.agents
        buf.record(o, step, np.array([rew[a] for a in agents]), c.reward_scale, done)
        if done:
            info = dict(next(iter(infos.values()))["episode"], reward=buf.team_reward)
    return buf, info


class Trainer:
    def __init__(self, config: TrainConfig, out: Path, workers: int = 1, pool=None,
                 batch: int = 1):
        """`workers`: processes collecting an update's episodes, or `pool` an executor to use
        instead (a Ray cluster's; not shut down here); `batch` > 1: the episodes run as arrays,
        `batch` at a time, in this process (`simulator.batch`; where the controller's
        configuration allows, else as `workers` says). Results depend on none of them."""
        torch = _torch()
        self.torch = torch
        self.config = config
        self.out = Path(out)
        self.out.mkdir(parents=True, exist_ok=True)
        torch.manual_seed(config.seed)
        self.actor, self.critic = build_nets(config.hidden)
        self.opt = torch.optim.Adam(list(self.actor.parameters()) + list(self.critic.parameters()),
                                    lr=config.lr, eps=1e-5)
        self.state = RunState()
        self.ckpt = self.out / "checkpoint.pt"
        self.extended_from: int | None = None   # the episodes the run was started with, if longer
        self.timing: dict = {}      # the last update's wall time [s]: rollouts, learning, steps
        self.workers = workers
        self.batch = batch if batch > 1 and pool is None and _batched(config) else 1
        self._pool = None
        self._given_pool = pool
        if self.ckpt.exists():
            self.load(self.ckpt)

    # -- checkpoints ------------------------------------------------------------------------
    def save(self) -> None:
        tmp = self.ckpt.with_suffix(".tmp")
        self.torch.save({"format": CKPT_FORMAT, "config": asdict(self.config),
                         "actor": self.actor.state_dict(), "critic": self.critic.state_dict(),
                         "opt": self.opt.state_dict(), "state": asdict(self.state)}, tmp)
        tmp.replace(self.ckpt)          # atomic: a kill never leaves half a checkpoint

    def load(self, path: Path) -> None:
        d = load_checkpoint(path)
        mine = asdict(self.config)
        diff = sorted(k for k in d["config"] if d["config"][k] != mine.get(k))
        done = d["state"]["episodes"]
        if diff == ["episodes"] and self.config.episodes >= done:
            self.extended_from = d["config"]["episodes"]     # a longer run: continue it
        elif diff:
            hint = (f"; it has trained {done} episodes, so --episodes must be >= {done}"
                    if diff == ["episodes"] else "; use another --out for another config")
            raise CheckpointError(f"{path}: written with another config (differs in {diff})"
                                  + hint)
        self.actor.load_state_dict(d["actor"])
        self.critic.load_state_dict(d["critic"])
        self.opt.load_state_dict(d["opt"])
        self.state = RunState(**d["state"])

    # -- rollouts ---------------------------------------------------------------------------
    def pool(self):
        """The worker pool (None with one worker), started on first use."""
        if self._given_pool is not None:
            return self._given_pool
        if self.workers <= 1:
            return None
        if self._pool is None:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor
            self._pool = ProcessPoolExecutor(self.workers, mp.get_context("spawn"))
        return self._pool

    def _rollouts(self, jobs: list) -> list:
        """Each job's episode, in this process or spread over the worker pool (the same
        result either way: a job carries its own seeds and the nets' weights)."""
        if self.batch > 1:
            from .batch.rollouts import rollouts
            return [r for k in range(0, len(jobs), self.batch)
                    for r in rollouts(jobs[k:k + self.batch])]
        pool = self.pool()
        if pool is None:
            return [rollout(j) for j in jobs]
        return list(pool.map(rollout, jobs))

    def close(self) -> None:
        """Stop the rollout workers, if any."""
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None

    def _advantages(self, buf):
        c = self.config
        T = len(buf["rew"])
        adv = [None] * T
        last = np.zeros_like(buf["val"][-1])
        std = math.sqrt(self.state.ret_var)
        for t in reversed(range(T)):
            v = buf["val"][t] * std + self.state.ret_mean
            nv = 0.0 if t == T - 1 else buf["val"][t + 1] * std + self.state.ret_mean
            delta = buf["rew"][t] + c.gamma * nv - v
            last = delta + c.gamma * c.gae_lambda * (0.0 if t == T - 1 else last)
            adv[t] = last
        ret = [adv[t] + buf["val"][t] * std + self.state.ret_mean for t in range(T)]
        return adv, ret

    def _update_norm(self, returns: np.ndarray) -> None:
        s = self.state
        b_mean, b_var, n = float(returns.mean()), float(returns.var()), len(returns)
        delta = b_mean - s.ret_mean
        tot = s.ret_count + n
        s.ret_mean += delta * n / tot
        s.ret_var = (s.ret_var * s.ret_count + b_var * n + delta ** 2 * s.ret_count * n / tot) / tot
        s.ret_count = tot

    def jobs(self) -> list:
        """The rollout jobs of the next update (`rollout`'s argument each)."""
        c = self.config
        actor, critic = _layers(self.actor), _layers(self.critic)
        return [(c, actor, critic, c.seed * 1_000_003 + self.state.episodes + k,
                 [c.seed, self.state.update, k, 0xA11]) for k in range(c.episodes_per_update)]

    def update(self, results: list | None = None, rollout_s: float | None = None) -> dict:
        """One update from the rollouts of `jobs()`: collected here, or `results` collected by
        the caller (`train_lockstep`, in `rollout_s` seconds)."""
        torch = self.torch
        c = self.config
        rng = np.random.default_rng([c.seed, self.state.update, 0xA11])
        batch, infos = {k: [] for k in ("obs", "cobs", "act", "logp", "adv", "ret")}, []
        t0 = time.perf_counter()
        if results is None:
            results = self._rollouts(self.jobs())
        else:
            t0 -= rollout_s or 0.0
        for buf, info in results:
            adv, ret = self._advantages(buf)
            for key in ("obs", "cobs", "act", "logp"):
                batch[key] += buf[key]
            batch["adv"] += adv
            batch["ret"] += ret
            infos.append(info)
        t1 = time.perf_counter()
        steps = len(batch["adv"])            # decision steps (one array of CAVs each)
        data = {k: np.concatenate(v) for k, v in batch.items()}
        self._update_norm(data["ret"])
        std = math.sqrt(self.state.ret_var)
        target = (data["ret"] - self.state.ret_mean) / max(std, 1e-8)
        adv = (data["adv"] - data["adv"].mean()) / (data["adv"].std() + 1e-8)
        tens = {"obs": torch.from_numpy(data["obs"]), "cobs": torch.from_numpy(data["cobs"]),
                "act": torch.from_numpy(data["act"]).long(),
                "logp": torch.from_numpy(data["logp"]).float(),
                "adv": torch.from_numpy(adv).float(), "ret": torch.from_numpy(target).float()}
        n = len(adv)
        losses = []
        for _ in range(c.epochs):
            perm = rng.permutation(n)
            for mb in np.array_split(perm, c.minibatches):
                idx = torch.from_numpy(mb)
                logits = self.actor(tens["obs"][idx])
                dist = torch.distributions.Categorical(logits=logits)
                logp = dist.log_prob(tens["act"][idx])
                ratio = torch.exp(logp - tens["logp"][idx])
                a = tens["adv"][idx]
                pg = -torch.min(ratio * a, torch.clamp(ratio, 1 - c.clip, 1 + c.clip) * a).mean()
                v = self.critic(tens["cobs"][idx]).squeeze(-1)
                vl = ((v - tens["ret"][idx]) ** 2).mean()
                ent = dist.entropy().mean()
                loss = pg + c.value_coef * vl - c.entropy * ent
                self.opt.zero_grad()
                loss.backward()
                torch.nn.utils.clip_grad_norm_(list(self.actor.parameters())
                                               + list(self.critic.parameters()), c.max_grad_norm)
                self.opt.step()
                losses.append((pg.item(), vl.item(), ent.item()))
        self.state.update += 1
        self.state.episodes += c.episodes_per_update
        self.timing = {"rollout_s": t1 - t0, "learn_s": time.perf_counter() - t1,
                       "decision_steps": steps, "agent_steps": n}
        pg, vl, ent = np.mean(losses, axis=0)
        row = {"update": self.state.update, "episodes": self.state.episodes,
               "reward": float(np.mean([i["reward"] for i in infos])),
               "speed": float(np.mean([i["mean_speed_mps"] for i in infos])),
               "merge": float(np.mean([i["merge_percent"] for i in infos])),
               "collisions": int(sum(i["collisions"] for i in infos)),
               "min_headway": float(min(i["min_headway_s"] for i in infos)),
               "policy_loss": float(pg), "value_loss": float(vl), "entropy": float(ent)}
        return row


def _batched(config: TrainConfig) -> bool:
    """Whether the batched simulator runs this training configuration's episodes."""
    from .batch.rollouts import supported
    return supported(config)


def load_checkpoint(path: Path) -> dict:
    """Read a training checkpoint; raises CheckpointError naming the file and the problem."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} not found")
    torch = _torch()
    try:
        d = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as e:   # noqa: BLE001 - torch raises many types for a bad file
        raise CheckpointError(f"{path}: corrupt or truncated checkpoint ({e.__class__.__name__})") from None
    if not isinstance(d, dict) or d.get("format") != CKPT_FORMAT:
        raise CheckpointError(f"{path}: not a {CKPT_FORMAT} checkpoint")
    for k in ("config", "actor", "critic", "opt", "state"):
        if k not in d:
            raise CheckpointError(f"{path}: incompatible checkpoint, missing {k!r}")
    return d


def evaluate_actor(actor_path: Path, shield: str, episodes: int, seed: int, greedy: bool = True,
                   faults: str = "", sensing_range: float = PERCEPTION_M,
                   profile: str = "provable", pool=None, reward: str | None = None,
                   batch: int = 1):
    """Per-episode metrics of an exported actor on `episodes` dense episodes from `seed`, under
    the V2V fault spec `faults` with onboard sensing of `sensing_range` m and the shields of
    `profile` (`pool`: an executor to spread the episodes over; `reward`: a reward name, whose
    team reward the metrics then carry; `batch` > 1: the batched simulator, where it runs the
    configuration; the same metrics)."""
    from .runner import EpisodeConfig

    config = EpisodeConfig(shield=shield, faults=faults, sensing_range=sensing_range,
                           profile=profile)            # (parsed there, once)
    weights = None if reward is None else REWARDS[reward]
    if batch > 1:
        from v2x_mass.policy import load_actor
        from .batch import episodes as batched
        if batched.unsupported(config) is None:
            return batched.run(list(range(seed, seed + episodes)), config,
                               load_actor(Path(actor_path), greedy=greedy), batch, reward=weights)
    jobs = [(str(actor_path), greedy, config, seed + k, weights) for k in range(episodes)]
    if pool is None:
        return [_eval_episode(j) for j in jobs]
    return list(pool.map(_eval_episode, jobs))


def _eval_episode(job):
    """One evaluation episode of an exported actor: (actor path, greedy, config, seed, reward
    weights or None)."""
    from v2x_mass.policy import load_actor
    from .runner import run_episode

    path, greedy, config, seed, weights = job
    return run_episode(seed, config, load_actor(Path(path), greedy=greedy), reward=weights)


def train(config: TrainConfig, out: Path, progress=None, on_start=None, workers: int = 1,
          pool=None, batch: int = 1) -> Path:
    """Train (or resume, or extend to more episodes) a run; returns the path of the exported
    best actor. `on_start(trainer)` is called once the checkpoint, if any, is loaded; `workers`
    processes (or the executor `pool`) collect each update's episodes (the result does not
    depend on either)."""
    run = _Run(Trainer(config, out, workers, pool, batch), on_start)
    try:
        while not run.finished:
            run.after_update(run.tr.update())
            if run.eval_due:
                run.record_eval(run.evaluate())
            run.save(progress)
    finally:
        run.tr.close()
    plot_run(run.out)
    return run.out / "actor-best.npz"


def train_lockstep(runs: list[tuple[TrainConfig, Path]], progress=None, batch: int = 32,
                   on_start=None, workers: int = 1, stop=None) -> list[Path]:
    """Several runs (each resumable, as `train`) stepped together: each round collects every
    unfinished run's update episodes in one batched simulator (`simulator.batch`; the runs
    must differ only in controller (shield hss or mass, reward) and seed, on a configuration the
    batched simulator runs), then updates each run, then evaluates the runs that are due in one
    batch too. Each run's weights, files and metrics equal those of `train` on its own (the
    batched rollouts equal the scalar ones). `workers` > 1: the runs are dealt over that many
    processes, each stepping its share in lockstep (one core each; the same results).
    `progress(index, episodes, row)` after each update of run `index`, `on_start(index,
    episodes)` once its checkpoint, if any, is loaded; `stop()` true after a round (every run
    checkpointed) ends it there. Returns each run's best actor path."""
    if any(not _batched(c) for c, _ in runs):
        raise ValueError("lockstep training needs configurations the batched simulator runs")
    if workers > 1 and len(runs) > 1:
        _lockstep_processes(runs, progress, batch, on_start, min(workers, len(runs)))
        return [out / "actor-best.npz" for _, out in runs]
    from .batch.episodes import run as run_batched
    from .batch.rollouts import rollouts
    from v2x_mass.policy import load_actor

    rs = [_Run(Trainer(c, out, batch=batch),
               None if on_start is None else (lambda tr, k=k: on_start(k, tr.state.episodes)))
          for k, (c, out) in enumerate(runs)]
    try:
        while not all(r.finished for r in rs):
            live = [r for r in rs if not r.finished]
            jobs = [(r, j) for r in live for j in r.tr.jobs()]
            t0 = time.perf_counter()
            results = [x for k in range(0, len(jobs), batch)
                       for x in rollouts([j for _, j in jobs[k:k + batch]])]
            share = (time.perf_counter() - t0) / len(live)
            for r in live:
                mine = [x for (owner, _), x in zip(jobs, results) if owner is r]
                r.after_update(r.tr.update(mine, share))
            due = [r for r in live if r.eval_due]
            if due:
                seeds, policies, rewards, shields, spans = [], [], [], [], []
                for r in due:
                    c = r.config
                    export_actor(r.tr.actor, r.out / "actor-last.npz")
                    actor = load_actor(r.out / "actor-last.npz", greedy=True)
                    start = len(seeds)
                    seeds += [r.eval_seed + k for k in range(c.eval_episodes)]
                    policies += [actor] * c.eval_episodes
                    rewards += [REWARDS[c.reward]] * c.eval_episodes
                    shields += [c.shield] * c.eval_episodes
                    spans.append((r, start, len(seeds)))
                from .batch.rollouts import episode_config
                ms = run_batched(seeds, episode_config(due[0].config), policies, batch,
                                 reward=rewards, shields=shields)
                for r, a, b in spans:
                    r.record_eval(ms[a:b])
            for k, r in enumerate(rs):
                if r in live:
                    r.save(None if progress is None else
                           (lambda done, row, k=k: progress(k, done, row)))
            if stop is not None and stop():
                break
    finally:
        for r in rs:
            r.tr.close()
    for r in rs:
        plot_run(r.out)
    return [r.out / "actor-best.npz" for r in rs]


def _lockstep_processes(runs, progress, batch: int, on_start, workers: int) -> None:
    """`train_lockstep` over `workers` spawned processes, run k in process k % workers; their
    starts and updates come back as events for `on_start` and `progress`. On the way out (done,
    a failure, Ctrl-C, SIGTERM) every process is asked to stop and stops once its round's runs
    have checkpointed; a process's error is raised here."""
    import multiprocessing as mp
    import os
    import queue

    ctx = mp.get_context("spawn")
    events = ctx.Queue()
    shares = [[(k, c, out) for k, (c, out) in enumerate(runs) if k % workers == w]
              for w in range(workers)]
    procs = [ctx.Process(target=_lockstep_share, args=(w, share, batch, events, os.getpid()),
                         name=f"lockstep process {w}") for w, share in enumerate(shares)]
    for p in procs:
        p.start()
    finished: set = set()
    try:
        while len(finished) < len(procs):
            try:
                kind, k, a, b = events.get(timeout=1.0)
            except queue.Empty:         # every event of an ended process has arrived
                gone = [p for w, p in enumerate(procs) if w not in finished and not p.is_alive()]
                if gone:
                    raise LockstepError(f"lockstep training: {gone[0].name} ended with exit "
                                        f"code {gone[0].exitcode} before its runs finished; "
                                        "the same command resumes them") from None
                continue
            if kind == "start" and on_start is not None:
                on_start(k, a)
            elif kind == "progress" and progress is not None:
                progress(k, a, b)
            elif kind == "done":
                finished.add(k)
            elif kind == "stopped":
                raise LockstepError(f"lockstep training: {procs[k].name} was stopped (SIGTERM) "
                                    "before its runs finished; the same command resumes them")
            elif kind == "error":
                raise a
    finally:
        for p in procs:
            if p.is_alive():
                p.terminate()           # SIGTERM: it stops after its round's checkpoints
        for p in procs:
            p.join(timeout=600)
            if p.is_alive():
                p.kill()
                p.join()


def _lockstep_share(w: int, share, batch: int, events, parent: int) -> None:
    """Process `w` of `_lockstep_processes`: its share of the runs, (index, config, out) each,
    in lockstep. Ctrl-C is the parent's to handle; SIGTERM, or its parent gone, stops it once
    every run of the round has checkpointed (a kill mid-write would leave half a CSV row)."""
    import os
    import pickle
    import signal

    asked = []
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda *_: asked.append(True))
    try:
        train_lockstep([(c, out) for _, c, out in share],
                       lambda j, done, row: events.put(("progress", share[j][0], done, row)),
                       batch,
                       lambda j, episodes: events.put(("start", share[j][0], episodes, None)),
                       stop=lambda: bool(asked) or os.getppid() != parent)
        events.put(("stopped" if asked else "done", w, None, None))
    except BaseException as e:
        try:
            pickle.dumps(e)
        except Exception:
            e = RuntimeError(f"{type(e).__name__}: {e}")
        events.put(("error", None, e, None))


class _Run:
    """One training run's files and bookkeeping around its Trainer: the metrics and
    evaluation rows, the best actors, the checkpoint after every update."""

    def __init__(self, tr: Trainer, on_start=None):
        self.tr, self.config, self.out = tr, tr.config, tr.out
        if on_start is not None:
            on_start(tr)
        (self.out / "config.json").write_text(json.dumps(asdict(self.config), indent=2))
        self.metrics = self.out / "metrics.csv"
        self.evals = self.out / "eval.csv"
        # a kill between writing a row and saving the checkpoint redoes that update on resume:
        # keep only the rows the checkpoint accounts for
        _rewrite(self.metrics, tr.state.history)
        if self.evals.exists():
            with self.evals.open(newline="") as f:
                kept = [r for r in csv.DictReader(f) if int(r["episodes"]) <= tr.state.episodes]
            _rewrite(self.evals, kept)
        self.t0 = time.perf_counter()
        self.row: dict | None = None

    @property
    def finished(self) -> bool:
        return self.tr.state.episodes >= self.config.episodes

    @property
    def eval_seed(self) -> int:
        return 10_000_000 + self.config.seed * 1000

    @property
    def eval_due(self) -> bool:
        c, done = self.config, self.tr.state.episodes
        return done % c.eval_every < c.episodes_per_update or done >= c.episodes

    def after_update(self, row: dict) -> None:
        row["wall_s"] = time.perf_counter() - self.t0
        self.tr.state.history.append(row)
        _append(self.metrics, row)
        self.row = row

    def evaluate(self) -> list:
        c, tr = self.config, self.tr
        export_actor(tr.actor, self.out / "actor-last.npz")
        return evaluate_actor(self.out / "actor-last.npz", c.shield, c.eval_episodes,
                              seed=self.eval_seed, greedy=True, faults=c.faults,
                              sensing_range=c.sensing_range, profile=c.profile, pool=tr.pool(),
                              reward=c.reward, batch=tr.batch)

    def record_eval(self, ms: list) -> None:
        """An evaluation's episodes (of actor-last.npz): its row, and the best actors."""
        tr = self.tr
        ev = {"episodes": tr.state.episodes,
              "reward": float(np.mean([m.team_reward for m in ms])),
              "speed": float(np.mean([m.mean_speed_mps for m in ms])),
              "merge": float(np.mean([m.merge_percent for m in ms])),
              "collisions": sum(m.collisions for m in ms),
              "min_headway": min(m.min_headway_s for m in ms)}
        score = controllers.evaluation_score(ev["speed"], ev["merge"], ev["collisions"])
        _append(self.evals, ev)
        if score > tr.state.best_eval_reward:
            tr.state.best_eval_reward = score
            export_actor(tr.actor, self.out / "actor-best.npz")
        if ev["reward"] > tr.state.best_eval_team_reward:     # the reference's choice
            tr.state.best_eval_team_reward = ev["reward"]
            export_actor(tr.actor, self.out / "actor-best-reward.npz")

    def save(self, progress) -> None:
        self.tr.save()
        if progress is not None:
            progress(self.tr.state.episodes, self.row)


def _rewrite(path: Path, rows: list[dict]) -> None:
    """Replace a CSV file atomically with `rows` (removed when there are none)."""
    if not rows:
        path.unlink(missing_ok=True)
        return
    tmp = path.with_suffix(".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    tmp.replace(path)


def _append(path: Path, row: dict) -> None:
    """Append a row; a file whose header lacks some of the row's columns (a run begun by an
    older version) is rewritten with them first."""
    new = not path.exists()
    if not new:
        with path.open(newline="") as f:
            rows = list(csv.DictReader(f))
        if rows and set(row) - set(rows[0]):
            _rewrite(path, [{k: r.get(k, "") for k in row} for r in rows])
    with path.open("a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if new:
            w.writeheader()
        w.writerow(row)


def plot_run(out: Path) -> None:
    """learning.png (speed, merge %, entropy) and headway.png from the run's CSVs."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader((out / "metrics.csv").open()))
    if not rows:
        return
    ep = [float(r["episodes"]) for r in rows]
    fig, ax = plt.subplots(1, 3, figsize=(12, 3.2))
    for a, key, label in zip(ax, ("speed", "merge", "entropy"),
                             ("mean speed [m/s]", "merging [%]", "policy entropy")):
        a.plot(ep, [float(r[key]) for r in rows], marker="o" if len(ep) < 20 else None, ms=3)
        a.set_xlabel("training episodes")
        a.set_ylabel(label)
    fig.suptitle("each point: the rollout episodes of one update", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "learning.png", dpi=100)
    plt.close(fig)
    fig, a = plt.subplots(figsize=(4.5, 3.2))
    a.plot(ep, [float(r["min_headway"]) for r in rows], marker="o" if len(ep) < 20 else None,
           ms=3)
    a.axhline(0.5, color="r", ls="--", label="tau = 0.5 s")
    a.set_xlabel("training episodes")
    a.set_ylabel("min time headway [s]")
    a.legend()
    fig.tight_layout()
    fig.savefig(out / "headway.png", dpi=100)
    plt.close(fig)
