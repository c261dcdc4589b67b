"""The command line as a user runs it: real processes, real files."""

import json
import subprocess
import sys

import numpy as np
import pytest

CLI = [sys.executable, "-m", "tools.cli"]


def run(*args, **kw):
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=300, **kw)


def test_simulate_json_document():
    p = run("simulate", "--episodes", "2", "--seed", "3", "--shield", "mass", "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert [e["seed"] for e in doc["episodes"]] == [3, 4]
    assert set(doc["summary"]) == {"episodes", "crashed_episodes", "collisions", "min_headway_s",
                                   "min_headway_tick_s", "mean_speed_mps", "merge_percent",
                                   "min_barrier_m", "barrier_violations", "gap_violations",
                                   "unexplained_violations", "announce_mismatches"}
    s = doc["summary"]
    assert s["barrier_violations"] == s["gap_violations"] == s["announce_mismatches"] == 0
    assert s["min_barrier_m"] >= 0 and doc["episodes"][0]["min_barrier_m"] >= s["min_barrier_m"]
    again = json.loads(run("simulate", "--episodes", "2", "--seed", "3", "--json").stdout)
    assert [e["digest"] for e in again["episodes"]] == [e["digest"] for e in doc["episodes"]]


def test_help_explains_itself():
    p = run("--help")
    assert p.returncode == 0 and "simulate" in p.stdout and "bench" in p.stdout
    p = run("simulate", "--help")
    assert "--shield" in p.stdout and "--policy" in p.stdout


@pytest.mark.parametrize("args,needle", [
    (["simulate", "--traffic", "jam"], "unknown traffic"),
    (["simulate", "--shield", "magic"], "unknown shield"),
    (["simulate", "--policy", "smart"], "unknown policy"),
    (["simulate", "--episodes", "0"], "must be positive"),
    (["simulate", "--episodes", "-3"], "must be positive"),
    (["simulate", "--policy", "/nonexistent/actor.npz"], "not found"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_input_is_one_line_and_exit_2(args, needle):
    p = run(*args)
    assert p.returncode == 2
    assert needle in p.stderr and p.stderr.count("\n") == 1 and "Traceback" not in p.stderr


def test_corrupt_and_incompatible_checkpoints(tmp_path):
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"not a zip at all")
    p = run("simulate", "--policy", str(bad))
    assert p.returncode == 2 and "corrupt" in p.stderr and str(bad) in p.stderr
    wrong = tmp_path / "wrong.npz"
    np.savez(wrong, format=np.array("v2x-mass-actor-1"), w0=np.zeros((25, 5)), b0=np.zeros(5))
    p = run("simulate", "--policy", str(wrong))
    assert p.returncode == 2 and "expected (30" in p.stderr


def test_actor_checkpoint_runs(tmp_path):
    from v2x_mass.policy import save_actor
    rng = np.random.default_rng(0)
    path = tmp_path / "actor.npz"
    save_actor(path, [(rng.normal(size=(30, 16)), np.zeros(16)), (rng.normal(size=(16, 5)), np.zeros(5))])
    p = run("simulate", "--policy", str(path), "--json")
    assert p.returncode == 0, p.stderr
    assert json.loads(p.stdout)["summary"]["collisions"] == 0


def test_video_is_rendered(tmp_path):
    out = tmp_path / "ep.gif"
    p = run("simulate", "--shield", "mass", "--video", str(out))
    assert p.returncode == 0, p.stderr
    import imageio.v2 as imageio
    frames = imageio.mimread(out, memtest=False)
    assert len(frames) >= 100
    f = np.asarray(frames[50])
    assert f.std() > 5           # not a black frame
