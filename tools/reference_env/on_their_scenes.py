"""The paper profile on the authors' own scenes: where the rule-policy speed gap comes from.

`reference_runs.py compare` (run in the authors' env) prints each episode's initial scene. This
script (run in v2x-mass's environment) starts our paper-profile episodes from exactly those
scenes (the same vehicles, lanes, positions and speeds: `World(spawns=...)`) with the same
policy, and pairs every episode with theirs:

    python tools/reference_env/on_their_scenes.py MASS.jsonl HSS.jsonl [--policy rule]
        [--profile paper[:SWITCHES]] [--json]

MASS.jsonl / HSS.jsonl: `reference_runs.py compare POLICY cbf-cav ...` and `... cbf-avs_cint
...` over the same seeds. It prints, for each shield, ours − theirs (speed m/s, merging points)
paired by scene, and MASS − HSS in each env on the same scenes, means with standard errors.
Only the rule policy is deterministic given the scene (the random policy's streams differ
between the envs), so the pairing means most with `--policy rule`.

    python tools/reference_env/on_their_scenes.py --trace TRACE.jsonl [--profile ...] [--json]

TRACE.jsonl: `reference_runs.py trace POLICY SHIELD SEED`; our episode from the same scene,
stepped alongside: at each decision step, the largest difference over the vehicles in x, y [m],
heading [rad] and speed [m/s], and the first step where any exceeds 1e-6 (which vehicle).
"""

from __future__ import annotations

import argparse
import json
import sys

import v2x_mass  # noqa: F401  (first: numpy rounds as libm, `v2x_mass.simd`)
import numpy as np

from v2x_mass import roadmap
from v2x_mass.policy import make_policy
from v2x_mass.simulator.metrics import standard_error
from v2x_mass.simulator.runner import EpisodeConfig, run_episode
from v2x_mass.simulator.scenario import Spawn
from v2x_mass.simulator.world import World

LANE_OF = {lane.name: lane.id for lane in roadmap.LANES}


def spawns_of(scene: list) -> list[Spawn]:
    """Their initial scene ([lane name, x, y, speed, controlled] per vehicle) as our Spawns."""
    out = []
    for i, (name, x, y, speed, controlled) in enumerate(scene):
        lane = LANE_OF[name]
        out.append(Spawn(i, bool(controlled), lane, float(x), float(y), float(speed),
                         roadmap.local(lane) >= roadmap.FIRST_RAMP_LANE))
    return out


def ours(scene: list, seed: int, shield: str, policy_name: str, profile: str = "paper") -> dict:
    """Our paper-profile episode from their scene: mean speed [m/s] and merging [%]."""
    m = run_episode(seed, EpisodeConfig(shield=shield, profile=profile), make_policy(policy_name),
                    world=World(spawns=spawns_of(scene)))
    return {"speed": m.mean_speed_mps, "merge": m.merge_percent, "collisions": m.collisions}


SHIELD_OF = {"cbf-cav": "mass", "cbf-avs_cint": "hss"}
TICKS_PER_DECISION = 3         # their env's simulation_frequency / policy_frequency (15 / 5)


def trace(path: str, profile: str = "paper") -> dict:
    """Step our episode from their traced scene alongside their states (see the docstring)."""
    with open(path) as f:
        head, *theirs = [json.loads(line) for line in f if line.strip()]
    def state(w: World) -> np.ndarray:
        return np.stack([w.x, w.y, w.heading, w.speed], axis=1)

    def on_tick(ep):
        if ep.world.tick % TICKS_PER_DECISION == 0:
            states.append(state(ep.world))
    world = World(spawns=spawns_of(head["scene"]))
    states = [state(world)]
    run_episode(head["seed"], EpisodeConfig(shield=SHIELD_OF[head["shield"]], profile=profile),
                make_policy(head["policy"]), on_tick=on_tick, world=world)
    rows, first = [], None
    for mine, row in zip(states, theirs):
        d = np.abs(mine - np.asarray(row["vehicles"]))
        rows.append({"step": row["step"], "max_dx": float(d[:, 0].max()),
                     "max_dy": float(d[:, 1].max()), "max_dheading": float(d[:, 2].max()),
                     "max_dspeed": float(d[:, 3].max())})
        if first is None and d.max() > 1e-6:
            v, q = np.unravel_index(int(d.argmax()), d.shape)
            first = {"step": row["step"], "vehicle": int(v),
                     "quantity": ("x", "y", "heading", "speed")[int(q)],
                     "ours": mine[v].tolist(), "theirs": row["vehicles"][v]}
    return {"seed": head["seed"], "shield": head["shield"], "steps": len(rows),
            "first_difference": first, "per_step": rows}


