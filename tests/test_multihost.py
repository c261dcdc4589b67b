"""Several hosts: a router in each of two network namespaces, agents split across them."""

import json
import os
import shutil
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.slow     # real processes or long runs: the full tier only

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]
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


PROBE = """
import asyncio, dataclasses, json, sys, time
import zenoh
from v2x_mass import access
from v2x_mass.transport import ZenohBus
ep, keys, rogue = sys.argv[1:4]
out = {}
async def main():
    try:       # another run's certificate and credentials
        (await ZenohBus.open(connect=[ep], mode="client", connect_timeout_s=2.0,
                             identity=access.load_identity(rogue, "agent-9"))).close()
        out["rogue-ca"] = "session"
    except ConnectionError:
        out["rogue-ca"] = "refused"
    # agent-0's certificate with agent-9's password: a session, and no right to speak for 9
    mixed = dataclasses.replace(access.load_identity(keys, "agent-9"),
                                tls=access.load_identity(keys, "agent-0").tls)
    bus = await ZenohBus.open(connect=[ep], mode="client", identity=mixed)
    spy = await ZenohBus.open(connect=[ep], mode="client",
                              identity=access.load_identity(keys, "recorder"))
    seen = []
    spy.subscribe("v2x/mh/cell/*/9/**", lambda k, p: seen.append(p))
    await asyncio.sleep(0.5)
    for _ in range(5):
        bus.publish("v2x/mh/cell/0/9/state", b"forged")
        await asyncio.sleep(0.05)
    await asyncio.sleep(0.5)
    out["mixed-delivered"] = len([p for p in seen if p == b"forged"])
    bus.close()
    spy.close()
asyncio.run(main())
# the right password and the run's CA, but no certificate of its own
c = zenoh.Config()
for k, v in (("mode", "client"), ("scouting/multicast/enabled", False), ("connect/endpoints", [ep]),
             ("transport/link/tls", {"root_ca_certificate": keys + "/tls-ca.pem",
                                     "verify_name_on_connect": False}),
             ("transport/auth/usrpwd", {"user": "agent-9",
                                        "password": access.load_identity(keys, "agent-9").password})):
    c.insert_json5(k, json.dumps(v))
try:
    zenoh.open(c).close()
    out["no-certificate"] = "session"
except zenoh.ZError:
    out["no-certificate"] = "refused"
print(json.dumps(out))
"""


def test_run_across_two_namespaces(two_hosts, tmp_path):
    """The README's recipe across two hosts, over mutual TLS: a world and a router per host,
    each router listening on tls/ only and admitting only the run's identities (certificate
    common name and user name together; the relay logs in to the world's router and trusts it by
    its certificate), agents with signed V2V (`--keys`). A client holding another run's
    certificate, or the right password without a certificate, gets no session; one with another
    process's certificate and its own password cannot speak for its vehicles. The road: a
    corridor of two merge zones with 300 m radios, one zone's agents on each host (the router of
    each stretch), the digest of the in-process run."""
    a, b = ADDR
    road = ["--traffic", "corridor:18", "--faults", "range=300m"]
    keys, rogue = tmp_path / "keys", tmp_path / "rogue"
    for folder in (keys, rogue):
        made = subprocess.run(CLI + ["keys", "create", "--out", str(folder), "--run", "mh",
                                     "--vehicles", "0-17", "--groups", "0-8;9-17"],
                              capture_output=True, text=True, timeout=60)
        assert made.returncode == 0, made.stderr
    world = _in(NS[0], "world", "--run", "mh", "--listen", f"tls/{a}:7471", "--vehicles", "0-17",
                "--seed", "3", "--shield", "mass", *road, "--keys", str(keys), "--json",
                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    router = _in(NS[1], "router", "--listen", f"tls/{b}:7472", "--connect", f"tls/{a}:7471",
                 "--keys", str(keys), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    probe = subprocess.run(["ip", "netns", "exec", NS[1], sys.executable, "-c", PROBE,
                            f"tls/{b}:7472", str(keys), str(rogue)],
                           capture_output=True, text=True, timeout=60)
    agents = [_in(NS[0], "spawn", "--run", "mh", "--connect", f"tls/{a}:7471", "--vehicles", "0-8",
                  "--keys", str(keys)),
              _in(NS[1], "spawn", "--run", "mh", "--connect", f"tls/{b}:7472", "--vehicles",
                  "9-17", "--keys", str(keys))]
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
    assert probe.returncode == 0, probe.stderr[-2000:]
    assert json.loads(probe.stdout.splitlines()[-1]) == {
        "rogue-ca": "refused", "mixed-delivered": 0, "no-certificate": "refused"}
    doc = json.loads(out)
    local = subprocess.run(CLI + ["simulate", "--seed", "3", "--shield", "mass", "--policy", "best",
                                  *road, "--json"],
                           capture_output=True, text=True, timeout=120)
    assert doc["episodes"][0]["digest"] == json.loads(local.stdout)["episodes"][0]["digest"]
    assert doc["runtime"]["transport_faults"] == 0
    assert doc["runtime"]["security"] == "ecdsa-p256" and doc["runtime"]["rejected"] == {}
    assert doc["runtime"]["access"] == "zenoh-mtls-usrpwd-acl"


def test_losing_the_relay_router_is_reported(two_hosts, tmp_path):
    """The relay router of host B dies mid-run: B's agents stop within seconds with one line
    (exit 4: they lost their world), and the world reports a degraded run (exit 3: vehicles
    without commands), never made-up episodes with exit 0."""
    a, b = ADDR
    keys = tmp_path / "keys"
    made = subprocess.run(CLI + ["keys", "create", "--out", str(keys), "--run", "mr",
                                 "--vehicles", "0-8", "--groups", "0-3;4-8"],
                          capture_output=True, text=True, timeout=60)
    assert made.returncode == 0, made.stderr
    world = _in(NS[0], "world", "--run", "mr", "--listen", f"tls/{a}:7473", "--vehicles", "0-8",
                "--seed", "3", "--episodes", "20", "--keys", str(keys), "--timeout", "3",
                "--json", stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    router = _in(NS[1], "router", "--listen", f"tls/{b}:7474", "--connect", f"tls/{a}:7473",
                 "--keys", str(keys), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(1.0)
    near = _in(NS[0], "spawn", "--run", "mr", "--connect", f"tls/{a}:7473", "--vehicles", "0-3",
               "--keys", str(keys), stderr=subprocess.PIPE, text=True)
    far = _in(NS[1], "spawn", "--run", "mr", "--connect", f"tls/{b}:7474", "--vehicles", "4-8",
              "--keys", str(keys), stderr=subprocess.PIPE, text=True)
    try:
        time.sleep(8.0)                        # the run is under way
        assert world.poll() is None and far.poll() is None
        router.kill()
        t0 = time.monotonic()
        far_err = far.communicate(timeout=60)[1]
        assert far.returncode == 4, far_err[-2000:]
        assert time.monotonic() - t0 < 30
        assert "lost the world" in far_err.strip().splitlines()[-1]
        out, err = world.communicate(timeout=300)
        assert world.returncode == 3, err[-2000:]
        assert "degraded run:" in err
        doc = json.loads(out)
        assert doc["runtime"]["dead_vehicle_ticks"] > 0 and doc["runtime"]["degraded"]
        assert near.wait(timeout=30) == 0
    finally:
        for p in (router, near, far, world):
            if p.poll() is None:
                p.kill()
