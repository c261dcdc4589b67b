"""The command line as a user runs it: real processes, real files."""

import json
import subprocess
import sys

import numpy as np
import pytest

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]


def run(*args, **kw):
    return subprocess.run(CLI + list(args), capture_output=True, text=True, timeout=300, **kw)


def test_simulate_json_document():
    p = run("simulate", "--episodes", "2", "--seed", "3", "--shield", "mass", "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)          # stdout is the document alone; progress is on stderr
    # stderr is not a terminal here: plain progress lines, by tick, every 10 %
    lines = p.stderr.splitlines()
    assert lines[0] == "simulate ticks: 60/600 (10 %)" and lines[-1] == "simulate ticks: 600/600 (100 %)"
    assert len(lines) == 10
    assert [e["seed"] for e in doc["episodes"]] == [3, 4]
    assert set(doc["summary"]) == {"episodes", "crashed_episodes", "collisions", "min_headway_s",
                                   "min_headway_tick_s", "mean_speed_mps", "merge_percent",
                                   "min_barrier_m", "barrier_violations", "gap_violations",
                                   "unexplained_violations", "announce_mismatches",
                                   "misbehaviour_reports", "misbehaviour_by_reason"}
    s = doc["summary"]
    assert s["barrier_violations"] == s["gap_violations"] == s["announce_mismatches"] == 0
    assert s["misbehaviour_reports"] == 0       # honest CAVs: no false positive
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
    (["simulate", "--policy", "marl-mass@fast"], "unknown policy"),
    (["table", "--bundle", "/tmp/x"], "give --runs"),
    (["simulate", "--profile", "fast"], "unknown profile"),
    (["compare", "--profile", "paper:trap=1"], "bad paper switch"),
    (["faults", "--grid", "drop=0", "--out", "/tmp/x", "--profile", "paper2"], "unknown profile"),
    (["simulate", "--episodes", "0"], "must be positive"),
    (["simulate", "--batch", "0"], "must be positive"),
    (["simulate", "--batch", "8", "--profile", "paper", "--sensing-range", "100"],
     "sensing range of 100 m"),
    (["bench", "batch", "--shields", "cs"], "--shields: cs"),
    (["bench", "batch", "--profiles", "provable,papr"], "--profiles: unknown profile"),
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


def test_timeouts_must_be_positive():
    for cmd in (["run", "--timeout", "0"], ["run", "--timeout", "-1"],
                ["spawn", "--run", "r", "--connect", "tcp/127.0.0.1:1", "--vehicles", "0",
                 "--timeout", "0", "--insecure"]):
        p = run(*cmd)
        assert p.returncode == 2 and "positive number of seconds" in p.stderr
        assert len(p.stderr.strip().splitlines()) == 1


def test_keys_create_refuses_to_overwrite_an_authority(tmp_path):
    args = ("keys", "create", "--out", str(tmp_path / "k"), "--run", "r", "--vehicles", "0-1")
    assert run(*args).returncode == 0
    before = (tmp_path / "k" / "authority.key").read_bytes()
    p = run(*args)
    assert p.returncode == 2 and "already holds an authority key" in p.stderr
    assert (tmp_path / "k" / "authority.key").read_bytes() == before
    assert run(*args, "--force").returncode == 0
    assert (tmp_path / "k" / "authority.key").read_bytes() != before


def test_run_problems_are_said_in_words():
    from v2x_mass.tools.cli import runtime_problems
    assert runtime_problems({"fallbacks": {}, "rejected": {}}) == "run problems: none"
    line = runtime_problems({"fallbacks": {"infeasible:cbf": 3}, "late_commands": 35,
                             "dead_vehicle_ticks": 35, "rejected": {"garbage": 2}})
    assert "35 commands past the tick deadline" in line and "35 vehicle-ticks" in line
    assert "3 ticks (only the paper CBF rows)" in line and "garbage 2" in line


def test_table_of_a_short_training_run(tmp_path):
    from v2x_mass.simulator.mappo import TrainConfig, train
    train(TrainConfig(controller="marl-mass", episodes=2, episodes_per_update=2, eval_every=2,
                      eval_episodes=1, epochs=1), tmp_path / "marl-mass-s0")
    p = run("table", "--runs", str(tmp_path), "--episodes", "1", "--workers", "1")
    assert p.returncode == 0, p.stderr
    for png in ("learning-over-seeds.png", "headway-over-seeds.png",
                "evaluation-over-seeds.png"):
        assert (tmp_path / png).stat().st_size > 1000, png
    p = run("table", "--runs", str(tmp_path), "--episodes", "1", "--workers", "1", "--sample",
            "--checkpoint", "best-reward", "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["actions"] == "sampled" and doc["rows"][0]["controller"] == "marl-mass"
    row = doc["rows"][0]              # the promise's figures, on ground truth at every tick
    assert row["min_headway_tick_s"] >= 0.5 and row["min_barrier_m"] >= 0.0
    p = run("table", "--runs", str(tmp_path), "--checkpoint", "newest")
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1
    # --bundle: the best seed's actor, copied whole, with where it came from
    out = tmp_path / "bundle"
    p = run("table", "--runs", str(tmp_path), "--episodes", "1", "--workers", "1",
            "--bundle", str(out), "--json")
    assert p.returncode == 0, p.stderr
    assert str(out / "marl-mass.npz") in json.loads(p.stdout)["files"]
    actor = tmp_path / "marl-mass-s0" / "actor-best.npz"
    assert (out / "marl-mass.npz").read_bytes() == actor.read_bytes()
    about = json.loads((out / "marl-mass.json").read_text())
    assert about["seed"] == 0 and about["source"] == str(actor)
    assert about["episodes_trained"] == 2 and about["evaluation"]["episodes"] == 1
    assert sorted(out.iterdir()) == [out / "marl-mass.json", out / "marl-mass.npz"]  # no .tmp


def test_record_without_a_router_stops_on_ctrl_c_and_writes_nothing(tmp_path):
    """It once ignored Ctrl-C for 30 s (a blocking retry inside the event loop), printed a Zenoh
    error with a Rust source path and left a stub recording."""
    import signal
    import time
    out = tmp_path / "r.mcap"
    from pathlib import Path
    # SIGINT as a terminal's Ctrl-C delivers it (a test run started in the background inherits
    # SIGINT ignored, and so would the child)
    p = subprocess.Popen(CLI + ["record", "--run", "x", "--connect", "tcp/127.0.0.1:1", "--insecure",
                                str(out)],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    # Ctrl-C once it is retrying the connection: Zenoh's runtime threads (app-*, net-*) are up
    # (a loaded machine may take seconds to get there; a Ctrl-C during the imports is another
    # matter)
    def zenoh_started() -> bool:
        names = []
        for t in Path(f"/proc/{p.pid}/task").glob("*/comm"):
            try:
                names.append(t.read_text())
            except OSError:
                pass
        return any(n.startswith(("app-", "net-")) for n in names)
    deadline = time.monotonic() + 60.0
    while not zenoh_started() and time.monotonic() < deadline:
        time.sleep(0.1)
    time.sleep(0.5)
    t0 = time.monotonic()
    p.send_signal(signal.SIGINT)
    try:
        _, err = p.communicate(timeout=20)
    except subprocess.TimeoutExpired:
        p.kill()
        pytest.fail(f"no exit 20 s after Ctrl-C; stderr: {p.communicate()[1][-2000:]}")
    assert time.monotonic() - t0 < 10.0        # the bug was a 30 s retry that ignored Ctrl-C
    assert p.returncode == 130 and err.strip() == "v2x-mass: interrupted", err
    assert not out.exists()


def test_an_unreachable_router_is_one_line_without_zenoh_internals():
    import asyncio

    from v2x_mass.transport import ZenohBus

    async def main():
        return await ZenohBus.open(connect=["tcp/127.0.0.1:1"], mode="client",
                                   connect_timeout_s=0.5)
    with pytest.raises(ConnectionError) as e:
        asyncio.run(main())
    text = str(e.value)
    assert "no Zenoh router reachable at tcp/127.0.0.1:1 within 0.5 s" in text
    assert ".rs" not in text and "cargo" not in text and "\n" not in text


def test_the_promise_is_said_only_where_it_is_offered():
    """`evaluate` of MARL-CS (no provable shield) says "not offered", as `simulate` does; a
    provable shield with sensing on says whether it was kept (the same report for `run`)."""
    from v2x_mass.config import EpisodeConfig, promise_offered
    assert promise_offered("mass", "provable", 180.0) and promise_offered("hss", "provable", 1.0)
    assert not any([promise_offered("none", "provable", 180.0),
                    promise_offered("cs", "provable", 180.0),
                    promise_offered("mass", "paper", 180.0),
                    promise_offered("mass", "provable", 0.0)])
    assert EpisodeConfig(shield="hss").promise_offered
    assert not EpisodeConfig(shield="mass", sensing_range=0.0).promise_offered
    p = run("evaluate", "--controller", "marl-cs", "--episodes", "1")
    assert p.returncode == 0, p.stderr
    assert "promise: not offered" in p.stdout and "promise kept" not in p.stdout, p.stdout
    p = run("evaluate", "--controller", "marl-mass", "--episodes", "1", "--json")
    assert json.loads(p.stdout)["promise_offered"] is True


def test_human_output_has_no_python_reprs(tmp_path):
    """What `keys inspect`, `bench`, `compare`, `inspect`, `diff` and `replay` print for
    people: words and rounded numbers, no dicts, None or epoch floats (--json has those)."""
    from v2x_mass.tools.cli.record import _message_at
    from v2x_mass.tools.cli.report import in_words
    assert in_words({"lost": 3, "late": 0, "used": 11764}) == "lost 3, late 0, used 11764"
    assert in_words({"ticks": 116, "mean": 0.10218141085664768, "gap": None,
                     "ok": True}) == "ticks 116, mean 0.1022, gap -, ok yes"
    assert in_words(403.53146999999996) == "403.5" and in_words(10084.2) == "10084"
    assert in_words(list(range(20))).endswith("... (20 in all)")
    assert _message_at({"episode": 0, "key": "cell/0/0/parent_inputs", "tick": 0, "seq": 2,
                        "in_a": True, "in_b": False}) == \
        "episode 0, cell/0/0/parent_inputs, tick 0, seq 2 (only in a)"
    assert run("keys", "create", "--out", str(tmp_path / "k"), "--run", "R", "--vehicles",
               "0-1").returncode == 0
    files = sorted(str(p) for p in (tmp_path / "k").iterdir())
    p = run("keys", "inspect", *files)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert len(lines) == len(files)
    for line in lines:
        assert "=" not in line.split(": ", 1)[1].replace("CN=", "") and "None" not in line, line
    assert any("certificate of the world, run R, valid 20" in x for x in lines)
    assert any("TLS certificate of CN=agent-0" in x for x in lines)
    assert any("Zenoh identity of agent-0" in x for x in lines)
