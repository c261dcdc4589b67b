"""`v2x-mass run | spawn | world`: the distributed runtime from the command line.

`run` starts the world in this process and one agent process per CAV (or K CAVs per process;
forked from a launcher that imported the agents' modules once: `AgentProc`), all on loopback
Zenoh, runs the episodes in lockstep and prints the same document as
`simulate` plus the runtime's counters. `spawn` starts only agents and `world` only the world,
against given endpoints, so that one run can span hosts.
"""

from __future__ import annotations

import asyncio
import json
import os
import socket
import subprocess
import sys
import time
from pathlib import Path

from v2x_mass.simulator.metrics import summarise
from v2x_mass import keyspace
from v2x_mass.errors import UserError
from v2x_mass.tools.exits import run_async


PROFILE_ENV = "V2X_MASS_PROFILE"   # a folder: each agent process writes agent-<first>.prof there


class StartError(UserError, RuntimeError):
    """The agents of a run did not come up."""


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def groups_of(vehicles: list[int], processes: int | None, per_process: int | None) -> list[list[int]]:
    """The agent processes' vehicles: contiguous blocks of ids (on a corridor ids run zone by
    zone, so a process holds a stretch of road and listens to few cells), as even as possible."""
    if per_process:
        return [vehicles[i:i + per_process] for i in range(0, len(vehicles), per_process)]
    n = processes or len(vehicles)
    n = max(1, min(n, len(vehicles)))
    base, extra = divmod(len(vehicles), n)          # the first `extra` blocks one larger
    starts = [k * base + min(k, extra) for k in range(n + 1)]
    return [vehicles[starts[k]:starts[k + 1]] for k in range(n)]


def max_cavs(config, seeds: list[int]) -> int:
    from v2x_mass.simulator.scenario import generate
    return max(sum(s.is_cav for s in generate(config.traffic, seed, config.mixed)) for seed in seeds)


async def world_main(config, policy: str, seeds: list[int], run_id: str, listen: list[str],
                     connect: list[str], vehicles: list[int], timeout_s: float,
                     start_agents=None, progress=None, realtime: bool = False,
                     record: str | None = None, tick_progress=None,
                     live: tuple[str, int] | None = None, access=None,
                     keys: str | None = None, per_tick: bool = False) -> dict:
    """`live`: (host, port) of a Foxglove WebSocket server showing the run (`tools.live`);
    `access` (`v2x_mass.access.Access`): the run's identities and rules, enforced by the world's
    router (None: an open router, `--insecure`); `keys`: the run's key folder, for the signed
    world links (default: the access rules' folder; None without access rules: unsigned);
    `per_tick`: the runtime's document carries every tick's latency (`tick_latency_ms`, in
    order; lockstep without faults: one per tick of the episodes)."""
    from v2x_mass.simulator.world_process import WorldServer
    from v2x_mass.access import RECORDER, load_identity
    from v2x_mass.transport import ZenohBus

    if access is not None:
        access = access.on(listen)
    bus = ZenohBus(listen=listen, connect=connect, mode="router", access=access,
                   identity=access.router_identity() if access and connect else None)
    procs = []
    rec_bus = recorder = view = None
    try:
        if live:
            from v2x_mass.tools.live import LiveView
            view = LiveView(*live)
            print(f"live: Foxglove, Open connection, ws://{live[0]}:{view.port}",
                  file=sys.stderr, flush=True)
        if record:
            from v2x_mass.config import to_json as config_json
            from v2x_mass.tools.record import Recorder
            recorder = Recorder(record, {
                "run": run_id, "seeds": json.dumps(seeds), "shield": config.shield,
                "faults": config.faults.text, "sensing_range": config.sensing_range,
                "profile": config.profile, "insider": config.insider_text,
                "traffic": config.traffic, "policy": policy,
                "mode": "realtime" if realtime else "lockstep",
                "config": config_json(config)})
        taps = [t.on_sample for t in (recorder, view) if t is not None]
        if taps:
            rec_bus = ZenohBus(connect=listen, mode="client", identity=None if access is None
                               else load_identity(access.folder, RECORDER))
            rec_bus.subscribe(keyspace.everything(run_id),
                              lambda key, payload: [tap(key, payload) for tap in taps])
        if keys is None and access is not None:
            keys = access.folder
        server = WorldServer(bus, run_id, config, policy, timeout_s, realtime, access, keys)

        def on_tick():
            if tick_progress is not None:
                tick_progress()
            if view is not None:
                view.on_tick(server.current)
        server.on_tick = on_tick
        if start_agents is not None:
            procs = start_agents()
        if not await server.wait_for_agents(vehicles, 60.0):
            missing = [v for v in vehicles if v not in server.alive]
            raise StartError(f"agents for vehicles {missing} did not come up within 60 s")
        t0 = time.perf_counter()
        episodes = []
        for k, seed in enumerate(seeds):
            episodes.append(await server.episode(k, seed))
            if progress is not None:
                progress()
        wall = time.perf_counter() - t0
        server.shutdown()
        doc = {"episodes": [e.to_dict() for e in episodes], "summary": summarise(episodes),
               "profile": config.profile, "promise_offered": config.promise_offered,
               "runtime": {"mode": "realtime" if realtime else "lockstep", "run": run_id, "agents": len(vehicles),
                           "processes": len(procs) if procs else None,
                           "wall_s": wall, "faults": config.faults.text,
                           **server.runtime_summary(list(range(len(seeds))))}}
        if per_tick:
            doc["runtime"]["tick_latency_ms"] = list(server.tick_latency_ms)
        await asyncio.sleep(0.3 if recorder else 0.05)     # let the last samples arrive
        if recorder is not None:
            doc["runtime"]["recorded_messages"] = recorder.count
            recorder.close()              # (again in `finally`: a no-op then)
            doc["runtime"]["recording_error"] = recorder.error
        if procs:
            codes = _reap(procs)
            doc["runtime"]["agent_exits"] = {
                ",".join(map(str, p.vehicles)): c for p, c in zip(procs, codes) if c != 0}
            procs = []
        return doc
    finally:
        _reap(procs)
        if rec_bus is not None:
            rec_bus.close()
        if recorder is not None:
            recorder.close()
        if view is not None:
            view.close()
        bus.close()


