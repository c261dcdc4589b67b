"""The paper profile on the authors' own scenes: where the rule-policy speed gap comes from.

`reference_runs.py compare` (run in the authors' env) prints each episode's initial scene. This
script (run in v2x-mass's environment) starts our paper-profile episodes from exactly those
scenes (the same vehicles, lanes, positions and speeds: `World(spawns=...)`) with the same
policy, and pairs every episode with theirs:

    python tools/reference_env/on_their_scenes.py MASS.jsonl HSS.jsonl [--policy rule] [--json]

MASS.jsonl / HSS.jsonl: `reference_runs.py compare POLICY cbf-cav ...` and `... cbf-avs_cint
...` over the same seeds. It prints, for each shield, ours − theirs (speed m/s, merging points)
paired by scene, and MASS − HSS in each env on the same scenes, means with standard errors.
Only the rule policy is deterministic given the scene (the random policy's streams differ
between the envs), so the pairing means most with `--policy rule`.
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


def ours(scene: list, seed: int, shield: str, policy_name: str) -> dict:
    """Our paper-profile episode from their scene: mean speed [m/s] and merging [%]."""
    m = run_episode(seed, EpisodeConfig(shield=shield, profile="paper"), make_policy(policy_name),
                    world=World(spawns=spawns_of(scene)))
    return {"speed": m.mean_speed_mps, "merge": m.merge_percent, "collisions": m.collisions}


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
    ap.add_argument("mass")
    ap.add_argument("hss")
    ap.add_argument("--policy", default="rule")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args(argv)
    theirs = {"mass": _read(args.mass), "hss": _read(args.hss)}
    seeds = sorted(set(theirs["mass"]) & set(theirs["hss"]))
    if not seeds:
        print("no seed in both files", file=sys.stderr)
        return 2
    for s in seeds:
        if theirs["mass"][s]["scene"] != theirs["hss"][s]["scene"]:
            print(f"seed {s}: the two files' scenes differ", file=sys.stderr)
            return 2
    mine = {sh: {s: ours(theirs[sh][s]["scene"], s, sh, args.policy) for s in seeds}
            for sh in ("mass", "hss")}
    doc = {"seeds": [seeds[0], seeds[-1]], "episodes": len(seeds), "policy": args.policy}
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
