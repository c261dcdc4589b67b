"""MAPPO training end to end, checkpoints, resume, bad checkpoints."""

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from v2x_mass.simulator.mappo import CheckpointError, TrainConfig, Trainer, load_checkpoint, train
from v2x_mass.policy import load_actor

pytestmark = pytest.mark.slow     # real processes or long runs: the full tier only

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]
SMALL = dict(episodes=8, episodes_per_update=2, eval_every=8, eval_episodes=2, epochs=2)


def _weights(path):
    return [w for layer in load_actor(path).layers for w in layer]


def test_few_episode_training_end_to_end(tmp_path):
    best = train(TrainConfig(controller="marl-hss", **SMALL), tmp_path)
    assert best.is_file()
    for f in ("metrics.csv", "eval.csv", "learning.png", "headway.png", "checkpoint.pt"):
        assert (tmp_path / f).is_file()
    rows = (tmp_path / "metrics.csv").read_text().strip().splitlines()
    assert len(rows) == 1 + 4          # header + 4 updates of 2 episodes
    p = subprocess.run(CLI + ["evaluate", "--checkpoint", str(tmp_path), "--controller", "marl-hss",
                              "--episodes", "2", "--json"], capture_output=True, text=True,
                       timeout=300)
    assert p.returncode == 0, p.stderr
    doc = json.loads(p.stdout)
    assert doc["actions"] == "greedy" and doc["summary"]["collisions"] == 0


def test_the_best_reward_actor_is_the_evaluation_with_the_best_team_reward(tmp_path):
    """The reference's checkpoint rule: the evaluation reward is the team reward as training
    counts it (the env's regional rewards), and actor-best-reward.npz is the evaluated actor
    whose mean evaluation reward was highest."""
    import csv

    from v2x_mass.simulator.env import make_env
    from v2x_mass.simulator.mappo import evaluate_actor
    cfg = TrainConfig(controller="marl-mass", **dict(SMALL, eval_every=2))
    train(cfg, tmp_path)
    rows = list(csv.DictReader((tmp_path / "eval.csv").open()))
    assert len(rows) == 4
    best = max(float(r["reward"]) for r in rows)
    ms = evaluate_actor(tmp_path / "actor-best-reward.npz", "mass", cfg.eval_episodes,
                        seed=10_000_000, reward="custom")
    assert np.mean([m.team_reward for m in ms]) == pytest.approx(best, abs=1e-9)
    # the same episode stepped through the PettingZoo env sums to the same team reward
    actor = load_actor(tmp_path / "actor-best-reward.npz")
    env = make_env(shield="mass", reward="custom", seed=10_000_000)
    obs, _ = env.reset()
    total = 0.0
    while env.agents:
        acts = {a: actor.act(obs[a]) for a in env.agents}
        obs, rew, *_ = env.step(acts)
        total += float(np.mean(list(rew.values())))
    assert total == pytest.approx(ms[0].team_reward, abs=1e-9)


def test_the_weights_do_not_depend_on_the_rollout_workers(tmp_path):
    """Each episode of an update is a pure job (its seeds and the nets' weights): one worker or
    two processes give the same trained actor, bit for bit."""
    cfg = dict(SMALL, episodes=4)
    one = train(TrainConfig(controller="marl-mass", seed=3, **cfg), tmp_path / "one", workers=1)
    two = train(TrainConfig(controller="marl-mass", seed=3, **cfg), tmp_path / "two", workers=2)
    assert one.read_bytes() == two.read_bytes()
    rows = [(tmp_path / d / "metrics.csv").read_text().splitlines() for d in ("one", "two")]
    strip = [[",".join(r.split(",")[:-1]) for r in rs] for rs in rows]   # all but wall_s
    assert strip[0] == strip[1]


