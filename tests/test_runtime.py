"""The distributed runtime: real processes over real Zenoh on loopback, no mocks."""

import asyncio
import json
import math
import os
import signal
import socket
import subprocess
import sys
import time

import msgspec
import psutil
import pytest

from v2x_mass import keyspace
from v2x_mass import messages as m

pytestmark = pytest.mark.slow     # real processes or long runs: the full tier only

CLI = [sys.executable, "-m", "v2x_mass.tools.cli"]
FAULTS = "drop=0.3,latency=uniform:5ms:40ms,jitter=5ms,safe_input:ge=0.1:0.4"


def _json(args, timeout=600):
    p = subprocess.run(CLI + args + ["--json"], capture_output=True, text=True, timeout=timeout)
    assert p.returncode == 0, p.stderr[-2000:]
    return json.loads(p.stdout)


def _children_gone(before: set[int]) -> bool:
    me = psutil.Process()
    return not [c for c in me.children(recursive=True) if c.pid not in before]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# (faults, sensing range): a perfect channel with sensing on, and V2V-only awareness under loss
# (the policy then sees only what its CAV heard)
AWARENESS = [("", "180"), (FAULTS, "0")]
SEEDS_20 = ["--episodes", "20", "--seed", "100", "--shield", "mass", "--policy", "marl-mass"]


@pytest.fixture(scope="module")
def simulated_20():
    """simulate's digests of the 20 seeds, per awareness setting."""
    return {(f, r): [e["digest"] for e in _json(["simulate"] + SEEDS_20 + ["--faults", f,
                                                 "--sensing-range", r])["episodes"]]
            for f, r in AWARENESS}


@pytest.mark.parametrize("faults,sensing", AWARENESS)
def test_run_in_one_process_equals_simulate_over_20_seeds(faults, sensing, simulated_20):
    dist = _json(["run", "--processes", "1"] + SEEDS_20 + ["--faults", faults,
                                                           "--sensing-range", sensing])
    assert [e["digest"] for e in dist["episodes"]] == simulated_20[(faults, sensing)]
    rt = dist["runtime"]
    assert rt["transport_faults"] == 0 and rt["dead_vehicle_ticks"] == 0
    if faults:
        assert rt["channel"]["lost"] > 0 and rt["channel"]["late"] > 0


@pytest.mark.parametrize("faults,sensing", AWARENESS)
def test_one_process_per_cav_equals_simulate(faults, sensing, simulated_20):
    """The first 3 of the 20 seeds (one process per CAV is ~10x slower per tick on 2 cores;
    the 20-seed figure is in the issue's closing note)."""
    dist = _json(["run", "--agents-per-process", "1"] + SEEDS_20[2:] + [
        "--episodes", "3", "--faults", faults, "--sensing-range", sensing])
    assert [e["digest"] for e in dist["episodes"]] == simulated_20[(faults, sensing)][:3]
    assert dist["runtime"]["processes"] == max(e["n_cavs"] for e in dist["episodes"])


def test_agents_per_process_layout_gives_the_same_digests():
    args = ["--episodes", "4", "--seed", "60", "--shield", "hss", "--policy", "random",
            "--faults", FAULTS]
    dist = _json(["run", "--agents-per-process", "4"] + args)
    local = _json(["simulate"] + args)
    assert [e["digest"] for e in dist["episodes"]] == [e["digest"] for e in local["episodes"]]
    most = max(e["n_cavs"] for e in dist["episodes"])     # the layout hosts the most CAVs
    assert dist["runtime"]["processes"] == math.ceil(most / 4)


@pytest.mark.parametrize("profile", ["paper", "paper:steering=paper-time,stepped-ahead=on"])
def test_the_paper_profile_runs_distributed_with_the_same_digests(profile):
    """The paper-time MASS through real agents (its parents' SafeInput/GParam over Zenoh, under
    loss): the same protocol machine, so the same digests as in-process; with the switches that
    step the world as the authors' env too (the agents' cores and the world process both take
    them from the run's configuration: other digests than the default's)."""
    args = ["--episodes", "2", "--seed", "61", "--shield", "mass", "--policy", "random",
            "--faults", FAULTS]
    dist = _json(["run", "--agents-per-process", "4", "--profile", profile] + args)
    local = _json(["simulate", "--profile", profile] + args)
    assert [e["digest"] for e in dist["episodes"]] == [e["digest"] for e in local["episodes"]]
    assert dist["profile"] == local["profile"] == profile
    if profile != "paper":
        default = _json(["simulate", "--profile", "paper"] + args)
        assert [e["digest"] for e in default["episodes"]] != [e["digest"]
                                                              for e in local["episodes"]]


