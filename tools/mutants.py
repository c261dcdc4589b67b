"""`v2x-mass bench mutants`: the share of planted bugs in the safety core that the fast tests kill.

A curated set of mutants (one source edit each) over `v2x_mass/shield.py`, `vehicle.py`,
`topology.py` and `channel.py`. Each is applied to a fresh copy of the tree in a temporary
folder, and the fast tests run against that copy (`PYTHONPATH` first, so the copy is what they
import); a mutant is killed when the tests fail. The tree itself is never edited.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
FAST_TESTS = ("tests/test_shield.py", "tests/test_invariants.py", "tests/test_vehicle.py",
              "tests/test_topology.py", "tests/test_channel.py", "tests/test_scenarios.py",
              "tests/test_v2v_only.py", "tests/test_insider.py", "tests/test_barrier_oracle.py",
              "tests/test_cooperation.py")
BATCH_TESTS = ("tests/test_batch.py",)   # the batched simulator's: equal to the scalar runner


@dataclass(frozen=True)
class Mutant:
    name: str
    module: str          # path under the repository root
    old: str
    new: str
    safety: bool = True  # changes what the shield guarantees (not only efficiency)
    tests: tuple | None = None   # the tests that must kill it (default FAST_TESTS)


MUTANTS = (
    # shield.py
    Mutant("braking-run-ignored", "v2x_mass/shield.py",
           "    if u1 <= w + TAU_S * BRAKE_MPS2:\n        return u1, None",
           "    if True:\n        return u1, None"),
    Mutant("gap-ignores-front-length", "v2x_mass/shield.py",
           " - half_diagonal(f.length, f.width)\n", "\n"),
    Mutant("gap-ignores-ego-length", "v2x_mass/shield.py",
           "    return xf - xr - half_diagonal(rear_length, rear_width)", "    return xf - xr"),
    Mutant("braking-bound-binding-tick-missed", "v2x_mass/shield.py",
           "        ks |= {max(p, math.floor(k_star)), max(p, math.ceil(k_star))}",
           "        pass"),
    Mutant("barrier-without-standstill-gap", "v2x_mass/shield.py",
           "    u1 = (gap_next - d0) / TAU_S\n", "    u1 = gap_next / TAU_S\n"),
    Mutant("no-brake-row", "v2x_mass/shield.py",
           '        rows.append(Row(1.0, ub - nominal_next_speed, f.id, "brake", f.optional))',
           "        pass"),
    Mutant("cbf-row-sign", "v2x_mass/shield.py",
           "rhs = ETA * h + (f.g * f.next_speed", "rhs = ETA * h - (f.g * f.next_speed"),
    Mutant("infeasible-keeps-nominal", "v2x_mass/shield.py",
           "    return lo, max(eps, 0.0)", "    return 0.0, max(eps, 0.0)"),
    Mutant("worst-case-brakes-gently", "v2x_mass/shield.py",
           "return max(0.0, speed - BRAKE_MPS2 * DT_S)", "return max(0.0, speed - A_MAX_MPS2 * DT_S)"),
    Mutant("mandatory-rows-dropped", "v2x_mass/shield.py",
           "rows = [r for r in rows if not r.optional or r.rhs / r.coef >= lo]",
           "rows = [r for r in rows if r.rhs / r.coef >= lo]"),
    Mutant("no-rear-check", "v2x_mass/shield.py",
           '        if h < 0.0:\n            return False, "adjacent-rear"', "        pass"),
    Mutant("no-adjacent-front-check", "v2x_mass/shield.py",
           '        if h < 0.0:\n            return False, "adjacent-front"', "        pass"),
    # vehicle.py
    Mutant("announces-nominal-speed", "v2x_mass/formulation.py",
           "return r.accel, p.steering, r.next_speed, p.g, coop",
           "return r.accel, p.steering, r.nominal_next_speed, p.g, coop"),
    Mutant("hss-front-keeps-speed", "v2x_mass/vehicle.py",
           "else shield.worst_case_next_speed(o.speed)", "else o.speed"),
    Mutant("no-age-of-information", "v2x_mass/vehicle.py",
           "        if o.age_ticks:\n            o = predict_worst_front(o, o.age_ticks)\n", ""),
    Mutant("aged-rear-not-accelerating", "v2x_mass/vehicle.py",
           "        v += A_MAX_MPS2 * DT_S\n", "        pass\n"),
    Mutant("no-aged-lateral-reach", "v2x_mass/vehicle.py",
           "reach = AGED_LATERAL_SHARE * o.speed * o.age_ticks * DT_S", "reach = 0.0"),
    Mutant("obstacle-row-dropped", "v2x_mass/vehicle.py",
           'out[OBSTACLE_ID] = (ob, "obstacle", False, shield.OBSTACLE_PASS_GAP_M)', "pass"),
    Mutant("lane-changes-never-aborted", "v2x_mass/formulation.py",
           "            if not ok:     # abort", "            if False:     # abort"),
    Mutant("no-virtual-front", "v2x_mass/vehicle.py",
           "        if links.leader is None:   # unknown", "        if False:   # unknown"),
    Mutant("stale-parent-messages-used", "v2x_mass/vehicle.py",
           "        elif msg.tick == self.tick:", "        else:"),
    Mutant("overlap-window-narrowed", "v2x_mass/vehicle.py",
           "+ LATERAL_MARGIN_M + reach", "- LATERAL_MARGIN_M + reach"),
    Mutant("yield-commitment-broken", "v2x_mass/shield.py",
           "        v_max = max(min(v_max, speed_cap), v_min)", "        pass"),
    Mutant("current-states-ignored", "v2x_mass/vehicle.py",
           "if vid not in known and st.tick <= self.tick:",
           "if vid not in known and st.tick < self.tick:"),
    Mutant("barrier-trusts-announcements", "v2x_mass/shield.py",
           "    if not f.cooperative:\n        return f.g, f.next_speed",
           "    if True:\n        return f.g, f.next_speed"),
    Mutant("implausible-inputs-used", "v2x_mass/vehicle.py",
           "        if f is not None:\n            self._suspect(j, f)\n            return False",
           "        if False:\n            return False"),
    Mutant("stale-yield-cap-trusted", "v2x_mass/vehicle.py",
           "if (st is not None and st.tick == self.tick and st.speed_cap is not None",
           "if (st is not None and st.speed_cap is not None"),
    Mutant("permission-tolerance", "v2x_mass/shield.py",
           '        if h < 0.0:\n            return False, "adjacent-front"',
           '        if h < -0.01:\n            return False, "adjacent-front"'),
    Mutant("merger-assumed-to-keep-speed", "v2x_mass/shield.py",
           "ego.g * v_min, adj_rear.standstill_gap", "ego.g * ego.speed, adj_rear.standstill_gap"),
    Mutant("no-target-front-row", "v2x_mass/vehicle.py",
           "elif changing and o.id == links.adjacent_leader:",
           "elif False and o.id == links.adjacent_leader:"),
    Mutant("front-stopping-distance-doubled", "v2x_mass/shield.py",
           "    r = gap_next + run_distance(w, p) - d0", "    r = gap_next + 2 * run_distance(w, p) - d0"),
    Mutant("braking-run-distance-sign", "v2x_mass/shield.py",
           "    return DT_S * (ticks * speed - BETA_MPS", "    return DT_S * (ticks * speed + BETA_MPS"),
    Mutant("cooperative-g-ignored", "v2x_mass/vehicle.py",
           "o.speed, gp.g, si.next_speed, gap,", "o.speed, 1.0, si.next_speed, gap,"),
    Mutant("cooperative-next-speed-is-current", "v2x_mass/vehicle.py",
           "o.speed, gp.g, si.next_speed, gap,", "o.speed, gp.g, o.speed, gap,"),
    Mutant("flaky-parents-trusted", "v2x_mass/vehicle.py",
           "(j not in last or now - last[j] > quiet)", "True", safety=False),
    # the batched simulator (its equivalence tests hold it to the scalar runner)
    Mutant("batch-parent-speed-is-nominal", "simulator/batch/episodes.py",
           "            r_c = (sh.ETA * h_p + (g_p * up - gv) * DT_S) / coef[:, :, None]",
           "            r_c = (sh.ETA * h_p + (g_p * v_nom[:, :1, None] - gv) * DT_S)"
           " / coef[:, :, None]", tests=BATCH_TESTS),
    Mutant("batch-barrier-trusts-announced-g", "simulator/batch/episodes.py",
           "        g_front = np.where(coop, np.minimum(F(g), F(cosc)), F(cosc))",
           "        g_front = np.where(coop, F(g), F(cosc))", tests=BATCH_TESTS),
    # topology.py
    Mutant("nearest-ahead-is-farthest", "v2x_mass/topology.py",
           "if best is None or ahead(best, o):", "if best is None or ahead(o, best):"),
    Mutant("cut-in-not-a-parent", "v2x_mass/topology.py",
           "        chosen = [oal.id]\n", "        pass\n"),
    Mutant("lane-change-never-seen", "v2x_mass/topology.py",
           "    return node.target_lane is not None and node.target_lane not in",
           "    return False and node.target_lane not in"),
    Mutant("tie-order-flipped", "v2x_mass/topology.py",
           "(a.x == b.x and a.id < b.id)", "(a.x == b.x and a.id > b.id)", safety=False),
    # channel.py
    Mutant("drops-ignored", "v2x_mass/channel.py",
           "if loss > 0.0 and uniform(*words, 1) < loss:", "if loss > 0.0 and uniform(*words, 1) > 1.0:"),
    Mutant("latency-ignored", "v2x_mass/channel.py",
           "return None if lat is None else msg.send_time + lat\n",
           "return None if lat is None else msg.send_time\n"),
    Mutant("deadline-ignored", "v2x_mass/channel.py",
           "        if arrival > self.deadline(tick) + 1e-12:", "        if False:"),
    Mutant("crash-ignored", "v2x_mass/channel.py",
           "if crash is not None and tick >= crash:", "if False:"),
    Mutant("stale-tick-admitted", "v2x_mass/channel.py",
           "        if msg.tick != tick:\n", "        if False:\n"),
    Mutant("bursts-ignored", "v2x_mass/channel.py",
           "bad = (u >= rr) if bad else (u < p)", "bad = False"),
)


class MutantError(RuntimeError):
    """A mutant's source text is not in its module (the code moved on: update the mutant)."""


