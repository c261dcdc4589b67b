"""`v2x-mass faults`: communication-fault sweeps.

A grid is `AXIS=V1,V2,...;AXIS=...`. Axes are fault-spec keys (drop, latency, jitter, ge,
deadline, compute; `state:drop` style scopes work too) plus `sensing` (sensor range in m; 0 =
V2V-only), `traffic` (light | moderate | dense) and `profile` (provable | paper; default: the
sweep's `profile`). Every cell of the cartesian product runs the
same seeds in-process (in parallel workers). Per cell: collisions, min headway per tick, mean
speed and merging (mean and standard error over episodes), the fallback rate (share of shield
calls that fell back to strongest braking) and the cooperation rate (share of parent
constraints that used the parent's announced safe input: 1 for MASS on a perfect channel,
towards 0 as it degrades to HSS). Results are kept per cell, so an interrupted sweep resumes.
"""

from __future__ import annotations

import hashlib
import itertools
import json
from concurrent.futures import as_completed
from pathlib import Path

import msgspec
import numpy as np

from v2x_mass.config import EpisodeConfig, parse_insider
from v2x_mass.simulator.metrics import standard_error
from v2x_mass.observation import PERCEPTION_M
from v2x_mass.errors import UserError

SPECIAL = ("sensing", "traffic", "profile")


class GridError(UserError, ValueError):
    """A grid that does not parse."""


def parse_grid(text: str) -> list[tuple[str, list[str]]]:
    axes = []
    for part in (p.strip() for p in text.split(";")):
        if not part:
            continue
        if "=" not in part:
            raise GridError(f"axis {part!r} is not NAME=V1,V2,...")
        name, values = part.split("=", 1)
        vals = [v.strip() for v in values.split(",") if v.strip()]
        if not vals:
            raise GridError(f"axis {name!r} has no values")
        axes.append((name.strip(), vals))
    if not axes:
        raise GridError("empty grid")
    return axes


def cells_of(axes, profile: str = "provable", insider: str = "") -> list[dict]:
    """The grid's cells, each with its run configuration parsed once here (`config`; the
    shield is the sweep's, set per run); `insider`: the attacks of every cell, as spec text.
    The text fields (`axes`, `faults`, ...) name the cell in its key and its row."""
    names = [a for a, _ in axes]
    attacks = parse_insider(insider)
    cells = []
    for combo in itertools.product(*(v for _, v in axes)):
        cell = dict(zip(names, combo))
        spec = ",".join(f"{k}={v}" for k, v in cell.items() if k not in SPECIAL)
        prof = cell.get("profile", profile)
        try:
            sensing = float(cell.get("sensing", PERCEPTION_M))
            if not 0.0 <= sensing <= 1e6:
                raise GridError(f"sensing {cell['sensing']!r} outside [0, 1e6] m")
            config = EpisodeConfig(traffic=cell.get("traffic", "dense"), faults=spec,
                                   sensing_range=sensing, profile=prof, insider=attacks)
        except ValueError as e:      # FaultSpecError, ProfileError, a sensing that is no number
            raise GridError(str(e)) from None
        cells.append({"axes": cell, "faults": spec, "sensing": sensing,
                      "traffic": config.traffic, "profile": prof, "insider": insider,
                      "config": config})
    return cells


def cell_key(cell: dict, shield: str, policy: str, episodes: int, seed: int) -> str:
    key = [cell["axes"], shield, policy, episodes, seed]
    if cell.get("profile", "provable") != "provable" and "profile" not in cell["axes"]:
        key.append(cell["profile"])          # the default keeps its old key
    if cell.get("insider"):
        key.append(["insider", cell["insider"]])
    raw = json.dumps(key, sort_keys=True)
    return hashlib.sha256(raw.encode()).hexdigest()[:16]


def run_cell(job) -> dict:
    """One cell in-process: metrics with standard errors, fallback and cooperation rates."""
    cell, shield, policy_name, episodes, seed = job
    from v2x_mass.simulator.runner import run_episode
    from v2x_mass.policy import make_policy

    config = msgspec.structs.replace(cell["config"], shield=shield)
    counts = {"calls": 0, "fallback": 0, "parents": 0, "coop": 0}

    def hook(ep):
        for core in ep.cores.values():
            d = core.diagnostics
            counts["calls"] += 1
            counts["fallback"] += d.fallback is not None
            for pid in (core.plan.parents if core.plan else ()):
                counts["parents"] += 1
                counts["coop"] += bool(d.cooperative.get(pid))
    policy = make_policy(policy_name)
    ms = [run_episode(seed + k, config, policy, hook) for k in range(episodes)]

    def mean_se(xs):
        return float(np.mean(xs)), standard_error(xs)
    speed, speed_se = mean_se([m.mean_speed_mps for m in ms])
    merge, merge_se = mean_se([m.merge_percent for m in ms])
    return {**cell["axes"], "faults": cell["faults"], "profile": config.profile,
            "insider": config.insider_text,
            "misbehaviour_reports": int(sum(m.misbehaviour_reports for m in ms)),
            "episodes": episodes,
            "collisions": int(sum(m.collisions for m in ms)),
            "min_headway_tick_s": float(min(m.min_headway_tick_s for m in ms)),
            "speed_mps": speed, "speed_se": speed_se, "merge_percent": merge, "merge_se": merge_se,
            "fallback_rate": counts["fallback"] / max(counts["calls"], 1),
            "cooperation_rate": (counts["coop"] / counts["parents"]) if counts["parents"] else None,
            "digests": [m.digest for m in ms]}


