"""Several hosts: a router in each of two network namespaces, agents split across them."""

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

CLI = [sys.executable, "-m", "tools.cli"]
NS = ("v2xmassA", "v2xmassB")
ADDR = ("10.231.77.1", "10.231.77.2")     # the test's own hosts, inside its own namespaces


def _sh(*cmd):
    return subprocess.run(cmd, capture_output=True, text=True)


def _netns_available() -> str | None:
    if shutil.which("ip") is None:
        return "iproute2 (ip) is not installed"
    if os.geteuid() != 0:
        return "creating network namespaces needs root"
    p = _sh("ip", "netns", "add", "v2xmassprobe")
    if p.returncode != 0:
        return f"ip netns unavailable: {p.stderr.strip()}"
    _sh("ip", "netns", "delete", "v2xmassprobe")
    return None


@pytest.fixture
def two_hosts():
    why = _netns_available()
    if why:
        pytest.skip(why)
    for ns in NS:
        _sh("ip", "netns", "delete", ns)
        assert _sh("ip", "netns", "add", ns).returncode == 0
        _sh("ip", "-n", ns, "link", "set", "lo", "up")
    assert _sh("ip", "link", "add", "v2xvethA", "type", "veth", "peer", "name", "v2xvethB").returncode == 0
    for ns, dev, addr in zip(NS, ("v2xvethA", "v2xvethB"), ADDR):
        _sh("ip", "link", "set", dev, "netns", ns)
        _sh("ip", "-n", ns, "addr", "add", f"{addr}/30", "dev", dev)
        _sh("ip", "-n", ns, "link", "set", dev, "up")
    try:
        yield
    finally:
        for ns in NS:
            _sh("ip", "netns", "delete", ns)


def _in(ns, *args, **kw):
    return subprocess.Popen(["ip", "netns", "exec", ns] + CLI + list(args), **kw)


def test_run_across_two_namespaces(two_hosts, tmp_path):
    """The README's recipe: a world and a router per host, the routers admitting only the run's
    identities (the relay logs in to the world's router), agents with signed V2V (`--keys`)."""
    a, b = ADDR
    keys = tmp_path / "keys"
    made = subprocess.run(CLI + ["keys", "create", "--out", str(keys), "--run", "mh",
                                 "--vehicles", "0-8", "--groups", "0-3;4-8"], capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    world = _in(NS[0], "world", "--run", "mh", "--listen", f"tcp/{a}:7471", "--vehicles", "0-8",
                "--seed", "3", "--shield", "mass", "--keys", str(keys), "--json", stdout=subprocess.PIPE,
                stderr=subprocess.PIPE, text=True)
    router = _in(NS[1], "router", "--listen", f"tcp/{b}:7472", "--connect", f"tcp/{a}:7471",
                 "--keys", str(keys), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    agents = [_in(NS[0], "spawn", "--run", "mh", "--connect", f"tcp/{a}:7471", "--vehicles", "0-3",
                  "--keys", str(keys)),
              _in(NS[1], "spawn", "--run", "mh", "--connect", f"tcp/{b}:7472", "--vehicles", "4-8",
                  "--keys", str(keys))]
    try:
        out, err = world.communicate(timeout=300)
        assert world.returncode == 0, err[-2000:]
        for p in agents:
            assert p.wait(timeout=30) == 0
    finally:
        router.terminate()
        router.wait(timeout=10)
        for p in agents + [world]:
            if p.poll() is None:
                p.kill()
    doc = json.loads(out)
    local = subprocess.run(CLI + ["simulate", "--seed", "3", "--shield", "mass", "--policy", "best",
                                  "--json"],
                           capture_output=True, text=True, timeout=120)
    assert doc["episodes"][0]["digest"] == json.loads(local.stdout)["episodes"][0]["digest"]
    assert doc["runtime"]["transport_faults"] == 0
    assert doc["runtime"]["security"] == "ecdsa-p256" and doc["runtime"]["rejected"] == {}
    assert doc["runtime"]["access"] == "zenoh-usrpwd-acl"
