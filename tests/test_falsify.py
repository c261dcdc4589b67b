"""`v2x-mass falsify`: no counterexample for either shield within a CI budget; a planted bug is
found; the worst case replays bit for bit; a rerun resumes."""

import json
import subprocess
import sys

import pytest

from v2x_mass.simulator.falsify import MIN_BUDGET
from v2x_mass.tools import mutants

pytestmark = pytest.mark.slow     # real processes or long runs: the full tier only

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]
BUDGET = ["--budget", str(MIN_BUDGET), "--ticks", "60", "--workers", "2"]   # one per core


@pytest.fixture(scope="module")
def searched(tmp_path_factory):
    out = tmp_path_factory.mktemp("falsify")
    p = subprocess.run([*CLI, "falsify", *BUDGET, "--out", str(out), "--json"],
                       capture_output=True, text=True, timeout=600)
    return out, p


def test_no_counterexample_for_either_shield(searched):
    out, p = searched
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["counterexample"] is False
    for sh in ("hss", "mass"):
        r = doc["shields"][sh]
        assert r["scenarios"] >= MIN_BUDGET and r["worst_robustness"] >= 0.0
        assert r["worst_min_barrier_m"] == pytest.approx(r["worst_robustness"])


def test_worst_case_replays_bit_for_bit_and_reruns(searched):
    out, _ = searched
    v = subprocess.run([*CLI, "replay", str(out / "worst-mass.mcap"), "--verify", "--json"],
                       capture_output=True, text=True, timeout=300)
    assert v.returncode == 0 and json.loads(v.stdout)["identical"] is True
    r = subprocess.run([*CLI, "falsify", "--scenario", str(out / "worst-mass.json"), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0 and json.loads(r.stdout)["robustness"] >= 0.0


def test_a_rerun_resumes_from_the_evaluations(searched):
    out, p = searched
    first = json.loads(p.stdout)["shields"]["hss"]
    again = subprocess.run([*CLI, "falsify", "--shield", "hss", *BUDGET, "--out", str(out),
                            "--json"], capture_output=True, text=True, timeout=600)
    r = json.loads(again.stdout)["shields"]["hss"]
    assert r["resumed"] >= first["scenarios"] - 1
    assert r["worst"] == first["worst"] and r["worst_robustness"] == first["worst_robustness"]


def test_the_falsifier_finds_a_planted_bug(tmp_path):
    """A CAV announcing its nominal next speed instead of its safe one (followers would trust a
    lie): the falsifier finds the broken premise and exits 3."""
    p = mutants.run_in_copy("announces-nominal-speed",
                            [*CLI, "falsify", "--shield", "mass", *BUDGET, "--out",
                             str(tmp_path), "--json"])
    assert p.returncode == 3, p.stderr
    assert json.loads(p.stdout)["shields"]["mass"]["worst_robustness"] < 0


def test_budget_in_help_and_code_agree():
    """`--help` quotes the smallest budget the search takes; one less is refused, that one is
    taken."""
    h = subprocess.run([*CLI, "falsify", "--help"], capture_output=True, text=True)
    assert f"at least {MIN_BUDGET}" in " ".join(h.stdout.split())
    p = subprocess.run([*CLI, "falsify", "--budget", str(MIN_BUDGET - 1)], capture_output=True,
                       text=True)
    assert p.returncode == 2 and f">= {MIN_BUDGET}" in p.stderr


def test_the_search_space_has_cooperation_v2v_only_and_insiders():
    """A third of the candidates on a perfect channel (where MASS cooperates), V2V-only ones,
    and insiders: the falsifier searches where the cooperative path is used."""
    import numpy as np

    from v2x_mass.simulator.falsify import DIMENSIONS, decode
    xs = np.random.default_rng(0).random((400, DIMENSIONS))
    scs = [decode(x, "mass") for x in xs]
    perfect = sum(1 for s in scs if s.faults == "") / len(scs)
    assert 0.2 < perfect < 0.5
    assert any(s.sensing_range == 0.0 for s in scs) and any(s.insider for s in scs)
    assert all(s.faults == "" and not s.insider for s in scs if s.sensing_range == 0.0)


def test_bad_scenario_file_is_one_line_and_exit_2(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"shield": "mass", "nonsense": 1}')
    p = subprocess.run([*CLI, "falsify", "--scenario", str(bad)], capture_output=True, text=True)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    assert "not a scenario" in p.stderr