def sweep(axes, shield: str, policy: str, episodes: int, seed: int, workers: int, out: Path,
          progress=None, profile: str = "provable", cluster: str | None = None,
          insider: str = "") -> list[dict]:
    """Every cell of the grid (kept per cell: an interrupted sweep resumes), in `workers` local
    processes or as tasks on the Ray cluster at `cluster` (`tools.cluster`; same rows)."""
    from v2x_mass.tools.cluster import executor

    out.mkdir(parents=True, exist_ok=True)
    cdir = out / "cells"
    cdir.mkdir(exist_ok=True)
    cells = cells_of(axes, profile, insider)
    results: dict[int, dict] = {}
    todo = []
    for i, cell in enumerate(cells):
        f = cdir / f"{cell_key(cell, shield, policy, episodes, seed)}.json"
        if f.is_file():
            try:
                results[i] = json.loads(f.read_text())
                continue
            except json.JSONDecodeError:
                pass          # a cell file cut short by a kill: run the cell again
        todo.append((i, cell, f))
    if progress:
        progress(len(results), len(cells))
    with executor(cluster, workers) as pool:
        futs = {pool.submit(run_cell, (cell, shield, policy, episodes, seed)): (i, f)
                for i, cell, f in todo}
        for fut in as_completed(futs):
            i, f = futs[fut]
            res = fut.result()
            tmp = f.with_suffix(".tmp")
            tmp.write_text(json.dumps(res))
            tmp.replace(f)
            results[i] = res
            if progress:
                progress(len(results), len(cells))
    rows = [results[i] for i in range(len(cells))]
    write_outputs(axes, rows, out, shield, policy, episodes, seed, profile, insider)
    return rows


def write_outputs(axes, rows, out: Path, shield, policy, episodes, seed,
                  profile: str = "provable", insider: str = "") -> None:
    import csv

    cols = [a for a, _ in axes] + ["collisions", "min_headway_tick_s", "speed_mps", "speed_se",
                                   "merge_percent", "merge_se", "fallback_rate",
                                   "cooperation_rate"]
    with (out / "results.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    (out / "results.json").write_text(json.dumps(
        {"shield": shield, "policy": policy, "episodes": episodes, "seed": seed,
         "profile": profile, "insider": insider,
         "axes": dict(axes), "cells": rows}, indent=1))
    title = (f"shield {shield} ({profile} profile), policy {policy}, {episodes} "
             f"episode{'s' if episodes != 1 else ''} per cell (seeds {seed}..{seed + episodes - 1})"
             + (f", insider {insider}" if insider else ""))
    plot(axes, rows, out, title, episodes)

    def pm(value: float, se: float, digits: int) -> str:     # no SE from one episode
        return f"{value:.{digits}f} ± {se:.{digits}f}" if episodes > 1 else \
            f"{value:.{digits}f} (n/a)"
    lines = [f"# Fault sweep: {title}", "",
             "Speed and merging: mean ± standard error over the cell's episodes (n/a: one "
             "episode); min headway: the least over every tick of every episode.", "",
             "| " + " | ".join(cols[:-8] + ["collisions", "min headway s", "speed m/s",
                                            "merging %", "fallback", "cooperation"]) + " |",
             "|" + "---|" * (len(cols) - 2)]
    for r in rows:
        coop = "-" if r["cooperation_rate"] is None else f"{r['cooperation_rate']:.2f}"
        lines.append("| " + " | ".join(str(r[a]) for a, _ in axes) +
                     f" | {r['collisions']} | {r['min_headway_tick_s']:.3f} | "
                     f"{pm(r['speed_mps'], r['speed_se'], 2)} | "
                     f"{pm(r['merge_percent'], r['merge_se'], 1)} | "
                     f"{r['fallback_rate']:.4f} | {coop} |")
    unsafe = [r for r in rows if r["collisions"] or r["min_headway_tick_s"] < 0.5]
    what = ("Cells where the promise broke" if not profile.startswith("paper") else
            "Cells with a collision or a headway below 0.5 s (the paper profile does not carry "
            "the promise)")
    lines += ["", f"{what} (collision or headway < 0.5 s): {len(unsafe)}"
              + ("" if not unsafe else ": " + "; ".join(
                  ", ".join(f"{a}={r[a]}" for a, _ in axes) for r in unsafe))]
    (out / "summary.md").write_text("\n".join(lines) + "\n")