def test_a_run_killed_mid_way_resumes_to_the_same_result(tmp_path):
    """SIGKILL a training process after its first checkpoint; the same command continues it and
    ends with the weights and the per-update rows of an uninterrupted run."""
    import os
    import signal
    import time
    cfg = TrainConfig(controller="marl-mass", seed=3, **SMALL)
    train(cfg, tmp_path / "straight")
    killed = tmp_path / "killed"
    code = (f"from simulator.mappo import TrainConfig, train; "
            f"train(TrainConfig(controller='marl-mass', seed=3, **{SMALL!r}), {str(killed)!r})")
    p = subprocess.Popen([sys.executable, "-c", code])
    deadline = time.time() + 240
    while not (killed / "checkpoint.pt").exists() and p.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    done = load_checkpoint(killed / "checkpoint.pt")["state"]["episodes"]
    assert 0 < done < cfg.episodes, "the kill did not land mid-way"
    train(cfg, killed)
    a, b = _weights(tmp_path / "straight" / "actor-last.npz"), _weights(killed / "actor-last.npz")
    assert all(np.array_equal(x, y) for x, y in zip(a, b))

    def rows(d):     # every column but the wall time
        lines = (d / "metrics.csv").read_text().strip().splitlines()
        return [",".join(c for k, c in zip(lines[0].split(","), ln.split(",")) if k != "wall_s")
                for ln in lines]
    assert rows(killed) == rows(tmp_path / "straight")
    # the config is part of the run: another one in the same folder is refused
    with pytest.raises(CheckpointError, match="another config"):
        Trainer(TrainConfig(controller="marl-mass", seed=4, **SMALL), killed)


