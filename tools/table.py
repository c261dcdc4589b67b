"""`v2x-mass table`: the paper's Table from trained runs, mean (standard error over seeds)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from v2x_mass.simulator import controllers
from v2x_mass.simulator.metrics import standard_error
from v2x_mass.observation import PERCEPTION_M


def _evaluate(job):
    """(controller, seed, metrics) of one actor; cached beside the actor (keyed by its bytes)."""
    import hashlib
    import json

    from v2x_mass.simulator.mappo import evaluate_actor
    name, seed, path, episodes, faults, sensing_range, profile, greedy = job
    h = hashlib.sha256(Path(path).read_bytes())
    if not greedy:
        h.update(b"|sampled")
    if faults or sensing_range != PERCEPTION_M:      # the default setting keeps its old key
        h.update(f"{faults}|{sensing_range!r}".encode())
    if profile != "provable":
        h.update(f"|{profile}".encode())
    digest = h.hexdigest()[:16]
    cache = Path(path).with_name(f"{Path(path).stem}.eval-{episodes}-{digest}.json")
    if cache.is_file():
        cached = json.loads(cache.read_text())
        if "min_barrier_m" in cached:         # older caches lack the promise's figures
            return name, seed, cached
    ms = evaluate_actor(Path(path), controllers.get(name).shield, episodes, seed=0, greedy=greedy,
                        faults=faults, sensing_range=sensing_range, profile=profile)
    result = {
        "min_headway_s": min(m.min_headway_s for m in ms),
        "mean_speed_mps": float(np.mean([m.mean_speed_mps for m in ms])),
        "merge_percent": float(np.mean([m.merge_percent for m in ms])),
        "collisions": int(sum(m.collisions for m in ms)),
        # the promise, on ground truth at every tick (None: no barrier observed, no shield)
        "min_headway_tick_s": min(m.min_headway_tick_s for m in ms),
        "min_barrier_m": min((m.min_barrier_m for m in ms if m.min_barrier_m is not None),
                             default=None),
    }
    try:
        cache.write_text(json.dumps(result))
    except OSError:
        pass                      # a read-only location (bundled policies): no cache
    return name, seed, result


def find_actors(runs: Path, checkpoint: str = "best") -> list[tuple[str, int, Path]]:
    """(controller, seed, actor) for every finished run folder runs/<controller>-s<seed>;
    `checkpoint` names the actor (`controllers.CHECKPOINTS`)."""
    out = []
    for name in controllers.CONTROLLERS:
        for d in sorted(runs.glob(f"{name}-s*")):
            actor = d / controllers.CHECKPOINTS[checkpoint]
            tail = d.name[len(name) + 2:]
            if actor.is_file() and tail.isdigit():
                out.append((name, int(tail), actor))
    return out


def build_table(actors, episodes: int = 100, workers: int = 2, faults: str = "",
                sensing_range: float = PERCEPTION_M, profile: str = "provable",
                cluster: str | None = None, greedy: bool = True) -> dict:
    """Every actor evaluated on `episodes` dense episodes (seeds 0..) under the V2V fault spec
    `faults` with onboard sensing of `sensing_range` m and the shields of `profile`, with argmax
    actions (`greedy`) or sampled ones."""
    jobs = [(n, s, str(p), episodes, faults, sensing_range, profile, greedy)
            for n, s, p in actors]
    from v2x_mass.tools.cluster import executor
    with executor(cluster, workers) as pool:
        results = list(pool.map(_evaluate, jobs))
    rows = {}
    for name in controllers.CONTROLLERS:
        per_seed = {s: r for n, s, r in results if n == name}
        if not per_seed:
            continue
        row = {"controller": name, "paper_row": controllers.get(name).paper_row,
               "seeds": sorted(per_seed), "per_seed": per_seed,
               "paper": controllers.get(name).paper}
        for k in ("min_headway_s", "mean_speed_mps", "merge_percent"):
            v = np.array([r[k] for r in per_seed.values()])
            row[k] = float(v.mean())
            row[k + "_se"] = standard_error(v)
        row["collisions"] = int(sum(r["collisions"] for r in per_seed.values()))
        for k in ("min_headway_tick_s", "min_barrier_m"):     # minima over seeds and episodes
            row[k] = min((r[k] for r in per_seed.values() if r.get(k) is not None),
                         default=None)
        rows[name] = row
    doc_rows = list(rows.values())
    doc = {"rows": doc_rows}
    pairs = paired(doc)
    return {"episodes_per_seed": episodes, "faults": faults, "sensing_range_m": sensing_range,
            "profile": profile, "actions": "greedy" if greedy else "sampled",
            "rows": doc_rows, "paired": pairs}


def bundle(doc: dict, actors, out: Path) -> list[Path]:
    """For every row of the Table `doc` (of `actors`: (controller, seed, actor path)): the seed
    whose evaluation scores best (`controllers.evaluation_score` over the Table's episodes),
    its actor copied to out/<controller>.npz and out/<controller>.json saying which run, seed,
    checkpoint and evaluation chose it. Each file is written whole (a temporary, then a
    rename). Returns the files written."""
    import json
    import os
    import shutil

    paths = {(n, s): Path(p) for n, s, p in actors}
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for row in doc["rows"]:
        name = row["controller"]
        scores = {s: controllers.evaluation_score(r["mean_speed_mps"], r["merge_percent"],
                                                  r["collisions"])
                  for s, r in row["per_seed"].items()}
        seed = max(scores, key=lambda s: (scores[s], -int(s)))    # ties: the lower seed
        src = paths[(name, int(seed))]
        trained = {}
        config = src.parent / "config.json"
        if config.is_file():
            trained = json.loads(config.read_text())
        about = {"controller": name, "seed": int(seed), "source": str(src),
                 "checkpoint": src.name, "episodes_trained": trained.get("episodes"),
                 "profile": doc["profile"],
                 "evaluation": {"episodes": doc["episodes_per_seed"], "actions": doc["actions"],
                                "faults": doc["faults"], "sensing_range_m": doc["sensing_range_m"],
                                "score": scores[seed], **row["per_seed"][seed]},
                 "scores_by_seed": {str(s): v for s, v in sorted(scores.items())}}
        for dst, write in ((out / f"{name}.npz", lambda t: shutil.copyfile(src, t)),
                           (out / f"{name}.json",
                            lambda t: t.write_text(json.dumps(about, indent=1) + "\n"))):
            tmp = dst.with_name(dst.name + ".tmp")
            write(tmp)
            os.replace(tmp, dst)
            written.append(dst)
    return written


# the paper's claims on speed and merging: each pair (better, worse)
ORDER = (("marl-mass", "marl-mass-wdr"), ("marl-mass", "marl-hss-wcr"),
         ("marl-mass-wdr", "marl-hss"), ("marl-hss-wcr", "marl-hss"), ("marl-mass", "marl-hss"))


def paired(doc: dict) -> list[dict]:
    """For each claim of ORDER whose two rows exist: the difference (better - worse) of mean
    speed and merging, paired by training seed (the same seed's two runs; every run is evaluated
    on the same episodes), its mean and standard error over the shared seeds, and whether the
    claim holds (the mean difference > 0)."""
    rows = {r["controller"]: r for r in doc["rows"]}
    out = []
    for a, b in ORDER:
        if a not in rows or b not in rows:
            continue
        seeds = sorted(set(rows[a]["per_seed"]) & set(rows[b]["per_seed"]))
        if not seeds:
            continue
        d = {"better": a, "worse": b, "seeds": seeds}
        for k in ("mean_speed_mps", "merge_percent"):
            v = np.array([rows[a]["per_seed"][s][k] - rows[b]["per_seed"][s][k] for s in seeds])
            d[k] = float(v.mean())
            d[k + "_se"] = standard_error(v)
            d[k + "_holds"] = bool(v.mean() > 0)
        out.append(d)
    return out


def _se(v: float, n: int) -> str:
    """A standard error as the tables print it: 'n/a' over one seed (there is none)."""
    return f"{v:.2f}" if n > 1 else "n/a"


def markdown_pairs(doc: dict) -> str:
    pairs = paired(doc)
    if not pairs:
        return ("(none: the paired differences need two controllers of the paper's claims "
                "trained on the same seeds)")
    lines = ["| claim | seeds | speed difference m/s | merging difference % | holds |",
             "|---|---|---|---|---|"]
    names = {n: controllers.get(n).paper_row for n in controllers.CONTROLLERS}
    for d in pairs:
        holds = ("both" if d["mean_speed_mps_holds"] and d["merge_percent_holds"] else
                 "speed" if d["mean_speed_mps_holds"] else
                 "merging" if d["merge_percent_holds"] else "no")
        n = len(d["seeds"])
        lines.append(f"| {names[d['better']]} > {names[d['worse']]} | {n} | "
                     f"{d['mean_speed_mps']:+.2f} ({_se(d['mean_speed_mps_se'], n)}) | "
                     f"{d['merge_percent']:+.2f} ({_se(d['merge_percent_se'], n)}) | {holds} |")
    return "\n".join(lines)


def _opt(v) -> str:
    return "—" if v is None else f"{v:.3f}"


def markdown(doc: dict) -> str:
    lines = ["| controller | seeds | min headway s | speed m/s | merging % | collisions | "
             "min headway/tick s, min barrier m | paper: headway / speed / merging |",
             "|---|---|---|---|---|---|---|---|"]
    for r in doc["rows"]:
        p, n = r["paper"], len(r["seeds"])
        lines.append(
            f"| {r['paper_row']} | {n} | {r['min_headway_s']:.2f} "
            f"({_se(r['min_headway_s_se'], n)}) | {r['mean_speed_mps']:.2f} "
            f"({_se(r['mean_speed_mps_se'], n)}) | {r['merge_percent']:.2f} "
            f"({_se(r['merge_percent_se'], n)}) | {r['collisions']} | "
            f"{_opt(r.get('min_headway_tick_s'))}, {_opt(r.get('min_barrier_m'))} | "
            f"{p['min_headway_s']:.2f} / {p['mean_speed_mps']:.2f} / {p['merge_percent']:.2f} |")
    return "\n".join(lines)


def _read_curves(runs: Path, csv_name: str) -> dict:
    """{controller: {column: (seeds, rows) array}} from each run's `csv_name`, cut to the
    shortest run's rows."""
    import csv

    curves = {}
    for name in controllers.CONTROLLERS:
        per_seed = []
        for d in sorted(runs.glob(f"{name}-s*")):
            f = d / csv_name
            if f.is_file() and d.name[len(name) + 2:].isdigit():
                rows = list(csv.DictReader(f.open()))
                if rows:
                    per_seed.append(rows)
        if per_seed:
            n = min(len(r) for r in per_seed)
            curves[name] = {k: np.array([[float(r[i][k]) for i in range(n)] for r in per_seed])
                            for k in ("episodes", "reward", "speed", "merge", "min_headway")}
    return curves


def plot_over_seeds(runs: Path) -> list[Path]:
    """In `runs` (the paper's Fig. 6/7 kinds), mean ± std over seeds per controller:
    learning-over-seeds.png (each update's rollout episodes: reward, mean speed, merging,
    smoothed over 5 updates, or over 1 % of the run where that is more: 50 updates = 200
    episodes at 20,000), headway-over-seeds.png (min headway per update) and, where the runs
    have intermediate evaluations, evaluation-over-seeds.png (every `eval.csv` row: reward,
    speed, merging, min headway of the greedy evaluation episodes, unsmoothed)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figures = (
        ("learning-over-seeds.png", "metrics.csv", True,
         (("reward", "episode reward"), ("speed", "mean speed [m/s]"), ("merge", "merging [%]"))),
        ("headway-over-seeds.png", "metrics.csv", True,
         (("min_headway", "min time headway [s]"),)),
        ("evaluation-over-seeds.png", "eval.csv", False,
         (("reward", "episode reward"), ("speed", "mean speed [m/s]"), ("merge", "merging [%]"),
          ("min_headway", "min time headway [s]"))))
    out, read = [], {}
    for fname, csv_name, smooth, keys in figures:
        if csv_name not in read:                    # metrics.csv feeds two figures: read once
            read[csv_name] = _read_curves(runs, csv_name)
        curves = read[csv_name]
        if not curves:
            continue
        fig, axs = plt.subplots(1, len(keys), figsize=(5 * len(keys), 3.6), squeeze=False)
        windows = set()
        for ax, (key, label) in zip(axs[0], keys):
            for name, c in curves.items():
                x = c["episodes"][0]
                y = c[key]
                k = max(1, min(max(5, y.shape[1] // 100), y.shape[1])) if smooth else 1
                windows.add(k)
                ker = np.ones(k) / k
                mean = np.convolve(y.mean(axis=0), ker, mode="valid")
                std = np.convolve(y.std(axis=0), ker, mode="valid")
                x = x[k // 2: k // 2 + len(mean)]
                ax.plot(x, mean, marker="o" if len(x) < 20 else None, ms=3,
                        label=f"{controllers.get(name).paper_row} ({y.shape[0]} seeds)")
                ax.fill_between(x, mean - std, mean + std, alpha=0.15)
            if key == "min_headway":
                ax.axhline(0.5, color="k", ls="--", lw=0.8)
                ax.set_ylim(-1.0, 1.5)
            ax.set_xlabel("training episodes")
            ax.set_ylabel(label)
        axs[0][-1].legend(fontsize=7)
        what = ("each update's rollout episodes, smoothed over "
                f"{'/'.join(str(w) for w in sorted(windows))} updates" if smooth
                else "each intermediate evaluation's greedy episodes")
        fig.suptitle(f"mean over training seeds of {what}; band: ± 1 standard deviation across "
                     "seeds", fontsize=8)
        fig.tight_layout()
        fig.savefig(runs / fname, dpi=100)
        plt.close(fig)
        out.append(runs / fname)
    return out
