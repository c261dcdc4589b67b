"""`--cluster`: a real Ray cluster on loopback (head on 127.0.0.1), the same results as local.

One head for the module (`ray start --head`, 2 CPUs, no dashboard), stopped afterwards. A fault
sweep and a two-seed training go through `--cluster` and must equal the local runs row for row
and weight for weight; a Ray worker killed mid-sweep is retried and the sweep completes with the
same rows.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import secrets

import psutil
import pytest

pytestmark = pytest.mark.slow     # real processes or long runs: the full tier only

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]
RAY = shutil.which("ray") or str(Path(sys.executable).with_name("ray"))
# Ray's token authentication: this module's cluster admits only drivers holding its token
TOKEN = secrets.token_hex(32)
ENV = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0", "RAY_DEDUP_LOGS": "0",
       "RAY_AUTH_MODE": "token", "RAY_AUTH_TOKEN": TOKEN}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def ray_head():
    tmp = tempfile.mkdtemp(prefix="ray", dir="/tmp")      # short: Ray's socket paths
    port = _free_port()
    p = subprocess.run([RAY, "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}",
                        "--num-cpus=2", "--include-dashboard=false", "--disable-usage-stats",
                        f"--temp-dir={tmp}"], capture_output=True, text=True, env=ENV,
                       timeout=180)
    assert p.returncode == 0, p.stderr[-2000:]
    try:
        yield f"127.0.0.1:{port}"
    finally:
        subprocess.run([RAY, "stop", "--force"], capture_output=True, env=ENV, timeout=120)
        shutil.rmtree(tmp, ignore_errors=True)


def _cli(*args, timeout=600):
    p = subprocess.run(CLI + list(args), capture_output=True, text=True, env=ENV,
                       timeout=timeout)
    assert p.returncode == 0, p.stderr[-3000:]
    return p


def _cells(out: Path) -> list[dict]:
    return json.loads((out / "results.json").read_text())["cells"]


SWEEP = ["faults", "--grid", "drop=0,0.5;latency=0ms,60ms", "--episodes", "2", "--seed", "40",
         "--shield", "mass", "--policy", "rule", "--json"]


def test_a_sweep_on_the_cluster_equals_the_local_sweep(ray_head, tmp_path):
    _cli(*SWEEP, "--out", str(tmp_path / "local"))
    doc = json.loads(_cli(*SWEEP, "--out", str(tmp_path / "ray"), "--cluster", ray_head).stdout)
    assert doc["cells"] == 4
    assert _cells(tmp_path / "ray") == _cells(tmp_path / "local")
    for f in ("results.csv", "summary.md", "heatmap.png"):
        assert (tmp_path / "ray" / f).is_file()


def test_two_seed_training_on_the_cluster_equals_local_training(ray_head, tmp_path):
    import torch

    args = ["train", "--controller", "marl-mass", "--seeds", "0,1", "--episodes", "8", "--json"]
    local = json.loads(_cli(*args, "--out", str(tmp_path / "local")).stdout)
    ray = json.loads(_cli(*args, "--out", str(tmp_path / "ray"), "--cluster", ray_head).stdout)
    assert [r["seed"] for r in ray["runs"]] == [0, 1] == [r["seed"] for r in local["runs"]]
    for seed in (0, 1):
        a, b = tmp_path / "local" / f"marl-mass-s{seed}", tmp_path / "ray" / f"marl-mass-s{seed}"
        assert (a / "actor-best.npz").read_bytes() == (b / "actor-best.npz").read_bytes()
        ca = torch.load(a / "checkpoint.pt", weights_only=True)
        cb = torch.load(b / "checkpoint.pt", weights_only=True)
        for part in ("actor", "critic"):
            for k in ca[part]:
                assert torch.equal(ca[part][k], cb[part][k]), (seed, part, k)
        assert ca["state"]["episodes"] == cb["state"]["episodes"] == 8


def _kill_a_busy_worker(stop: threading.Event, killed: list) -> None:
    """SIGKILL the first Ray worker seen running a sweep cell."""
    while not stop.is_set() and not killed:
        for p in psutil.process_iter(["pid", "cmdline"]):
            if any("ray::run_cell" in part for part in (p.info["cmdline"] or [])):
                try:
                    os.kill(p.info["pid"], signal.SIGKILL)
                    killed.append(p.info["pid"])
                except ProcessLookupError:
                    continue
                return
        time.sleep(0.05)


def test_a_killed_worker_is_retried_and_the_sweep_completes_the_same(ray_head, tmp_path):
    sweep = ["faults", "--grid", "drop=0,0.2,0.5;latency=0ms,60ms", "--episodes", "3", "--seed",
             "70", "--shield", "hss", "--policy", "rule", "--json"]
    _cli(*sweep, "--out", str(tmp_path / "local"))
    stop, killed = threading.Event(), []
    killer = threading.Thread(target=_kill_a_busy_worker, args=(stop, killed), daemon=True)
    killer.start()
    try:
        _cli(*sweep, "--out", str(tmp_path / "ray"), "--cluster", ray_head)
    finally:
        stop.set()
        killer.join(5)
    assert killed, "no Ray worker was seen running a cell: the test did not kill anything"
    assert _cells(tmp_path / "ray") == _cells(tmp_path / "local")


def test_a_driver_without_the_token_is_refused_in_one_line(ray_head, tmp_path):
    env = {**ENV, "RAY_AUTH_TOKEN": secrets.token_hex(32)}
    p = subprocess.run(CLI + SWEEP + ["--out", str(tmp_path), "--cluster", ray_head],
                       capture_output=True, text=True, env=env, timeout=300)
    assert p.returncode == 2, p.stderr[-2000:]
    assert "Traceback" not in p.stderr and p.stderr.strip().count("\n") == 0, p.stderr[-2000:]
    assert not (tmp_path / "results.json").exists()


def test_no_cluster_at_the_address_is_one_line(tmp_path):
    p = subprocess.run(CLI + SWEEP + ["--out", str(tmp_path), "--cluster",
                                      f"127.0.0.1:{_free_port()}"],
                       capture_output=True, text=True, env=ENV, timeout=300)
    assert p.returncode == 2
    assert "no Ray cluster at" in p.stderr and "Traceback" not in p.stderr
    assert p.stderr.strip().count("\n") == 0
