"""Pick the parity fixture `tests/data/reference-paper-calls.jsonl` from `reference_runs.py dump`
outputs: from each dump (a fixed-seed numpy Generator) up to K calls of each kind (the adjacent
row on, the lane change refused, the rest), plus up to K calls whose adjacent row binds within
1e-9 m of its boundary (where the permission's tolerance matters). Left out: calls where
cvxopt stopped outside a binding adjacent row (margin in (-1e-7, 0) m at its own solution): there
the reference's permission is decided by the solver's rounding (8 of the 17,170 MASS calls
recorded; 3 of them changed the permission).

    python tools/reference_env/make_fixture.py K DUMP.jsonl ... > tests/data/reference-paper-calls.jsonl
"""

import json
import sys

import numpy as np

sys.path.insert(0, "tests")     # run from the repository root
from test_paper_profile import reference_scene as scene  # noqa: E402

from v2x_mass import paper_shield as ps  # noqa: E402
from v2x_mass.dynamics import DT_S  # noqa: E402


def margin(r: dict, next_vx: float) -> float:
    """The adjacent row's invariance margin h_lona(x+) - (1 - eta) h_lona(x) at next_vx [m]."""
    s = scene(r)
    pr = ps.problem(s)
    return pr.h["lona"] + pr.moves["lona"] - s.g * next_vx * DT_S + (ps.ETA - 1.0) * pr.h["lona"]


def reference_next_vx(r: dict) -> float:
    base = r["speed"] if r["mode"] == "hss" else max(r["vx"], ps.MIN_VX_MPS)
    return base + r["out_accel"] * DT_S


def knife_edge(r: dict) -> bool:
    return r["constrain_adj"] and abs(margin(r, ps.solve(scene(r)).next_vx)) < 1e-9


def solver_noise(r: dict) -> bool:
    return r["constrain_adj"] and -1e-7 < margin(r, reference_next_vx(r)) < 0.0


def main() -> None:
    k, rng, picked = int(sys.argv[1]), np.random.default_rng(2026), []
    for path in sys.argv[2:]:
        recs = [r for r in map(json.loads, open(path)) if not solver_noise(r)]
        kinds = {"adjacent": [r for r in recs if r["constrain_adj"]],
                 "refused": [r for r in recs if not r["lane_change_ok"] and not r["constrain_adj"]],
                 "other": [r for r in recs if r["lane_change_ok"] and not r["constrain_adj"]]}
        for group in kinds.values():
            idx = rng.permutation(len(group))[:k]
            picked += [group[i] for i in sorted(idx)]
        edges = [r for r in kinds["adjacent"] if knife_edge(r) and r not in picked]
        picked += [edges[i] for i in sorted(rng.permutation(len(edges))[:k])]
    for r in picked:
        print(json.dumps(r))


if __name__ == "__main__":
    main()