def test_lockstep_processes_stop_at_a_checkpoint_on_sigterm_and_resume(tmp_path):
    """`train` of two runs dealt over two processes. One of the processes SIGTERM'd: it stops
    after its round, and the command says so in one line (exit 2). The command SIGTERM'd once
    a run has checkpointed: one line, exit 143, no process left behind, every run's rows
    consistent with its checkpoint. The same command then finishes both runs with the weights
    of runs never interrupted."""
    import os
    import signal
    import time

    from v2x_mass.simulator.mappo import train_lockstep
    args = ["train", "--controller", "marl-mass,marl-hss", "--seeds", "5", "--episodes", "40",
            "--workers", "2", "--batch", "8", "--json"]
    out = tmp_path / "killed"
    ck = out / "marl-mass-s5" / "checkpoint.pt"

    def started():
        p = subprocess.Popen(CLI + args + ["--out", str(out)], stdout=subprocess.PIPE,
                             stderr=subprocess.PIPE, text=True)
        before = ck.stat().st_mtime_ns if ck.exists() else 0
        deadline = time.time() + 240
        while ((ck.stat().st_mtime_ns if ck.exists() else 0) == before and p.poll() is None
               and time.time() < deadline):
            time.sleep(0.02)
        children = subprocess.run(["pgrep", "-P", str(p.pid)], capture_output=True,
                                  text=True).stdout.split()
        lockstep = [c for c in children
                    if b"spawn_main" in Path(f"/proc/{c}/cmdline").read_bytes()]
        assert p.poll() is None and len(lockstep) == 2, (p.poll(), children)
        return p, lockstep

    p, lockstep = started()                     # one lockstep process stopped from outside
    os.kill(int(lockstep[-1]), signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 2 and "was stopped (SIGTERM) before its runs finished" in err, err
    assert "Traceback" not in err
    p, children = started()                     # the command stopped
    os.kill(p.pid, signal.SIGTERM)
    _, err = p.communicate(timeout=120)
    assert p.returncode == 143 and err.strip().splitlines()[-1] == "v2x-mass: terminated", err
    assert "Traceback" not in err

    def alive(pid):
        try:
            return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
        except FileNotFoundError:
            return False
    deadline = time.time() + 10                # (an orphan's exit may take a moment)
    while [c for c in children if alive(c)] and time.time() < deadline:
        time.sleep(0.05)
    assert not [(c, Path(f"/proc/{c}/stat").read_text()) for c in children if alive(c)]
    done = []
    for run in ("marl-mass-s5", "marl-hss-s5"):
        episodes = load_checkpoint(out / run / "checkpoint.pt")["state"]["episodes"]
        rows = (out / run / "metrics.csv").read_text().strip().splitlines()[1:]
        assert len(rows) == episodes // 4          # a row per checkpointed update, no more
        done.append(episodes)
    assert min(done) < 40, "the SIGTERM did not land mid-way"   # (the other may have ended)
    r = subprocess.run(CLI + args + ["--out", str(out)], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stderr
    assert {x["resumed_at_episode"] for x in json.loads(r.stdout)["runs"]} == set(done)
    configs = [TrainConfig(controller=c, seed=5, episodes=40) for c in ("marl-mass", "marl-hss")]
    train_lockstep([(c, tmp_path / "straight" / f"{c.controller}-s5") for c in configs], batch=8)
    for run in ("marl-mass-s5", "marl-hss-s5"):
        a = _weights(tmp_path / "straight" / run / "actor-last.npz")
        b = _weights(out / run / "actor-last.npz")
        assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_several_controllers_train_in_lockstep_groups(tmp_path):
    """Unshielded and shielded runs cannot share a batch: `train` steps each kind in lockstep,
    one group after the other, and reports the runs in the order asked for."""
    p = subprocess.run(CLI + ["train", "--controller", "unsafe,marl-hss", "--seeds", "0-1",
                              "--episodes", "4", "--out", str(tmp_path), "--json"],
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    runs = json.loads(p.stdout)["runs"]
    assert [(r["controller"], r["seed"]) for r in runs] == [
        ("unsafe", 0), ("unsafe", 1), ("marl-hss", 0), ("marl-hss", 1)]
    assert p.stderr.count("train 2 runs in lockstep episodes: 8/8 (100 %)") == 2
    for r in runs:
        assert load_checkpoint(tmp_path / f"{r['controller']}-s{r['seed']}" / "checkpoint.pt")[
            "state"]["episodes"] == 4


def test_asking_for_more_episodes_extends_the_run(tmp_path):
    """The same command with a larger --episodes continues the run to the new length (the
    same weights as a run started with it); fewer than already trained is refused, saying why."""
    cfg = dict(SMALL, episodes=4)
    train(TrainConfig(controller="marl-hss", seed=2, **cfg), tmp_path / "r")
    train(TrainConfig(controller="marl-hss", seed=2, **SMALL), tmp_path / "r")     # extended
    train(TrainConfig(controller="marl-hss", seed=2, **SMALL), tmp_path / "straight")
    a, b = _weights(tmp_path / "r" / "actor-last.npz"), _weights(tmp_path / "straight" / "actor-last.npz")
    assert all(np.array_equal(x, y) for x, y in zip(a, b))
    with pytest.raises(CheckpointError, match="must be >= 8"):
        Trainer(TrainConfig(controller="marl-hss", seed=2, **cfg), tmp_path / "r")


def test_bad_checkpoints_name_the_file(tmp_path):
    bad = tmp_path / "checkpoint.pt"
    bad.write_bytes(b"\\x00garbage")
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        load_checkpoint(bad)
    good_dir = tmp_path / "run"
    train(TrainConfig(controller="unsafe", **SMALL), good_dir)
    data = (good_dir / "checkpoint.pt").read_bytes()
    (tmp_path / "trunc.pt").write_bytes(data[: len(data) // 2])
    with pytest.raises(CheckpointError, match="trunc.pt"):
        load_checkpoint(tmp_path / "trunc.pt")
    with pytest.raises(CheckpointError, match="not found"):
        load_checkpoint(tmp_path / "missing.pt")


def test_unknown_controller_is_one_line():
    p = subprocess.run(CLI + ["train", "--controller", "marl-magic"], capture_output=True,
                       text=True, timeout=60)
    assert p.returncode == 2 and "unknown controller" in p.stderr and "Traceback" not in p.stderr


def test_best_is_the_bundled_actor_of_the_runs_profile():
    """"best" names MARL-MASS at the paper's budget for the run's shield profile (both
    profiles' are shipped, with MARL-HSS's); a run records the concrete name, and its JSON
    says which."""
    from v2x_mass.policy import budget_path, load_actor, make_policy, resolve
    for profile in ("provable", "paper"):
        for controller in ("marl-mass", "marl-hss"):
            about = json.loads(budget_path(controller, profile).with_suffix(".json").read_text())
            assert about["episodes_trained"] == 20_000 and about["profile"] == profile
            assert about["controller"] == controller and about["evaluation"]["episodes"] == 100
            assert budget_path(controller, profile).is_file()
        assert resolve("best", profile) == "marl-mass@" + profile
    about = json.loads(budget_path("marl-mass", "provable").with_suffix(".json").read_text())
    assert about["evaluation"]["collisions"] == 0        # the promise: nothing to choose around
    a = make_policy("best", "provable")
    b = load_actor(budget_path("marl-mass", "provable"))
    assert all((wa == wb).all() and (ba == bb).all()
               for (wa, ba), (wb, bb) in zip(a.layers, b.layers))
    assert resolve("random", "paper") == "random"
    doc = json.loads(subprocess.run(
        [sys.executable, "-m", "v2x_mass.tools.cli", "simulate", "--profile", "paper",
         "--episodes", "1", "--json"], capture_output=True, text=True, check=True).stdout)
    assert doc["policy"] == resolve("best", "paper")