# where each source folder lives in a copy: as installed (`v2x_mass.simulator`, `v2x_mass.tools`),
# so that with the copy first on PYTHONPATH every import finds the copy's module, never the
# development install's (whose finder maps v2x_mass.simulator to this checkout's folder)
_LAYOUT = {"v2x_mass": "v2x_mass", "simulator": "v2x_mass/simulator", "tools": "v2x_mass/tools",
           "tests": "tests"}


def _copy_tree(dst: Path) -> None:
    for d, to in _LAYOUT.items():
        shutil.copytree(ROOT / d, dst / to, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", dst / "pyproject.toml")


def _apply(m: Mutant, dst: Path) -> None:
    """Plant mutant `m` in the copy at `dst` (MutantError unless its text occurs once)."""
    top, _, rest = m.module.partition("/")
    path = dst / _LAYOUT[top] / rest
    src = path.read_text()
    if src.count(m.old) != 1:
        raise MutantError(f"mutant {m.name}: its text occurs {src.count(m.old)} times in "
                          f"{m.module} (expected once)")
    path.write_text(src.replace(m.old, m.new))


def run_in_copy(name: str, argv: list[str], timeout_s: float = 600.0) -> subprocess.CompletedProcess:
    """Run `argv` (cwd: the copy) in a copy of the tree with mutant `name` applied."""
    (m,) = [m for m in MUTANTS if m.name == name]
    with tempfile.TemporaryDirectory(prefix="v2x-mutant-") as tmp:
        tmp = Path(tmp)
        _copy_tree(tmp)
        _apply(m, tmp)
        env = dict(os.environ, PYTHONPATH=str(tmp), PYTHONDONTWRITEBYTECODE="1")
        return subprocess.run(argv, cwd=tmp, env=env, capture_output=True, text=True,
                              timeout=timeout_s)


def run_one(m: Mutant, tests=None, timeout_s: float = 900.0) -> dict:
    """Apply one mutant to a copy of the tree and run the fast tier of the tests there
    (`tests`, else the mutant's own, else FAST_TESTS), up to the first failure."""
    tests = tests or m.tests or FAST_TESTS
    with tempfile.TemporaryDirectory(prefix="v2x-mutant-") as tmp:
        tmp = Path(tmp)
        _copy_tree(tmp)
        _apply(m, tmp)
        env = dict(os.environ, PYTHONPATH=str(tmp), PYTHONDONTWRITEBYTECODE="1")
        t0 = time.time()
        try:
            present = [t for t in tests if (tmp / t).exists()]
            p = subprocess.run([sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider",
                                "-m", "not slow", *present], cwd=tmp, env=env,
                               capture_output=True, text=True, timeout=timeout_s)
            rc, tail = p.returncode, p.stdout.strip().splitlines()[-1:] or [""]
        except subprocess.TimeoutExpired:
            rc, tail = -1, ["timeout"]
        failed = [ln.split(" ")[1] for ln in p.stdout.splitlines()
                  if ln.startswith("FAILED ")] if rc > 0 else []
        return {"mutant": m.name, "module": m.module, "safety": m.safety, "killed": rc != 0,
                "killed_by": failed[0] if failed else None, "seconds": round(time.time() - t0, 1),
                "summary": tail[0]}


def bench_mutants(names: list[str] | None = None, on_result=None) -> dict:
    """Run every mutant (or those named); the killed share overall, per module, safety core."""
    chosen = [m for m in MUTANTS if names is None or m.name in names]
    if names is not None and len(chosen) != len(set(names)):
        unknown = set(names) - {m.name for m in MUTANTS}
        raise MutantError(f"unknown mutants: {', '.join(sorted(unknown))}")
    results = []
    for m in chosen:
        r = run_one(m)
        results.append(r)
        if on_result is not None:
            on_result(r)

    def share(rs):
        return round(100.0 * sum(r["killed"] for r in rs) / len(rs), 1) if rs else None
    modules = sorted({r["module"] for r in results})
    core = [r for r in results if r["module"] in ("v2x_mass/shield.py", "v2x_mass/vehicle.py",
                                                  "v2x_mass/formulation.py")]
    return {"mutants": len(results), "killed": sum(r["killed"] for r in results),
            "killed_percent": share(results), "safety_core_killed_percent": share(core),
            "by_module": {mod: share([r for r in results if r["module"] == mod])
                          for mod in modules},
            "survivors": [r["mutant"] for r in results if not r["killed"]],
            "tests": list(FAST_TESTS), "batch_tests": list(BATCH_TESTS), "results": results}