# the smallest colour range per heatmap metric, so that noise is not stretched over the full
# colour scale (a 0.04 m/s spread stays one colour), and the metric's natural bounds
HEATMAP_SCALES = {"speed_mps": (2.0, 0.0, None), "merge_percent": (10.0, 0.0, 100.0),
                  "min_headway_tick_s": (0.5, None, None), "cooperation_rate": (1.0, 0.0, 1.0)}


def colour_limits(values, min_span: float, lo: float | None, hi: float | None):
    """(vmin, vmax) spanning the finite `values`, widened around their middle to `min_span`
    and kept within the bounds [lo, hi] (None: unbounded)."""
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], dtype=float)
    if v.size == 0:
        return (lo if lo is not None else 0.0), (hi if hi is not None else 1.0)
    a, b = float(v.min()), float(v.max())
    if b - a < min_span:
        mid = (a + b) / 2
        a, b = mid - min_span / 2, mid + min_span / 2
        if lo is not None and a < lo:
            a, b = lo, lo + min_span
        if hi is not None and b > hi:
            a, b = hi - min_span, hi
    return a, b


def plot(axes, rows, out: Path, title: str = "", episodes: int = 2) -> None:
    """heatmap.png (the first two axes; cells: mean, ± SE below where there are two episodes
    or more) and curves.png (along the first axis, bars ± 1 SE), both titled by `title`."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    metrics = [("speed_mps", "mean speed [m/s]"), ("merge_percent", "merging [%]"),
               ("min_headway_tick_s", "min headway over ticks [s]"),
               ("cooperation_rate", "cooperation (share of parents)")]
    se_of = {"speed_mps": "speed_se", "merge_percent": "merge_se"}
    if len(axes) >= 2:
        (xa, xv), (ya, yv) = axes[0], axes[1]
        fig, axs = plt.subplots(1, len(metrics), figsize=(4.2 * len(metrics), 3.4))
        for ax, (key, label) in zip(axs, metrics):
            grid = np.full((len(yv), len(xv)), np.nan)
            ses = np.full((len(yv), len(xv)), np.nan)
            for r in rows:
                if all(r[a] == v[0] for a, v in axes[2:]):
                    val = r[key]
                    grid[yv.index(r[ya]), xv.index(r[xa])] = np.nan if val is None else val
                    if key in se_of and episodes > 1:
                        ses[yv.index(r[ya]), xv.index(r[xa])] = r[se_of[key]]
            vmin, vmax = colour_limits(grid.ravel(), *HEATMAP_SCALES[key])
            im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis", vmin=vmin,
                           vmax=vmax)
            ax.set_xticks(range(len(xv)), xv)
            ax.set_yticks(range(len(yv)), yv)
            ax.set_xlabel(xa)
            ax.set_ylabel(ya)
            ax.set_title(label)
            for (yi, xi), val in np.ndenumerate(grid):
                if not np.isnan(val):
                    dark = (val - vmin) < 0.6 * (vmax - vmin)      # viridis: dark at the bottom
                    se = ses[yi, xi]
                    ax.text(xi, yi, f"{val:.2f}" + ("" if np.isnan(se) else f"\n± {se:.2f}"),
                            ha="center", va="center", color="w" if dark else "k", fontsize=7)
            fig.colorbar(im, ax=ax)
        fig.suptitle(title + ("" if episodes > 1 else " — one episode: no standard error"),
                     fontsize=9)
        fig.tight_layout()
        fig.savefig(out / "heatmap.png", dpi=100)
        plt.close(fig)
    xa, xv = axes[0]
    fig, axs = plt.subplots(1, 2, figsize=(9, 3.4))
    groups: dict = {}
    for r in rows:
        groups.setdefault(tuple(r[a] for a, _ in axes[1:]), []).append(r)
    for key, rs in groups.items():
        lab = ", ".join(f"{a}={v}" for (a, _), v in zip(axes[1:], key)) or "all"
        xs = [xv.index(r[xa]) for r in rs]
        for ax, key in zip(axs, ("speed_mps", "merge_percent")):
            ax.errorbar(xs, [r[key] for r in rs],
                        [r[se_of[key]] for r in rs] if episodes > 1 else None,
                        marker="o", capsize=3, label=lab)
    bars = "bars: ± 1 standard error" if episodes > 1 else "one episode: no error bars"
    for ax, lab in zip(axs, ("mean speed [m/s]", "merging [%]")):
        ax.set_xticks(range(len(xv)), xv)
        ax.set_xlabel(xa)
        ax.set_ylabel(lab)
    axs[1].legend(fontsize=7)
    fig.suptitle(f"{title}; {bars}", fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=100)
    plt.close(fig)