def _read(path: str) -> dict[int, dict]:
    rows = {}
    with open(path) as f:
        for line in f:
            if line.strip():
                r = json.loads(line)
                rows[r["seed"]] = r
    return rows


def _mean_se(v) -> tuple[float, float]:
    v = np.asarray(v, dtype=float)
    return float(v.mean()), standard_error(v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("mass", nargs="?")
    ap.add_argument("hss", nargs="?")
    ap.add_argument("--policy", default="rule")
    ap.add_argument("--trace", metavar="TRACE.jsonl")
    ap.add_argument("--profile", default="paper",
                    help="our profile (default paper; paper:steering=paper-time,stepped-ahead=on "
                         "steps the world as their env)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    if args.trace:
        doc = trace(args.trace, args.profile)
        if args.json:
            print(json.dumps(doc))
        else:
            print(f"seed {doc['seed']} {doc['shield']}: first difference {doc['first_difference']}")
            for r in doc["per_step"]:
                print(f"step {r['step']:3d}  x {r['max_dx']:.2e}  y {r['max_dy']:.2e}  "
                      f"heading {r['max_dheading']:.2e}  speed {r['max_dspeed']:.2e}")
        return 0
    if not (args.mass and args.hss):
        print("give MASS.jsonl and HSS.jsonl, or --trace TRACE.jsonl", file=sys.stderr)
        return 2
    theirs = {"mass": _read(args.mass), "hss": _read(args.hss)}
    seeds = sorted(set(theirs["mass"]) & set(theirs["hss"]))
    if not seeds:
        print("no seed in both files", file=sys.stderr)
        return 2
    for s in seeds:
        if theirs["mass"][s]["scene"] != theirs["hss"][s]["scene"]:
            print(f"seed {s}: the two files' scenes differ", file=sys.stderr)
            return 2
    mine = {sh: {s: ours(theirs[sh][s]["scene"], s, sh, args.policy, args.profile) for s in seeds}
            for sh in ("mass", "hss")}
    doc = {"seeds": [seeds[0], seeds[-1]], "episodes": len(seeds), "policy": args.policy,
           "profile": args.profile}
    for sh in ("mass", "hss"):
        for k in ("speed", "merge"):
            doc[f"{sh}_{k}_theirs"] = _mean_se([theirs[sh][s][k] for s in seeds])
            doc[f"{sh}_{k}_ours"] = _mean_se([mine[sh][s][k] for s in seeds])
            doc[f"{sh}_{k}_ours_minus_theirs"] = _mean_se(
                [mine[sh][s][k] - theirs[sh][s][k] for s in seeds])
        doc[f"{sh}_collisions_ours"] = sum(mine[sh][s]["collisions"] for s in seeds)
        doc[f"{sh}_crashed_theirs"] = sum(bool(theirs[sh][s]["crashed"]) for s in seeds)
    for k in ("speed", "merge"):
        doc[f"mass_minus_hss_{k}_theirs"] = _mean_se(
            [theirs["mass"][s][k] - theirs["hss"][s][k] for s in seeds])
        doc[f"mass_minus_hss_{k}_ours"] = _mean_se(
            [mine["mass"][s][k] - mine["hss"][s][k] for s in seeds])
    doc["per_episode"] = [{"seed": s, **{f"{sh}_{k}_{who}": rows[sh][s][k]
                                         for sh in ("mass", "hss") for k in ("speed", "merge")
                                         for who, rows in (("ours", mine), ("theirs", theirs))}}
                          for s in seeds]
    if args.json:
        print(json.dumps(doc))
    else:
        for key, v in doc.items():
            if isinstance(v, tuple):
                print(f"{key:34s} {v[0]:+8.3f} ± {v[1]:.3f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
