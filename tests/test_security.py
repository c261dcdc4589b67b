"""Authenticated V2V: attacks on a real run over Zenoh, bad key material, replay windows."""

import asyncio
import json
import socket
import subprocess
import sys
import time

import pytest

from v2x_mass import messages as m
from v2x_mass.keyspace import key as v2x_key, v2v as v2v_key
from v2x_mass import security

pytestmark = pytest.mark.slow     # real processes or long runs: the full tier only

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _run(args, timeout=300):
    return subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout)


FLOOD_S = 1.5


def _cell(signed: bytes) -> int:
    """The road cell of a captured signed State (where its sender said it)."""
    from v2x_mass.keyspace import cell_of
    return cell_of(m.decode(security._dec_signed.decode(signed).payload).x)


def test_attacks_are_refused_or_rejected_and_change_nothing(tmp_path):
    """A live run with access control and signed V2V, attacked from outside (no or wrong
    credentials: no session) and from inside (a compromised agent process holding agent-0's
    identity, so vehicles 0-4's keys): whatever the router lets through is rejected and counted
    by the receivers; the router refuses the rest and rate-limits a flood; the digests equal the
    unattacked run's."""
    from v2x_mass import access
    run, port = "atk", _free_port()
    keys, rogue = tmp_path / "keys", tmp_path / "rogue"
    for folder in (keys, rogue):
        assert _run(["keys", "create", "--out", str(folder), "--run", run, "--vehicles", "0-10",
                     "--groups", "0-4;5-10"]).returncode == 0
    ep = f"tcp/127.0.0.1:{port}"
    # several episodes: the attack starts as soon as there is traffic and lands inside one of
    # them, however fast the runtime has become
    world = subprocess.Popen(CLI + ["world", "--run", run, "--listen", ep, "--vehicles", "0-10",
                                    "--seed", "3", "--episodes", "4", "--keys", str(keys),
                                    "--allow-degraded", "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.5)
    agents = [subprocess.Popen(CLI + ["spawn", "--run", run, "--connect", ep, "--vehicles", g,
                                      "--keys", str(keys)]) for g in ("0-4", "5-10")]

    sent = {}

    async def attack():
        from cryptography.hazmat.primitives import serialization
        from v2x_mass.transport import ZenohBus
        # outsiders: no credentials, another run's credentials, a wrong password
        for ident in (None, access.load_identity(rogue, "agent-0"),
                      access.Identity("agent-0", "not-the-password")):
            with pytest.raises(ConnectionError, match="no Zenoh router reachable"):
                await ZenohBus.open(connect=[ep], mode="client", identity=ident,
                                    connect_timeout_s=1.0)
        bus = ZenohBus(connect=[ep], mode="client", identity=access.load_identity(keys, "agent-0"))
        spy = ZenohBus(connect=[ep], mode="client", identity=access.load_identity(keys, "recorder"))
        captured, seen = [], set()
        bus.subscribe(v2v_key(run, 3, "state"), lambda k, p: captured.append(p))
        spy.subscribe(v2x_key(run, "**"), lambda k, p: seen.add(p))
        tokens = []          # the liveliness tokens every subscriber (the world too) is told of
        spy.watch_liveliness(v2x_key(run, "alive", "*"), lambda k, alive: tokens.append(k))
        try:
            deadline = time.monotonic() + 60.0
            while len(captured) < 5 and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            assert captured, "no traffic to capture"
            insider = security.load_signer(keys, run, 0)           # a compromised vehicle 0
            outsider = security.load_signer(rogue, run, 3)         # a key outside the run
            auth = serialization.load_pem_private_key((keys / "authority.key").read_bytes(), None)
            k_old = security.new_key()
            old_run = security.Signer("old-run", k_old, security.issue(auth, "old-run", 3, k_old))
            def near(payload: bytes) -> int:
                """Two ticks after the captured State's: verified when the receivers use it."""
                return m.decode(security._dec_signed.decode(payload).payload).tick + 2
            # vehicle 3's State from far ahead: every receiver listens to State keys (a bundle
            # reaches only the processes whose vehicles have vehicle 3 as a parent candidate
            # at that moment, so it cannot be what shows the check)
            far_state = m.encode(m.State(sender=3, tick=10**6, seq=10**9, send_time=1.0, x=1.0,
                                         y=0.0, heading=0.0, speed=20.0, course=0.0, lane=1,
                                         hl_action=1, target_lane=1))
            far = m.encode(m.ParentInputs(   # a parent's inputs from far ahead
                safe_input=m.SafeInput(x=0.0, y=0.0, sender=3, tick=10**6, seq=10**9, send_time=1.0,
                                       accel=6.0, next_speed=40.0, steering=0.0),
                gparam=m.GParam(x=0.0, y=0.0, sender=3, tick=10**6, seq=10**9 + 1, send_time=1.0, g=1.0)))
            # what the router must refuse: another process's vehicles, the world's keys
            refused = {
                v2v_key(run, 5, "safe_input", 0): insider.wrap(0, m.encode(m.SafeInput(
                    x=0.0, y=0.0, sender=5, tick=10**6, seq=10**9, send_time=1.0, accel=6.0,
                    next_speed=40.0, steering=0.0))),
                v2x_key(run, "world", "sense", 0): m.encode(m.SenseBatch(tick=0, vehicles=[],
                                                                      senses=[])),
                v2x_key(run, "world", "control"): m.encode(m.Shutdown(reason="forged")),
                v2x_key(run, "world", "command", 5): m.encode(m.CommandBatch(
                    sender=5, tick=0, commands=[m.Command(sender=5, tick=0, accel=4.0,
                                                          steering=0.0)])),
            }
            # tokens for another process's vehicle and for one without an agent (a crashed
            # agent kept "alive"): the router drops both
            forged_tokens = [bus.session.liveliness().declare_token(v2x_key(run, "alive", v))
                             for v in (7, 11)]
            for _ in range(10):
                # vehicle 3's State two ticks ahead (every receiver uses it, so verifies it):
                # signed by vehicle 0, by a key outside the run, by another run's certificate,
                # and vehicle 3's signature over other content; a ParentInputs from far ahead
                env = security._dec_signed.decode(captured[-1])
                ahead = m.encode(m.State(sender=3, tick=near(captured[-1]), seq=10**9,
                                         send_time=1.0, x=1.0, y=0.0, heading=0.0, speed=20.0,
                                         course=0.0, lane=1, hl_action=1, target_lane=1))
                tampered = security._enc.encode(security.Signed(env.cert, env.episode, ahead,
                                                                env.signature))
                # one key carries at most MAX_KEY_RATE_HZ per session: 2 ms apart, all pass
                for key, payload in (
                        (v2v_key(run, 3, "state", 0), insider.wrap(env.episode, ahead)),
                        (v2v_key(run, 3, m.BUNDLE, 0), insider.wrap(env.episode, far)),
                        (v2v_key(run, 3, "state", 0), insider.wrap(env.episode, far_state)),
                        (v2v_key(run, 3, "state", _cell(captured[0])), captured[0]),  # replay
                        (v2v_key(run, 3, "state", 0), tampered),
                        (v2v_key(run, 3, "state", 0), outsider.wrap(env.episode, ahead)),
                        (v2v_key(run, 3, "state", 0), old_run.wrap(env.episode, ahead)),
                        (v2v_key(run, 3, "state", 0), env.payload),                    # unsigned
                        *refused.items()):
                    bus.publish(key, payload)
                    await asyncio.sleep(0.002)
                # its own command key, but a command for another process's vehicle (in
                # whichever episode the run is)
                for e in range(4):
                    bus.publish(v2x_key(run, "world", "command", 0), insider.wrap(e, m.encode(
                        m.CommandBatch(sender=0, tick=60, episode=e, commands=[m.Command(
                            sender=7, tick=60, accel=4.0, steering=0.0)]))))
                    await asyncio.sleep(0.002)
                await asyncio.sleep(0.02)
            # a flood of garbage on its own vehicle's key: the router lets through at most
            # MAX_KEY_RATE_HZ a second of it (per session: vehicle 3's own messages still pass)
            t_flood, flood = time.monotonic(), 0
            while time.monotonic() - t_flood < FLOOD_S:
                for _ in range(100):
                    bus.publish(v2v_key(run, 3, "state", 0), b"\x00" * 64)
                flood += 100
            sent["flood"] = flood
            # a process holding the relay router's credentials may publish anything: the
            # signed world links stop it (and vehicle 0's stolen key does not make it the world)
            relay = ZenohBus(connect=[ep], mode="client",
                             identity=access.load_identity(keys, "router"))
            shutdown = m.encode(m.Shutdown(reason="forged by a relay"))
            me = m.Observed(id=3, x=10.0, y=0.0, heading=0.0, speed=20.0, course=0.0, lane=1)
            for _ in range(5):
                for e in range(4):
                    sense = m.encode(m.SenseBatch(tick=5, episode=e, vehicles=[me],
                                                  senses=[m.Sensed(3, 0, [])]))
                    relay.publish(v2x_key(run, "world", "sense", 0), insider.wrap(e, sense))
                    relay.publish(v2x_key(run, "world", "command", 5), insider.wrap(
                        e, m.encode(m.CommandBatch(sender=5, tick=5, episode=e, commands=[
                            m.Command(sender=5, tick=5, accel=4.0, steering=0.0)]))))
                relay.publish(v2x_key(run, "world", "control"), shutdown)
                relay.publish(v2x_key(run, "world", "control"), insider.wrap(0, shutdown))
                await asyncio.sleep(0.02)
            await asyncio.sleep(0.3)
            relay.close()
            for t in forged_tokens:
                t.undeclare()
            assert not set(refused.values()) & seen       # the router dropped every one
            assert v2x_key(run, "alive", 11) not in tokens and v2x_key(run, "alive", 7) in tokens
        finally:
            bus.close()
            spy.close()
    asyncio.run(attack())
    out, err = world.communicate(timeout=240)
    for a in agents:
        assert a.wait(timeout=30) == 0
    assert world.returncode == 0, err[-2000:]
    doc = json.loads(out)
    rej = doc["runtime"]["rejected"]
    for reason in ("sender-not-certified", "bad-signature", "bad-certificate", "wrong-run",
                   "unsigned", "not-hosted", "not-the-world", "tick-ahead"):
        assert rej.get(reason, 0) > 0, rej
    assert rej.get("replay", 0) + rej.get("stale-seq", 0) > 0, rej
    # the flood (not an envelope: "unsigned") reached the one process that does not host
    # vehicle 3 at the router's rate
    # (a flood 1.5 times what the rate limit may let through, so that the limit shows: without
    # it, every flooded message would be counted, 50 % above the bound. 10,000+ are sent on a
    # quiet machine, 9,400 with a training run and a second test suite beside it; the bound is
    # 4,500, so 6,750 are needed)
    let_through = access.MAX_KEY_RATE_HZ * FLOOD_S * 1.5
    assert sent["flood"] >= 1.5 * let_through, sent
    assert rej["unsigned"] <= let_through, (sent, rej)
    assert doc["runtime"]["security"] == "ecdsa-p256"
    assert doc["runtime"]["access"] == "zenoh-usrpwd-acl"
    assert all(e["collisions"] == 0 for e in doc["episodes"])
    assert doc["runtime"]["dead_vehicle_ticks"] == 0 and doc["runtime"]["transport_faults"] == 0
    ref = json.loads(_run(["simulate", "--seed", "3", "--episodes", "4", "--shield", "mass",
                           "--policy", "best", "--json"]).stdout)
    assert [e["digest"] for e in doc["episodes"]] == [e["digest"] for e in ref["episodes"]]


def test_run_is_secure_by_default_and_says_so():
    p = _run(["run", "--seed", "4", "--processes", "2", "--policy", "random", "--json"])
    assert p.returncode == 0, p.stderr[-2000:]
    on = json.loads(p.stdout)
    off = json.loads(_run(["run", "--seed", "4", "--processes", "2", "--policy", "random",
                           "--insecure", "--json"]).stdout)
    assert on["runtime"]["security"] == "ecdsa-p256" and off["runtime"]["security"] == "off"
    assert on["episodes"][0]["digest"] == off["episodes"][0]["digest"]


def test_bad_key_material_is_one_line_exit_2(tmp_path):
    keys = tmp_path / "k"
    assert _run(["keys", "create", "--out", str(keys), "--run", "r", "--vehicles", "0-1"]).returncode == 0
    expired = tmp_path / "old"
    from v2x_mass import security     # the CLI refuses a validity <= 0: issue expired ones here
    security.write_keys(expired, "r", [0], validity_s=-30.0)
    p = _run(["keys", "create", "--out", str(tmp_path / "x"), "--run", "r", "--vehicles", "0",
              "--validity", "-30"])
    assert p.returncode == 2 and "positive number of seconds" in p.stderr
    (tmp_path / "corrupt").mkdir()
    for f in ("authority.pub", "vehicle-0.key", "vehicle-0.cert"):
        (tmp_path / "corrupt" / f).write_bytes((keys / f).read_bytes()[:20])
    cases = [(tmp_path / "missing", "not found"), (tmp_path / "corrupt", "corrupt"),
             (expired, "expired")]
    for folder, needle in cases:
        p = _run(["spawn", "--run", "r", "--connect", "tcp/127.0.0.1:9", "--vehicles", "0",
                  "--keys", str(folder)], timeout=60)
        assert p.returncode == 2 and needle in p.stderr and p.stderr.count("\n") == 1, p.stderr
    p = _run(["keys", "inspect", str(keys / "vehicle-1.cert"), "--json"])
    assert json.loads(p.stdout)[0]["vehicle"] == 1


def test_verifier_unit_rejections():
    auth, k = security.new_key(), security.new_key()
    cert = security.issue(auth, "r", 2, k)
    signer = security.Signer("r", k, cert)
    v = security.Verifier("r", auth.public_key())
    assert v.unwrap(signer.wrap(0, b"hello"), 0) == (2, b"hello")
    with pytest.raises(security.RejectedMessage, match="replay"):
        v.unwrap(signer.wrap(0, b"hello"), 1)
    with pytest.raises(security.RejectedMessage, match="expired"):
        v.unwrap(signer.wrap(0, b"hello"), 0, now=time.time() + 10 * 24 * 3600)


def test_bad_world_messages_are_rejected_whoever_sends_them(tmp_path):
    """On an open router (`--insecure`: anyone may publish anywhere) the contents are still
    checked: a sensing on an unknown lane or from a billion ticks ahead, an episode start with
    a fault spec nobody can parse, a command outside the actuators' limits or for a tick far
    ahead, a report with negative counters are rejected and counted; no agent exits, the
    digests equal the unattacked run's."""
    run, port = "bad", _free_port()
    ep = f"tcp/127.0.0.1:{port}"
    world = subprocess.Popen(CLI + ["world", "--run", run, "--listen", ep, "--vehicles", "0-10",
                                    "--seed", "5", "--episodes", "3", "--insecure", "--json"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.5)
    agents = [subprocess.Popen(CLI + ["spawn", "--run", run, "--connect", ep, "--vehicles", g,
                                      "--insecure"]) for g in ("0-4", "5-10")]
    me = m.Observed(id=0, x=10.0, y=0.0, heading=0.0, speed=20.0, course=0.0, lane=1)
    forged = {
        "world/sense/0": [
            None,                                    # lane 10**5: encoded by hand below
            *(m.encode(m.SenseBatch(tick=10**9, episode=e, vehicles=[me],
                                    senses=[m.Sensed(0, 0, [])])) for e in range(3)),
        ],
        "world/control": [m.encode(m.EpisodeStart(run=run, episode=1, seed=1, cavs=[0],
                                                  policy="rule", config={
                                                      "faults": {"base": {"drop": 7.0}}}))],
        "world/command/0": [m.encode(m.CommandBatch(sender=0, tick=10**6, commands=[
            m.Command(sender=0, tick=10**6, accel=1.0, steering=0.0)]))],
        "world/report/0": [m.encode(m.Report(sender=0, episode=0, vehicles=[0],
                                             rejected={"unsigned": -993353}, channel={},
                                             fallbacks={}, transport_faults=0))],
    }
    # a command outside the actuators' limits, and a sensing on lane 10**5 (encoded by hand: the
    # message types would not let us build them)
    import msgspec
    raw = msgspec.msgpack.Encoder()
    forged["world/command/0"].append(raw.encode({
        "kind": "command_batch", "v": m.SCHEMA_VERSION, "sender": 0, "tick": 1, "commands": [
            {"kind": "command", "v": m.SCHEMA_VERSION, "sender": 0, "tick": 1, "accel": 1e300,
             "steering": 0.0}]}))
    forged["world/sense/0"][0] = raw.encode({
        "kind": "sense_batch", "v": m.SCHEMA_VERSION, "tick": 1,
        "vehicles": [[0, 10.0, 0.0, 0.0, 20.0, 0.0, 10**5]], "senses": [[0, 0, []]]})

    async def attack():
        from v2x_mass.transport import ZenohBus
        bus = ZenohBus(connect=[ep], mode="client")
        seen = []
        bus.subscribe(v2v_key(run, 3, "state"), lambda k, p: seen.append(p))
        try:
            deadline = time.monotonic() + 60.0
            while len(seen) < 5 and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
            assert seen, "no traffic"
            for _ in range(5):
                for key, payloads in forged.items():
                    for p in payloads:
                        bus.publish(v2x_key(run, *key.split("/")), p)
                await asyncio.sleep(0.05)
        finally:
            bus.close()
    asyncio.run(attack())
    out, err = world.communicate(timeout=240)
    for a in agents:
        assert a.wait(timeout=30) == 0
    assert world.returncode == 3 and "rejected messages" in err, err[-2000:]
    doc = json.loads(out)
    assert doc["runtime"]["degraded"]
    rej = doc["runtime"]["rejected"]
    for reason in ("range", "tick-ahead", "bad-episode"):
        assert rej.get(reason, 0) > 0, rej
    assert all(v >= 0 for v in rej.values()), rej
    assert doc["runtime"]["access"] == "off"
    ref = json.loads(_run(["simulate", "--seed", "5", "--episodes", "3", "--shield", "mass",
                           "--policy", "best", "--json"]).stdout)
    assert [e["digest"] for e in doc["episodes"]] == [e["digest"] for e in ref["episodes"]]


def test_cheap_checks_come_before_the_signature_and_bad_certificates_are_remembered():
    """A message outside the tick window or of another episode is rejected as a replay without
    its (here forged) signature being checked; a rejected certificate is not verified again;
    signatures are checked on demand (when a wait names the message), never skipped for what
    reaches `v2v`."""
    from v2x_mass.mailbox import Mailbox
    auth, k = security.new_key(), security.new_key()
    signer = security.Signer("r", k, security.issue(auth, "r", 2, k))
    mail = Mailbox("r", frozenset({0}), security.Verifier("r", auth.public_key()))
    mail.episode, mail.tick = 0, 50
    old = m.encode(m.State(sender=2, tick=10, seq=1, send_time=0.6, x=1.0, y=0.0, heading=0.0,
                           speed=20.0, course=0.0, lane=1, hl_action=1, target_lane=1))
    env = security._dec_signed.decode(signer.wrap(0, old))
    forged = security._enc.encode(security.Signed(env.cert, 0, env.payload, b"\x00" * 64))
    mail.on_bus(v2v_key("r", 2, "state", 0), forged)
    assert mail.rejected == {"replay": 1}
    mail.on_bus(v2v_key("r", 2, "state", 0), signer.wrap(3, old))        # another episode
    assert mail.rejected == {"replay": 2}
    rogue = security.new_key()
    bad_cert = security.issue(rogue, "r", 2, k)                       # not the run's authority
    fresh = m.encode(m.State(sender=2, tick=50, seq=2, send_time=3.3, x=1.0, y=0.0, heading=0.0,
                             speed=20.0, course=0.0, lane=1, hl_action=1, target_lane=1))
    mail.on_bus(v2v_key("r", 2, "state", 0), security.Signer("r", k, bad_cert).wrap(0, fresh))
    mail.on_bus(v2v_key("r", 2, "state", 0), signer.wrap(0, fresh))       # the real one
    # verify on demand: nothing is checked, and nothing reaches v2v, until a wait names the key
    assert mail.rejected == {"replay": 2} and ("state", 2, 50) not in mail.v2v
    assert asyncio.run(mail.wait_messages([("state", 2, 50)], 0.1))
    assert mail.rejected["bad-certificate"] == 1 and bad_cert in mail.verifier._bad
    assert mail.v2v[("state", 2, 50)] == m.decode(fresh)
    # a named key is verified as it arrives; a message from far ahead is not kept at all
    nxt = m.encode(m.State(sender=2, tick=51, seq=3, send_time=3.4, x=1.0, y=0.0, heading=0.0,
                           speed=20.0, course=0.0, lane=1, hl_action=1, target_lane=1))
    mail._claim(("state", 2, 51))
    forged = security._dec_signed.decode(signer.wrap(0, nxt))
    mail.on_bus(v2v_key("r", 2, "state", 0), security._enc.encode(
        security.Signed(forged.cert, 0, forged.payload, b"\x00" * 64)))
    assert mail.rejected["bad-signature"] == 1 and ("state", 2, 51) not in mail.v2v
    far = m.encode(m.State(sender=2, tick=10**6, seq=4, send_time=4.0, x=1.0, y=0.0,
                           heading=0.0, speed=20.0, course=0.0, lane=1, hl_action=1,
                           target_lane=1))
    mail.on_bus(v2v_key("r", 2, "state", 0), signer.wrap(0, far))
    assert mail.rejected["tick-ahead"] == 1 and not mail._held
    # more than MAX_HELD unverified messages for one key: the rest are verified on arrival
    from v2x_mass.mailbox import MAX_HELD
    bundle = m.ParentInputs(
        safe_input=m.SafeInput(x=0.0, y=0.0, sender=2, tick=52, seq=9, send_time=1.0, accel=1.0,
                               next_speed=20.0, steering=0.0),
        gparam=m.GParam(x=0.0, y=0.0, sender=2, tick=52, seq=10, send_time=1.0, g=1.0))
    bad = security._dec_signed.decode(signer.wrap(0, m.encode(bundle)))
    for _ in range(MAX_HELD + 3):
        mail.on_bus(v2v_key("r", 2, m.BUNDLE, 0), security._enc.encode(
            security.Signed(bad.cert, 0, bad.payload, b"\x00" * 64)))
    assert len(mail._held[(m.BUNDLE, 2, 52)]) == MAX_HELD
    assert mail.rejected["bad-signature"] == 1 + 3
    # a wait for the parent's GParam claims its bundle: the held forgeries fail, the real one
    # (verified as it arrives) hands the core both messages
    real = signer.wrap(0, m.encode(bundle))
    assert not asyncio.run(mail.wait_messages([("gparam", 2, 52)], 0.05))
    assert mail.rejected["bad-signature"] == 1 + 3 + MAX_HELD
    mail.on_bus(v2v_key("r", 2, m.BUNDLE, 0), real)
    assert mail.v2v[("safe_input", 2, 52)] == bundle.safe_input
    assert mail.v2v[("gparam", 2, 52)] == bundle.gparam