def test_realtime_mode_gives_the_same_digest_when_nothing_is_late():
    """Wall-clock 15 Hz with wall deadlines: with every agent in one process nothing is late
    on an idle machine, and the run is then the same as in virtual time.

    A shared machine can stall a tick past its 50 ms deadline (CI once saw one tick's 11
    commands late). Such an attempt must say it was degraded, not report success; the test
    takes up to three attempts and needs one with nothing late, whose digest must match."""
    args = ["--seed", "5", "--shield", "mass", "--policy", "random"]
    local = _json(["simulate"] + args)["episodes"][0]["digest"]
    seen = []
    for _ in range(3):
        p = subprocess.run(CLI + ["run", "--mode", "realtime", "--processes", "1", "--json"]
                           + args, capture_output=True, text=True, timeout=600)
        assert p.returncode in (0, 3), p.stderr[-2000:]
        dist = json.loads(p.stdout)
        rt = dist["runtime"]
        assert rt["mode"] == "realtime", rt
        stalled = rt["late_commands"] + rt["dead_vehicle_ticks"] + rt["overruns"]
        late_v2v = rt["channel"].get("late", 0)   # used a tick later, aged: not a degradation
        seen.append((stalled, late_v2v))
        if stalled:                                # a stalled tick: said, with exit 3
            assert p.returncode == 3 and rt["degraded"], (p.returncode, rt)
            assert "degraded run" in p.stderr, p.stderr[-500:]
            continue
        assert p.returncode == 0 and not rt["degraded"], rt
        if late_v2v:                               # another run than virtual time's
            continue
        assert dist["episodes"][0]["digest"] == local
        return
    pytest.fail(f"every real-time attempt had late commands or messages: {seen}")


def test_one_process_per_cav_and_nothing_left_behind():
    before = {c.pid for c in psutil.Process().children(recursive=True)}
    dist = _json(["run", "--seed", "7"])                     # defaults: the best bundled policy
    local = _json(["simulate", "--seed", "7", "--shield", "mass", "--policy", "best"])
    assert dist["episodes"][0]["digest"] == local["episodes"][0]["digest"]
    assert dist["runtime"]["processes"] == dist["episodes"][0]["n_cavs"]
    assert _children_gone(before)
    # what the ticks cost: every agent process reported its CPU time, and all of them with
    # the world's fit in the machine's cores; every State and parent bundle crossed the bus
    cpu, load = dist["runtime"]["cpu"], dist["runtime"]["v2v_load"]
    assert cpu["agents_ms_per_tick"] > 0 and cpu["world_ms_per_tick"] > 0, cpu
    assert 0 < cpu["cores_busy"] <= os.cpu_count() + 0.5, cpu
    n = dist["episodes"][0]["n_cavs"]
    assert cpu["received_per_tick"] == pytest.approx(load["received_per_vehicle_tick"] * n)
    assert cpu["agents_ms_per_vehicle_tick"] * n == pytest.approx(cpu["agents_ms_per_tick"])
    # bundles go only to the processes of possible children (9 States a tick, and ~2.4
    # bundles, not 9): no parent was missed for it; only what a decision may read is verified
    # (~2 States, ~1 bundle, the sensing batch: not every State in reach)
    assert load["received_per_vehicle_tick"] <= 12.0, load
    assert load["parents_not_listened"] == 0, load
    assert 1.0 < load["verified_per_vehicle_tick"] <= 6.0, load
    assert load["states_heard_per_vehicle_tick"] == n - 1, load     # every State in reach came


