"""`v2x-mass faults`: a small sweep end to end, resume, bad grids."""

import json
import subprocess
import sys

import pytest

pytestmark = pytest.mark.slow     # real processes or long runs: the full tier only

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]


def test_sweep_writes_results_and_resumes(tmp_path):
    out = tmp_path / "sweep"
    args = CLI + ["faults", "--grid", "drop=0,0.5;sensing=180,0", "--episodes", "2",
                  "--workers", "2", "--out", str(out), "--json"]
    p = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr
    doc = json.loads((out / "results.json").read_text())
    assert len(doc["cells"]) == 4
    for f in ("results.csv", "summary.md", "heatmap.png", "curves.png"):
        assert (out / f).is_file()
    perfect = next(c for c in doc["cells"] if c["drop"] == "0" and c["sensing"] == "180")
    lossy = next(c for c in doc["cells"] if c["drop"] == "0.5" and c["sensing"] == "180")
    assert perfect["cooperation_rate"] == 1.0 and lossy["cooperation_rate"] < 0.5
    assert all(c["collisions"] == 0 for c in doc["cells"])
    stamps = {f.name: f.stat().st_mtime_ns for f in (out / "cells").iterdir()}
    p = subprocess.run(args, capture_output=True, text=True, timeout=600)     # resumes: no rerun
    assert p.returncode == 0
    assert {f.name: f.stat().st_mtime_ns for f in (out / "cells").iterdir()} == stamps


def test_bad_grid_is_one_line(tmp_path):
    for grid in ("drop", "drop=2", "latency=fast", ""):
        p = subprocess.run(CLI + ["faults", "--grid", grid, "--out", str(tmp_path)],
                           capture_output=True, text=True, timeout=60)
        assert p.returncode == 2 and "bad --grid" in p.stderr and "Traceback" not in p.stderr


def test_heatmap_colours_do_not_stretch_noise():
    from v2x_mass.tools.faults import colour_limits
    assert colour_limits([25.01, 25.05], 2.0, 0.0, None) == pytest.approx((24.03, 26.03))
    assert colour_limits([99.5, 100.0], 10.0, 0.0, 100.0) == (90.0, 100.0)
    assert colour_limits([10.0, 20.0], 2.0, 0.0, None) == (10.0, 20.0)     # a real spread
    assert colour_limits([None, float("nan")], 1.0, 0.0, 1.0) == (0.0, 1.0)