def local_run(config, policy: str, seeds: list[int], processes: int | None = None,
              per_process: int | None = None, *, timeout_s: float = 10.0, secure: bool = True,
              realtime: bool = False, record: str | None = None, progress=None,
              tick_progress=None, live: tuple[str, int] | None = None,
              access_control: bool = True, per_tick: bool = False, routers: int = 0,
              router_topology: str = "star") -> dict:
    """A distributed run on this host: the world here, the agents in processes of their own
    (`groups_of`), on a fresh loopback endpoint; with `secure`, V2V signed with fresh keys of
    this run (removed afterwards) and the world's router admitting only the run's identities
    (`v2x_mass.access`; `access_control=False`: an open router, signatures only, for measuring
    what the access rules cost; `per_tick`: as `world_main`; `routers`: that many relay routers,
    each serving a stretch of the road — the agent processes in contiguous blocks of vehicles,
    so along the corridor — connected as `router_topology` says: `spawn_routers`). Returns
    the run document (`runtime.processes`, `runtime.routers` included)."""
    import shutil
    import tempfile

    from v2x_mass import access as acc

    vehicles = list(range(max_cavs(config, seeds)))
    groups = groups_of(vehicles, processes, per_process)
    run_id = os.urandom(4).hex()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    keys = access = None
    if secure:
        from v2x_mass import security
        keys = tempfile.mkdtemp(prefix="v2x-mass-keys-")
        security.write_keys(Path(keys), run_id, vehicles)
        if access_control:
            acc.write_access(Path(keys), run_id, groups)
            access = acc.load_access(Path(keys), run_id)
    relays: list = []

    def start():
        ends = [endpoint] * len(groups)
        if routers:
            eps = [f"tcp/127.0.0.1:{free_port()}" for _ in range(routers)]
            relays.extend(spawn_routers(eps, endpoint, access.folder if access else None,
                                        router_topology))
            ends = [eps[k * routers // len(groups)] for k in range(len(groups))]
        return spawn_agents(run_id, ends, groups, timeout_s, keys)
    try:
        doc = run_async(world_main(
            config, policy, seeds, run_id, [endpoint], [], vehicles, timeout_s,
            start_agents=start, progress=progress, realtime=realtime, record=record,
            tick_progress=tick_progress, live=live, access=access, keys=keys,
            per_tick=per_tick))
    finally:
        for p in relays:
            p.terminate()
        for p in relays:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        if keys:
            shutil.rmtree(keys, ignore_errors=True)
    doc["runtime"]["processes"] = len(groups)
    doc["runtime"]["routers"] = 1 + routers
    return doc


ROUTER_TOPOLOGIES = ("star", "line")


def spawn_routers(endpoints: list[str], world: str, keys: str | None,
                  topology: str = "star") -> list:
    """Relay routers listening on `endpoints`. "star": each connected to the world's router
    (every stretch one router hop from the world, two from any other stretch); "line": each
    connected to the previous stretch's (the first to the world's: neighbouring stretches one
    hop apart, the far end k hops from the world). A graph with cycles (a line whose relays
    also connect to the world) lost States in our runs, so neither has one."""
    if topology not in ROUTER_TOPOLOGIES:
        raise ValueError(f"unknown router topology {topology!r}; choose "
                         f"{' or '.join(ROUTER_TOPOLOGIES)}")
    procs = []
    for k, ep in enumerate(endpoints):
        connect = [endpoints[k - 1]] if k and topology == "line" else [world]
        args = [sys.executable, "-m", "v2x_mass.tools.cli", "router", "--listen", ep]
        for c in connect:
            args += ["--connect", c]
        args += ["--keys", keys] if keys else ["--insecure"]
        procs.append(subprocess.Popen(args, stdin=subprocess.DEVNULL, start_new_session=True))
        if topology == "line":        # the next relay connects to this one: let it listen first
            _wait_listening(ep, procs[-1])
    return procs


def _wait_listening(endpoint: str, proc, timeout_s: float = 30.0) -> None:
    """Until something accepts TCP connections at `endpoint` (tcp/ or tls/ HOST:PORT), or the
    process died, or `timeout_s` passed (then the relay's own retries take over)."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            with socket.create_connection((host, int(port)), timeout=0.5):
                return
        except OSError:
            time.sleep(0.1)


def _reap(procs) -> list[int]:
    """Wait for the agent processes (they stop at the world's Shutdown); when the world stops on
    an error or an interrupt, end them first (they run in their own sessions: a terminal's
    Ctrl-C reaches the world only, which says "interrupted" once)."""
    if sys.exc_info()[0] is not None:
        for p in procs:
            if p.poll() is None:
                p.terminate()
    deadline = time.monotonic() + 10.0
    codes = []
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()
        codes.append(p.returncode)
    return codes


# what an agent process imports (torch never): imported once by the launcher. Not tools.cli:
# a forked process first runs its parent's main module again as `__mp_main__` (multiprocessing's
# rule), and for `python -m tools.cli` runpy warns when that module is already imported
AGENT_MODULES = ("v2x_mass.agent", "v2x_mass.access", "v2x_mass.security", "v2x_mass.policy",
                 "v2x_mass.transport", "zenoh")


def _launcher():
    """multiprocessing's fork server, its Python having imported `AGENT_MODULES` once: an agent
    process is forked from it with its imports done (a fresh `python -m tools.cli spawn`
    spends 0.3 s of CPU importing them; ten of them 1.5 s of a 2-core machine). The fork
    server is single-threaded Python that has opened no Zenoh session; every agent opens its
    own after the fork. As with any multiprocessing start method but fork, a script that
    starts a run (`local_run`) must guard its top level with `if __name__ == "__main__":`."""
    import multiprocessing as mp
    ctx = mp.get_context("forkserver")
    ctx.set_forkserver_preload(list(AGENT_MODULES))
    return ctx


def agent_process(run_id: str, vehicles: list[int], connect: list[str], timeout_s: float,
                  keys: str | None = None) -> int:
    """One agent process's work (`v2x-mass spawn`): its keys checked in one line before any
    session opens, then its vehicles driven until the world shuts down; 0."""
    if keys:
        from v2x_mass import access, security
        security.load_authority_public(Path(keys) / "authority.pub")
        for v in vehicles:
            security.load_signer(Path(keys), run_id, v)
        if (Path(keys) / access.ACCESS_FILE).is_file():   # else: signing keys only
            access.load_identity(Path(keys), access.agent_name(vehicles))
    run_async(agents_main(run_id, vehicles, [], connect, timeout_s, keys))
    return 0


def _forked_agent(job: tuple, env: dict, cwd: str) -> None:
    """In the forked agent process: `agent_process(*job)` as `v2x-mass spawn` would run it, in
    a session of its own (a terminal's Ctrl-C reaches the world only), with the parent's
    environment and folder of the moment it was started; its exit code is spawn's."""
    from v2x_mass.tools.exits import guarded
    os.setsid()
    os.chdir(cwd)
    os.environ.clear()
    os.environ.update(env)
    sys.exit(guarded(lambda: agent_process(*job), announce_signals=False))


class AgentProc:
    """An agent process forked from the launcher, with the part of `subprocess.Popen` that
    the run uses (poll, wait, terminate, kill, returncode: negative for a signal)."""

    def __init__(self, job: tuple, vehicles: list[int]):
        """`job`: `agent_process`'s arguments."""
        self.vehicles = list(vehicles)        # for the run's report of agents that died
        self._p = _launcher().Process(target=_forked_agent,
                                      args=(job, dict(os.environ), os.getcwd()))
        self._p.start()
        self.pid = self._p.pid

    @property
    def returncode(self) -> int | None:
        return self._p.exitcode

    def poll(self) -> int | None:
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        self._p.join(timeout)
        if self._p.exitcode is None:
            raise subprocess.TimeoutExpired(f"agent of vehicles {self.vehicles}", timeout)
        return self._p.exitcode

    def terminate(self) -> None:
        self._p.terminate()

    def kill(self) -> None:
        self._p.kill()


def spawn_agents(run_id: str, connect, groups: list[list[int]], timeout_s: float,
                 keys: str | None = None) -> list:
    """One agent process per group (forked from the launcher), connected to `connect` (an
    endpoint, or one per group)."""
    ends = [connect] * len(groups) if isinstance(connect, str) else list(connect)
    return [AgentProc((run_id, list(g), [end], timeout_s, keys), g)
            for g, end in zip(groups, ends)]


async def agents_main(run_id: str, vehicles: list[int], listen: list[str], connect: list[str],
                      timeout_s: float, keys: str | None = None) -> None:
    """The agents of `vehicles` in this process; with `keys`, under the identity of their group
    (`access.agent_name`) and with signed V2V."""
    from pathlib import Path

    from v2x_mass.access import ACCESS_FILE, agent_name, load_identity
    from v2x_mass.agent import AgentProcess
    from v2x_mass.transport import ZenohBus

    # a keys folder without identities (signing keys only) logs in to an open router
    identity = (load_identity(keys, agent_name(vehicles))
                if keys and (Path(keys) / ACCESS_FILE).is_file() else None)
    profile_dir = os.environ.get(PROFILE_ENV)
    profiler = None
    if profile_dir:
        import cProfile
        # the loop thread's own CPU time: on a machine with more processes than cores, wall
        # time would count the waits for a core as work
        profiler = cProfile.Profile(time.thread_time)
        profiler.enable()
    bus = await ZenohBus.open(listen=listen, connect=connect, mode="client", identity=identity)
    try:
        agent = AgentProcess(bus, run_id, vehicles, timeout_s, keys)
        await agent.serve()
    finally:
        bus.close()
        if profiler is not None:
            profiler.disable()
            profiler.dump_stats(os.path.join(profile_dir, f"agent-{vehicles[0]}.prof"))


async def router_main(listen: list[str], connect: list[str], access=None) -> None:
    """A Zenoh router (one per host) until SIGINT/SIGTERM; with `access`, it presents the relay
    router's identity to the routers it connects to and enforces the run's rules on its own
    clients."""
    import signal

    from v2x_mass.transport import ZenohBus

    if access is not None:
        access = access.on(listen, connect)
    bus = ZenohBus(listen=listen, connect=connect, mode="router", access=access,
                   identity=access.router_identity() if access else None)
    print(f"router: listening on {', '.join(listen) or 'nothing'}"
          + (f", connected to {', '.join(connect)}" if connect else "")
          + ("" if access else " (open: --insecure)") + "; Ctrl-C stops it",
          file=sys.stderr, flush=True)
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    try:
        await stop.wait()
    finally:
        bus.close()


async def record_main(run_id: str, connect: list[str], path: str, identity=None) -> int:
    """A standalone recorder until the world says Shutdown (or SIGINT/SIGTERM); `identity`:
    the run's read-only recorder identity (None: an open router)."""
    import signal

    from v2x_mass.tools.record import Recorder, classify
    from v2x_mass.transport import ZenohBus

    # before any file is written
    bus = await ZenohBus.open(connect=connect, mode="client", identity=identity)
    recorder = Recorder(path, {"run": run_id})
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)

    def on_sample(key, payload):
        recorder.on_sample(key, payload)
        if key.endswith("/world/control") and classify(payload)[0] == "shutdown":
            loop.call_later(1.0, stop.set)     # what is still in flight comes in
    bus.subscribe(keyspace.everything(run_id), on_sample)
    try:
        while not stop.is_set() and recorder.error is None:     # a full disk ends it too
            try:
                await asyncio.wait_for(stop.wait(), 0.5)
            except asyncio.TimeoutError:
                pass
    finally:
        bus.close()
        recorder.close()
    if recorder.error is not None:
        from v2x_mass.tools.record import RecordingError
        raise RecordingError(f"the recording stopped: {recorder.error} (the file is "
                             f"incomplete)")
    return recorder.count


async def replay_main(records, listen: list[str], connect: list[str], rate: float,
                      t_from: int | None, t_to: int | None, only: str | None) -> int:
    """Re-publish recorded samples (exact bytes) onto Zenoh, paced by log time / rate."""
    import time

    from v2x_mass.tools.record import classify
    from v2x_mass.transport import ZenohBus

    bus = ZenohBus(listen=listen, connect=connect, mode="router" if listen else "client")
    sent = 0
    try:
        await asyncio.sleep(2.0)           # let subscribers connect
        t0_log = t0_wall = None
        window = t_from is not None or t_to is not None
        for key, kind, log_ns, data in records:
            tick = classify(data)[2] if window else None     # decode only to filter by tick
            if tick is not None and ((t_from is not None and tick < t_from)
                                     or (t_to is not None and tick > t_to)):
                continue
            if only and only != kind and keyspace.area(key) != only:
                continue
            if t0_log is None:
                t0_log, t0_wall = log_ns, time.perf_counter()
            if rate > 0:
                due = t0_wall + (log_ns - t0_log) / 1e9 / rate
                delay = due - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
            bus.publish(key, data)
            sent += 1
        await asyncio.sleep(1.0)           # let the router deliver its backlog before closing
    finally:
        bus.close()
    return sent


def degradations(rt: dict) -> list[str]:
    """What made a distributed run degraded, in words: anything the runtime had to work around
    (the shield's own fallbacks are not: they are the promise at work)."""
    out = [f"{rt[key]} {what}" for key, (what, _) in RUNTIME_COUNTERS.items() if rt.get(key)]
    bad = {k: n for k, n in rt.get("rejected", {}).items() if k not in STALE_REASONS}
    if bad:
        out.append(f"{sum(bad.values())} rejected messages ("
                   + ", ".join(f"{k} {n}" for k, n in sorted(bad.items())) + ")")
    mis = rt.get("misbehaviour", {})
    if mis:
        out.append(f"{sum(mis.values())} misbehaviour reports ("
                   + ", ".join(f"{k} {n}" for k, n in mis.items()) + ")")
    if rt.get("recording_error"):
        out.append(f"the recording stopped ({rt['recording_error']}; the file is incomplete)")
    for group, code in sorted(rt.get("agent_exits", {}).items()):
        out.append(f"the agent process of vehicles {group} exited with {code}")
    return out


# the runtime's counters of what it had to work around: (in a degraded-run line, in the run
# problems' line)
RUNTIME_COUNTERS = {
    "dead_vehicle_ticks": ("vehicle-ticks without a command",
                           "vehicle-ticks without a command (braked in lane)"),
    "late_commands": ("late commands", "commands past the tick deadline (the vehicle braked)"),
    "transport_faults": ("transport faults", "waits past their timeout (a message never came)"),
    "overruns": ("late tick starts", "real-time ticks that started late"),
}

# rejections of messages that are merely old (a replay, or an authentic one that came late):
# counted, dropped, harmless, and no degradation by themselves
STALE_REASONS = frozenset({"replay", "stale-seq"})