def _world_and_agents(run, port, vehicles, extra=()):
    world = subprocess.Popen(CLI + ["world", "--run", run, "--listen", f"tcp/127.0.0.1:{port}",
                                    "--vehicles", f"0-{vehicles - 1}", "--seed", "3", "--json",
                                    "--timeout", "3", "--insecure", *extra],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    time.sleep(0.5)
    agents = [subprocess.Popen(CLI + ["spawn", "--run", run, "--connect", f"tcp/127.0.0.1:{port}",
                                      "--vehicles", str(v), "--timeout", "3", "--insecure"],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
              for v in range(vehicles)]
    return world, agents


def _finish(world, agents, timeout=240, code=0):
    """The world's document once every process has ended; `code`: the world's exit code (3: a
    degraded run, said on stderr)."""
    out, err = world.communicate(timeout=timeout)
    for a in agents:
        try:
            a.wait(timeout=20)
        except subprocess.TimeoutExpired:
            a.kill()
            raise AssertionError("an agent did not exit")
    assert world.returncode == code, err[-2000:]
    if code == 3:
        assert "degraded run:" in err and "--allow-degraded" in err, err[-2000:]
    return json.loads(out)


def _await_states(port: int, run: str, vehicles, n: int = 3, timeout_s: float = 60.0):
    """Block until `n` States of each of `vehicles` have crossed the world's router at `port`:
    their agents have joined and the episode is under way (a fixed sleep is not that on a
    loaded machine)."""
    from v2x_mass.transport import ZenohBus

    async def wait():
        bus = ZenohBus(connect=[f"tcp/127.0.0.1:{port}"], mode="client")
        got = {v: 0 for v in vehicles}
        try:
            for v in vehicles:
                bus.subscribe(keyspace.v2v(run, v, "state"),
                              lambda k, p, v=v: got.__setitem__(v, got[v] + 1))
            deadline = time.monotonic() + timeout_s
            while min(got.values()) < n and time.monotonic() < deadline:
                await asyncio.sleep(0.02)
        finally:
            bus.close()
        assert min(got.values()) >= n, f"States per vehicle in {timeout_s} s: {got}"
    asyncio.run(wait())


def test_killed_agent_is_noticed_and_the_episode_completes():
    port = _free_port()
    world, agents = _world_and_agents("killtest", port, 9)   # seed 3: 9 CAVs
    _await_states(port, "killtest", [4])                      # mid-episode
    agents[4].send_signal(signal.SIGKILL)
    doc = _finish(world, agents, code=3)
    ep = doc["episodes"][0]
    assert ep["ticks"] == 300 and ep["collisions"] == 0
    assert doc["runtime"]["dead_vehicle_ticks"] > 0


def test_fuzzed_messages_are_rejected_and_change_nothing():
    port = _free_port()
    run = "fuzztest"
    reference = _json(["simulate", "--seed", "3", "--shield", "mass", "--policy", "best"])[
        "episodes"][0]["digest"]
    world, agents = _world_and_agents(run, port, 9)

    async def fuzz():
        from v2x_mass.transport import ZenohBus
        bus = ZenohBus(connect=[f"tcp/127.0.0.1:{port}"], mode="client")
        try:
            good = m.State(sender=2, tick=5, seq=10**9, send_time=0.3, x=1.0, y=0.0, heading=0.0,
                           speed=20.0, course=0.0, lane=0, hl_action=1, target_lane=0)
            raw = msgspec.msgpack.encode(msgspec.structs.asdict(good) | {"kind": "state"})
            payloads = {
                "garbage": b"\xc1" + bytes(range(39)),     # 0xc1: never valid msgpack
                "truncated": m.encode(good)[:-7],
                "wrong-version": msgspec.msgpack.encode(msgspec.structs.asdict(good)
                                                        | {"kind": "state", "v": 99}),
                "nan": msgspec.msgpack.encode(msgspec.structs.asdict(good)
                                              | {"kind": "state", "x": math.nan}),
                "spoofed": raw,                      # sender 2 published under vehicle 5's key
            }
            for _ in range(40):
                for name, p in payloads.items():
                    k = keyspace.v2v(run, 5 if name == "spoofed" else 2, "state", 0)
                    bus.publish(k, p)
                    bus.publish(keyspace.v2v(run, 3, "safe_input", 0), p)
                bus.publish(keyspace.world(run, "command", 1), b"\xc1" * 30)
                await asyncio.sleep(0.1)
        finally:
            bus.close()
    _await_states(port, run, range(9))  # every receiver has joined: the fuzz lands in the run
    asyncio.run(fuzz())
    doc = _finish(world, agents, code=3)
    rej = doc["runtime"]["rejected"]
    for reason in ("garbage", "version", "range", "sender-mismatch"):
        assert rej.get(reason, 0) > 0, rej
    assert doc["episodes"][0]["digest"] == reference


def test_asyncio_shell_over_the_in_memory_bus_equals_simulate(simulated_20):
    """The same world server and agents, one event loop, the in-memory bus behind the same
    interface: same digests as the in-process runner on the 20 seeds, in both awareness
    settings."""
    from v2x_mass.simulator.runner import EpisodeConfig
    from v2x_mass.simulator.world_process import WorldServer
    from v2x_mass import channel
    from v2x_mass.agent import AgentProcess
    from v2x_mass.transport import InMemoryBus

    for faults, sensing in AWARENESS:
        config = EpisodeConfig(shield="mass", faults=channel.parse(faults),
                               sensing_range=float(sensing))

        async def main():
            bus = InMemoryBus()
            server = WorldServer(bus, "mem", config, "marl-mass", 10.0)
            agents = AgentProcess(bus, "mem", list(range(11)), 10.0)
            serving = asyncio.ensure_future(agents.serve())
            digests = [(await server.episode(k, 100 + k)).digest for k in range(20)]
            server.shutdown()
            await serving
            return digests, server.runtime_summary(list(range(20)))

        digests, summary = asyncio.run(main())
        assert digests == simulated_20[(faults, sensing)]
        assert summary["transport_faults"] == 0 and summary["dead_vehicle_ticks"] == 0
        assert (summary["channel"].get("lost", 0) > 0) == bool(faults)


def _spawned(parent: subprocess.Popen) -> list:
    """The agent processes of a `run`: forked by its launcher (a fork server, the run's child),
    so the run's grandchildren."""
    return [c for c in psutil.Process(parent.pid).children(recursive=True)
            if c.ppid() != parent.pid]


def test_idle_connections_do_not_keep_the_agents_out():
    """An outsider holds 1,000 idle TCP connections open on the world's router port (no
    handshake, ever): a session of the run still opens at once (with Zenoh's defaults, 100
    links in handshake at most and 10 s before an idle one is dropped, it waited 10 s, and a
    steady flood kept the agents out; `transport.zenoh_config`), and the agents join and run
    the episode to its end."""
    from v2x_mass.transport import ZenohBus
    port = _free_port()
    world = subprocess.Popen(CLI + ["world", "--run", "dos", "--listen", f"tcp/127.0.0.1:{port}",
                                    "--vehicles", "0-8", "--seed", "3", "--json", "--timeout",
                                    "3", "--insecure"],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    idle = []
    try:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            try:
                socket.create_connection(("127.0.0.1", port), timeout=1).close()
                break
            except OSError:
                time.sleep(0.2)
        for _ in range(1000):
            idle.append(socket.create_connection(("127.0.0.1", port), timeout=5))
        time.sleep(0.5)                                 # they are all pending at the router

        async def session_s() -> float:
            t0 = time.monotonic()
            bus = await ZenohBus.open(connect=[f"tcp/127.0.0.1:{port}"], mode="client")
            bus.close()
            return time.monotonic() - t0
        opened_s = asyncio.run(session_s())
        assert opened_s < 3.0, f"a session took {opened_s:.1f} s to open"
        agents = [subprocess.Popen(CLI + ["spawn", "--run", "dos", "--connect",
                                          f"tcp/127.0.0.1:{port}", "--vehicles", "0-8",
                                          "--timeout", "3", "--insecure"],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)]
        doc = _finish(world, agents)
        assert doc["summary"]["episodes"] == 1
    finally:
        for c in idle:
            c.close()
        if world.poll() is None:
            world.kill()


def test_ctrl_c_of_a_run_says_so_once():
    """SIGINT (a terminal's Ctrl-C) at start-up and mid-run: exit 130 and one line, whatever
    the agent processes it stops (each said 'terminated'; 1 in 7 an asyncio traceback)."""
    for delay in (1.0, 4.0, 6.0):
        p = subprocess.Popen(CLI + ["run", "--episodes", "2"], stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True,
                             preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        time.sleep(delay)
        p.send_signal(signal.SIGINT)
        _, err = p.communicate(timeout=60)
        said = [ln for ln in err.splitlines() if "run ticks" not in ln]
        assert p.returncode == 130 and said == ["v2x-mass: interrupted"], (delay, said)


def test_failures_are_reported_as_failures():
    """A SIGKILLed agent of `run` makes a degraded run (exit 3, the agent named); SIGTERM of
    `run` is handled like Ctrl-C (exit 143, children reaped, temporary keys removed); the loss of
    the world ends its agents promptly with one line (exit 4)."""
    import glob
    import tempfile
    keys_before = set(glob.glob(f"{tempfile.gettempdir()}/v2x-mass-keys-*"))
    before = {c.pid for c in psutil.Process().children(recursive=True)}
    p = subprocess.Popen(CLI + ["run", "--seed", "3", "--episodes", "2", "--processes", "3",
                                "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                         text=True)
    deadline = time.monotonic() + 60
    while len(_spawned(p)) < 3 and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(3.0)
    _spawned(p)[1].send_signal(signal.SIGKILL)
    out, err = p.communicate(timeout=240)
    assert p.returncode == 3, err[-2000:]
    assert "degraded run:" in err and "exited with -9" in err
    assert -9 in json.loads(out)["runtime"]["agent_exits"].values()

    p = subprocess.Popen(CLI + ["run", "--seed", "3", "--episodes", "5"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while len(_spawned(p)) < 9 and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)
    agents = _spawned(p)
    p.send_signal(signal.SIGTERM)
    _, err = p.communicate(timeout=30)
    assert p.returncode == 143 and err.strip().splitlines()[-1] == "v2x-mass: terminated"
    said = [ln for ln in err.splitlines() if "run ticks" not in ln]
    assert said == ["v2x-mass: terminated"], said      # once: not once per agent process
    assert len(agents) >= 9 and not [a for a in agents if a.is_running()]
    assert _children_gone(before)
    assert set(glob.glob(f"{tempfile.gettempdir()}/v2x-mass-keys-*")) == keys_before

    port = _free_port()
    world, agents = _world_and_agents("lost", port, 9)
    _await_states(port, "lost", range(9))    # every agent has joined, or it could not lose it
    world.send_signal(signal.SIGKILL)
    world.wait(timeout=10)
    t0 = time.monotonic()
    for a in agents:
        assert a.wait(timeout=30) == 4
        lines = a.stderr.read().decode().strip().splitlines()
        assert "lost the world" in lines[-1], lines
    assert time.monotonic() - t0 < 30


def test_a_paused_agent_rejoins_and_the_signed_run_recovers():
    """SIGSTOP an agent process for 2x --timeout (past the Zenoh session lease, 10 s), then
    SIGCONT: the run completes; the vehicles of the paused process brake meanwhile, come back
    at the next episode, and the last episodes' digests equal the in-process ones."""
    p = subprocess.Popen(CLI + ["run", "--seed", "3", "--episodes", "8", "--processes", "3",
                                "--timeout", "6", "--allow-degraded", "--json"],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while len(_spawned(p)) < 3 and time.monotonic() < deadline:
        time.sleep(0.2)
    time.sleep(2.0)
    paused = _spawned(p)[1]
    paused.send_signal(signal.SIGSTOP)
    time.sleep(12.0)
    paused.send_signal(signal.SIGCONT)
    out, err = p.communicate(timeout=400)
    assert p.returncode == 0, err[-2000:]
    doc = json.loads(out)
    assert doc["runtime"]["security"] == "ecdsa-p256"
    assert doc["runtime"]["dead_vehicle_ticks"] > 0 and doc["runtime"]["degraded"]
    assert all(e["collisions"] == 0 and e["min_headway_tick_s"] >= 0.5 for e in doc["episodes"])
    local = _json(["simulate", "--seed", "9", "--episodes", "2", "--shield", "mass", "--policy",
                   "best"])
    assert [e["digest"] for e in doc["episodes"][-2:]] == [e["digest"] for e in local["episodes"]]
