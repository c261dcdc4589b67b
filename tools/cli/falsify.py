"""`v2x-mass falsify`: a search for counterexamples to the promise."""

from __future__ import annotations

import json
import sys
import time

from v2x_mass.tools.cli.common import _positive
from v2x_mass.tools.exits import CliError


def add_parser(sub, name: str) -> None:
    fz = sub.add_parser(name, help="search for counterexamples to the promise (exit 3: found)",
                        description="Differential evolution over adversarial scenarios within the "
                        "promise's assumptions (hard-braking fronts, cut-ins, random lane-change "
                        "policies, V2V loss/latency/bursts (each 0 on half its axis), sensing on or "
                        "V2V-only (then on a perfect channel), one insider attack on half the "
                        "candidates) minimising the robustness over the honest CAVs: the "
                        "smallest braking-barrier margin on ground truth [m], or minus the largest "
                        "announced-vs-applied speed gap [m/s]. Writes OUT/worst-SHIELD.json (the "
                        "scenario), OUT/worst-SHIELD.mcap (replay --verify), evaluations-SHIELD.jsonl "
                        "(resume: rerun the same command). Exit 0: no counterexample; 3: one "
                        "found (robustness < 0); 2: bad input.")
    fz.add_argument("--shield", nargs="+", default=["hss", "mass"],
                    help="shields to falsify (default: hss mass)")
    from v2x_mass.simulator.falsify import DIMENSIONS, MIN_BUDGET
    fz.add_argument("--budget", type=_positive, default=1000,
                    help=f"scenarios per shield (default 1000; at least {MIN_BUDGET}, two "
                         f"generations of {2 * DIMENSIONS}): the search runs whole generations, "
                         "so it evaluates up to a generation more")
    fz.add_argument("--seed", type=int, default=0, help="seed of the search (default 0)")
    fz.add_argument("--ticks", type=_positive, default=300,
                    help="ticks per scenario (default 300, a whole episode; 15 ticks = 1 s)")
    fz.add_argument("--workers", type=_positive, default=1,
                    help="worker processes evaluating scenarios (default 1)")
    fz.add_argument("--out", default="runs/falsify", help="output folder (default runs/falsify)")
    fz.add_argument("--scenario", metavar="FILE",
                    help="re-run one scenario file instead of searching (prints its robustness)")
    fz.add_argument("--json", action="store_true", help="one JSON document on stdout")


def main(args) -> int:
    from pathlib import Path

    from v2x_mass.simulator import falsify
    from v2x_mass.tools.record import record_scenario

    if args.scenario:
        try:
            sc = falsify.Scenario.from_json(Path(args.scenario).read_text())
        except OSError as e:
            raise CliError(f"cannot read {args.scenario}: {e.strerror}") from None
        r = falsify.run_scenario(sc)
        print(json.dumps(r) if args.json else f"robustness {r['robustness']:.4f} "
              f"(min barrier {r['min_barrier_m']} m, collisions {r['collisions']})")
        return 3 if r["robustness"] < 0 else 0
    for sh in args.shield:
        if sh not in ("hss", "mass"):
            raise CliError(f"falsify takes the shields hss and mass, got {sh!r}")
    out, results, found = Path(args.out), {}, False
    for sh in args.shield:
        t0 = time.time()
        show = sys.stderr.isatty() and not args.json

        def batch(n, best, sh=sh):
            if show or n % 184 == 0:
                print(f"falsify {sh}: {n} scenarios, worst robustness {best:.4f}",
                      file=sys.stderr, flush=True)
        search = falsify.Search(sh, args.budget, args.seed, out, args.workers,
                                ticks=args.ticks, on_batch=batch)
        r = search.run()
        r["seconds"] = round(time.time() - t0, 1)
        r["scenarios_per_s"] = round((r["scenarios"] - r["resumed"]) / max(r["seconds"], 1e-9), 2)
        sc = falsify.Scenario(**r["worst"])
        (out / f"worst-{sh}.json").write_text(sc.to_json() + "\n")
        rec = record_scenario(sc, out / f"worst-{sh}.mcap")
        r["worst_min_barrier_m"] = rec["min_barrier_m"]
        r["files"] = [str(out / f"worst-{sh}.json"), str(out / f"worst-{sh}.mcap"),
                      str(search.log)]
        found = found or r["worst_robustness"] < 0
        results[sh] = r
    if args.json:
        print(json.dumps({"shields": results, "counterexample": found}))
    else:
        for sh, r in results.items():
            verdict = "COUNTEREXAMPLE" if r["worst_robustness"] < 0 else "no counterexample"
            print(f"{sh}: {verdict}; {r['scenarios']} scenarios ({r['resumed']} resumed), worst "
                  f"robustness {r['worst_robustness']:.4f}, {r['scenarios_per_s']} scenarios/s; "
                  f"wrote {', '.join(r['files'])}")
    return 3 if found else 0
