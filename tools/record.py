"""Recording and replay of a run's messages in MCAP (the format of ROS 2 bags and Foxglove).

A recorder is one more Zenoh subscriber on `v2x/<run>/**`. It writes one MCAP channel per key,
the exact wire bytes (message encoding `msgpack`; in a secure run the signed envelope, read
through to the message inside for inspect, verify and diff), a JSON schema per message kind (from the
msgspec Structs), log time = the message's virtual time, and the run's metadata (seeds, fault
spec, policy, shield, versions). Bytes that do not decode are recorded too, on their key, with the
schema `raw`: a recording shows what was on the wire. Chunks are 256 KiB, so a recorder
killed mid-run leaves a file readable up to its last complete chunk.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Union

import msgspec

from v2x_mass import keyspace
from v2x_mass import messages as m
from v2x_mass.dynamics import DT_S
from v2x_mass.observation import PERCEPTION_M
from v2x_mass.security import inner_payload
from v2x_mass.shield import TAU_S
from v2x_mass.errors import UserError

CHUNK_BYTES = 256 * 1024
KINDS = {"state": m.State, "safe_input": m.SafeInput, "gparam": m.GParam,
         m.BUNDLE: m.ParentInputs,
         "sense_batch": m.SenseBatch, "command_batch": m.CommandBatch, "episode_start": m.EpisodeStart,
         "ready": m.Ready, "report": m.Report, "episode_end": m.EpisodeEnd,
         "shutdown": m.Shutdown}


class RecordingError(UserError, ValueError):
    """A recording that cannot be read or verified."""


def versions() -> dict[str, str]:
    from importlib.metadata import version
    out = {"schema_version": str(m.SCHEMA_VERSION)}
    for pkg in ("v2x-mass", "eclipse-zenoh", "msgspec", "mcap"):
        try:
            out[pkg] = version(pkg)
        except Exception:   # noqa: BLE001
            out[pkg] = "unknown"
    return out


def classify(payload: bytes) -> tuple[str, float | None, int | None]:
    """(kind, virtual time [s] or None, episode-relative tick or None) of a wire payload
    (a signed envelope is classified by the message inside it)."""
    payload = inner_payload(payload)
    try:
        msg = m.decode(payload)
        return type(msg).__struct_config__.tag, msg.send_time, msg.tick
    except m.MessageError:
        pass
    try:
        msg = m.decode_world(payload)
    except m.MessageError:
        return "raw", None, None
    tag = type(msg).__struct_config__.tag
    tick = getattr(msg, "tick", None)
    return tag, None if tick is None else tick * DT_S, tick


class Recorder:
    def __init__(self, path: str | Path, metadata: dict):
        from mcap.writer import CompressionType, Writer

        self.path = Path(path)
        self._fh = self.path.open("wb")
        self.w = Writer(self._fh, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        self.w.start(profile="v2x-mass", library="v2x-mass")
        self.w.add_metadata("run", {k: str(v) for k, v in metadata.items()})
        self.w.add_metadata("versions", versions())
        self.schemas = {}
        for kind, cls in KINDS.items():
            self.schemas[kind] = self.w.register_schema(
                kind, "jsonschema", msgspec.json.encode(msgspec.json.schema(cls)))
        self.schemas["raw"] = self.w.register_schema("raw", "", b"")
        self.channels: dict[tuple[str, str], int] = {}
        self.episode = 0
        self.offset_s = 0.0         # virtual time of the current episode's start in the log
        self.last_s = 0.0
        self.count = 0
        self.error: str | None = None   # why writing stopped (a full disk, ...): incomplete

    def on_sample(self, key: str, payload: bytes) -> None:
        """Record one sample; at the first write error (OSError) the recording stops there,
        says so once on stderr and keeps `error` (the run goes on, degraded)."""
        if self.error is not None:
            return
        try:
            self._write(key, payload)
        except OSError as e:
            self.error = f"{self.path}: {e.strerror or e} after {self.count} messages"
            print(f"v2x-mass: recording stopped: {self.error} (the file is incomplete)",
                  file=sys.stderr, flush=True)

    def _write(self, key: str, payload: bytes) -> None:
        kind, t, _ = classify(payload)
        if kind == "episode_start":
            self.offset_s = self.last_s + 1.0   # episodes follow each other in log time
        if t is not None:
            self.last_s = max(self.last_s, self.offset_s + t)
        log_ns = int(round((self.offset_s + t if t is not None else self.last_s) * 1e9))
        ch = self.channels.get((key, kind))
        if ch is None:
            ch = self.w.register_channel(key, "msgpack", self.schemas[kind], {"kind": kind})
            self.channels[(key, kind)] = ch
        self.w.add_message(ch, log_time=log_ns, data=payload, publish_time=log_ns,
                           sequence=self.count)
        self.count += 1

    def close(self) -> None:
        """Finish the file (once; again: nothing)."""
        if self._fh.closed:
            return
        try:
            if self.error is None:
                self.w.finish()
        except OSError as e:
            self.error = f"{self.path}: {e.strerror or e} at its end"
        finally:
            try:
                self._fh.close()
            except OSError as e:          # the last buffered bytes did not fit either
                self.error = self.error or f"{self.path}: {e.strerror or e} at its end"


_JSON_TYPE = Union[m.V2VMessage, m.WorldMessage]


def _as_msgpack(channel, data: bytes) -> bytes:
    """A sample as the wire's msgpack: `export` copies are JSON-encoded (Foxglove reads JSON),
    so that inspect, diff and replay --verify read both encodings."""
    if channel.message_encoding != "json":
        return data
    try:
        return m.encode(msgspec.json.decode(data, type=_JSON_TYPE))
    except (msgspec.DecodeError, msgspec.ValidationError):
        return data          # left as it is: classified undecodable like any bad sample


def read(path: str | Path):
    """(metadata, [(key, kind, log_ns, bytes)], complete, problem). Chunk CRCs are checked; a
    truncated or corrupt file is read up to its first bad chunk (complete=False, `problem` says
    what and where); a file that is not MCAP raises."""
    from mcap.exceptions import McapError
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    from mcap.records import Channel, Message, Metadata

    path = Path(path)
    if not path.is_file():
        raise RecordingError(f"recording {path} not found")
    with path.open("rb") as fh:
        if fh.read(8) != b"\x89MCAP0\r\n":
            raise RecordingError(f"{path}: not an MCAP file")
    meta, out, problem = {}, [], None
    try:
        with path.open("rb") as fh:
            r = make_reader(fh, validate_crcs=True)
            for rec in r.iter_metadata():
                meta[rec.name] = dict(rec.metadata)
            for _schema, ch, msg in r.iter_messages(log_time_order=True):
                out.append((ch.topic, ch.metadata.get("kind", ""), msg.log_time,
                            _as_msgpack(ch, msg.data)))
        complete = True
    except (McapError, EOFError, ValueError, Exception):   # noqa: BLE001 - fall back to streaming
        meta, out, channels = {}, [], {}
        complete = False
        with path.open("rb") as fh:
            try:
                for rec in StreamReader(fh, validate_crcs=True).records:
                    if isinstance(rec, Metadata):
                        meta[rec.name] = dict(rec.metadata)
                    elif isinstance(rec, Channel):
                        channels[rec.id] = rec
                    elif isinstance(rec, Message) and rec.channel_id in channels:
                        ch = channels[rec.channel_id]
                        out.append((ch.topic, ch.metadata.get("kind", ""), rec.log_time,
                                    _as_msgpack(ch, rec.data)))
            except Exception as e:   # noqa: BLE001 - the first bad chunk, or the truncated tail
                problem = (f"{e.__class__.__name__}: {str(e)[:120] or 'truncated'} (the chunk "
                           f"ending near byte {fh.tell()} of {path.stat().st_size})")
        problem = problem or "no summary section (the recorder did not close the file)"
        out.sort(key=lambda r: r[2])
    v = meta.get("versions", {}).get("schema_version")
    if v is not None and v != str(m.SCHEMA_VERSION):
        raise RecordingError(f"{path}: recorded with message schema {v}, this v2x-mass reads "
                             f"{m.SCHEMA_VERSION} ({len(out)} messages not interpreted)")
    return meta, out, complete, problem


def read_whole(path: str | Path, use: str):
    """`read`, for a use whose result would be wrong on part of a recording (`use`: what it was
    for): a truncated or corrupt file raises RecordingError (one line, exit 2) naming the
    problem and how much is readable (`inspect` reads and reports that part)."""
    meta, records, complete, problem = read(path)
    if not complete:
        raise RecordingError(f"{path} is truncated or corrupt ({problem}); {len(records)} "
                             f"messages before it are readable (v2x-mass inspect), but not "
                             f"enough to {use}")
    return meta, records


def v2v_messages(records) -> dict[tuple[int, str, int, int], bytes]:
    """{(episode, key tail, tick, seq): bytes} of the V2V messages of a recording."""
    out = {}
    episode = -1
    for key, kind, _, data in records:
        if kind == "episode_start":
            episode += 1
        if kind in m.KEY_KINDS:
            data = inner_payload(data)
            msg = m.decode(data)
            out[(episode, keyspace.tail(key), msg.tick, msg.seq)] = data
    return out


def resimulate(meta: dict) -> dict[tuple[int, str, int, int], bytes]:
    """Re-run the recorded episodes in-process and collect the V2V messages every core emits."""
    from v2x_mass.config import from_json
    from v2x_mass.simulator.runner import Episode, EpisodeConfig
    from v2x_mass.policy import make_policy
    import copy

    run = meta["run"]
    out = {}

    def collect(episode: int):
        def tap(key, data):
            msg = m.decode(data)
            out[(episode, key, msg.tick, msg.seq)] = data
        return tap
    if "scenario" in run:          # a falsifier's scenario (simulator.falsify)
        from v2x_mass.simulator import falsify
        falsify.run_scenario(falsify.Scenario.from_json(run["scenario"]), collect(0))
        return out
    seeds = _recorded_seeds(run)
    for k in ("shield", "policy"):
        if k not in run:
            raise RecordingError(f"the recording's run metadata has no {k!r}: nothing to "
                                 "re-simulate from")
    try:
        if "config" in run:        # the run configuration itself (recordings since schema 10)
            config = from_json(run["config"])
        else:                      # an older recording: its configuration as text
            config = EpisodeConfig(traffic=run.get("traffic", "dense"), shield=run["shield"],
                                   faults=run.get("faults", ""),
                                   sensing_range=float(run.get("sensing_range", PERCEPTION_M)),
                                   profile=run.get("profile", "provable"),
                                   insider=run.get("insider", ""))
    except ValueError as e:     # ConfigError, FaultSpecError, ProfileError, InsiderError, ...
        raise RecordingError(f"the recording's run metadata: {e}") from None
    base = make_policy(run["policy"])
    for e, seed in enumerate(seeds):
        ep = Episode(seed, config)
        ep.tap = collect(e)
        pols = {}
        for i in ep.world.cav_ids:
            pols[i] = copy.copy(base)
            pols[i].reset(seed, i)
        while not ep.done:
            obs = ep.observations()
            ep.step_decision({i: pols[i].act(obs[k]) for k, i in enumerate(ep.world.cav_ids)})
    return out


MAX_RECORDED_SEEDS = 10_000      # episodes a recording's metadata may ask to re-simulate


def _recorded_seeds(run: dict) -> list[int]:
    """The recorded episodes' seeds: a JSON list of at most MAX_RECORDED_SEEDS integers."""
    try:
        seeds = json.loads(run["seeds"])
    except (KeyError, ValueError):
        raise RecordingError("the recording's run metadata has no readable seeds") from None
    if not isinstance(seeds, list) or not all(type(s) is int for s in seeds):
        raise RecordingError(f"the recording's seeds are not a list of integers: "
                             f"{str(run['seeds'])[:60]}")
    if len(seeds) > MAX_RECORDED_SEEDS:
        raise RecordingError(f"the recording's metadata lists {len(seeds)} seeds (at most "
                             f"{MAX_RECORDED_SEEDS})")
    return seeds


def first_divergence(a: dict, b: dict, name_a: str, name_b: str) -> dict | None:
    """The first (episode, key, tick, seq) at which two V2V message sets differ, or None."""
    for k in sorted(set(a) | set(b)):
        if a.get(k) != b.get(k):
            return {"episode": k[0], "key": k[1], "tick": k[2], "seq": k[3],
                    name_a: k in a, name_b: k in b}
    return None


def diff(path_a: str | Path, path_b: str | Path) -> dict:
    """First divergent V2V message of two recordings, and the mean State speed delta."""
    a = v2v_messages(read_whole(path_a, "diff it")[1])
    b = v2v_messages(read_whole(path_b, "diff it")[1])

    def speed(msgs):
        v = [m.decode(d).speed for k, d in msgs.items() if k[1].endswith("state")]
        return sum(v) / len(v) if v else 0.0
    return {"messages_a": len(a), "messages_b": len(b),
            "first_divergence": first_divergence(a, b, "in_a", "in_b"),
            "mean_state_speed_delta_mps": speed(b) - speed(a)}


def verify(path: str | Path) -> dict:
    """Re-simulate from the recorded settings; compare every V2V message bit for bit."""
    meta, records = read_whole(path, "verify it")
    complete = True
    if "run" not in meta:
        raise RecordingError(f"{path}: no run metadata to re-simulate from")
    rec = v2v_messages(records)
    sim = resimulate(meta)
    mismatch = first_divergence(rec, sim, "in_recording", "in_resimulation")
    return {"messages": len(rec), "resimulated": len(sim), "complete": complete,
            "identical": mismatch is None and len(rec) == len(sim), "first_mismatch": mismatch}


def headway_events(records, tau_s: float = TAU_S) -> list[dict]:
    """Ticks where a CAV's time headway (`simulator.metrics`, from the recorded States: the CAVs
    and the obstacle; HDVs are not recorded) fell below tau."""
    import numpy as np

    from v2x_mass.simulator.metrics import gaps_ahead_m, time_headways_s
    from v2x_mass import roadmap

    out, episode = [], -1
    by_tick: dict[tuple[int, int], list] = {}
    for key, kind, _, data in records:
        if kind == "episode_start":
            episode += 1
        elif kind == "state":
            st = m.decode(inner_payload(data))
            by_tick.setdefault((episode, st.tick), []).append(st)
    obstacle = (roadmap.OBSTACLE_X_M, roadmap.OBSTACLE_Y_M)
    for (episode, tick), states in sorted(by_tick.items()):
        a = np.array([(s.x, s.y, s.lane, s.speed, s.heading) for s in states])
        gaps = gaps_ahead_m(a[:, 0], a[:, 1], a[:, 2].astype(int), np.arange(len(states)), obstacle)
        for s, h in zip(states, time_headways_s(gaps, a[:, 3], a[:, 4]).tolist()):
            if h < tau_s:
                out.append({"episode": episode, "tick": tick, "vehicle": s.sender,
                            "headway_s": h})
    return out


def export_json(src: str | Path, dst: str | Path) -> int:
    """A copy of a recording with JSON-encoded messages (Foxglove decodes `json` with a
    `jsonschema`; it does not decode msgpack). Undecodable samples are left out."""
    from mcap.writer import CompressionType, Writer

    meta, records = read_whole(src, "export it whole")
    n = 0
    with Path(dst).open("wb") as fh:
        w = Writer(fh, chunk_size=CHUNK_BYTES, compression=CompressionType.ZSTD)
        w.start(profile="v2x-mass-json", library="v2x-mass")
        for name, data in meta.items():
            w.add_metadata(name, data)
        schemas = {kind: w.register_schema(kind, "jsonschema",
                                           msgspec.json.encode(msgspec.json.schema(cls)))
                   for kind, cls in KINDS.items()}
        channels: dict[tuple[str, str], int] = {}     # one per (key, kind), as the recorder's:
        for key, kind, log_ns, data in records:     # world/control carries three kinds
            if kind not in KINDS:
                continue
            data = inner_payload(data)
            msg = m.decode(data) if kind in m.KEY_KINDS else m.decode_world(data)
            ch = channels.get((key, kind))
            if ch is None:
                ch = channels[key, kind] = w.register_channel(key, "json", schemas[kind],
                                                              {"kind": kind})
            w.add_message(ch, log_time=log_ns, data=msgspec.json.encode(msg), publish_time=log_ns)
            n += 1
        w.finish()
    return n


def inspect(path: str | Path) -> dict:
    """Counts per kind and vehicle, drop/late statistics, and events."""
    from collections import Counter

    meta, records, complete, problem = read(path)
    kinds, vehicles = Counter(), Counter()
    events = {"fallback": [], "slack": [], "raw": 0}
    channel_counts = Counter()
    for key, kind, log_ns, data in records:
        kinds[kind] += 1
        v2v = keyspace.v2v_parts(key)
        if v2v is not None:
            vehicles[str(v2v[0])] += 1
        if kind == "raw":
            events["raw"] += 1
        elif kind == "command_batch":
            for c in m.decode_world(inner_payload(data)).commands:
                if c.fallback:
                    events["fallback"].append({"vehicle": c.sender, "tick": c.tick, "why": c.fallback})
                if c.slack > 1e-9:
                    events["slack"].append({"vehicle": c.sender, "tick": c.tick, "slack": c.slack})
        elif kind == "report":
            channel_counts.update(m.decode_world(inner_payload(data)).channel)
    span = (records[-1][2] - records[0][2]) / 1e9 if records else 0.0
    low = headway_events(records)
    return {"file": str(path), "complete": complete, "problem": problem,
            "messages": len(records),
            "log_span_s": span, "per_kind": dict(kinds), "per_vehicle": dict(vehicles),
            "channel": dict(channel_counts), "metadata": meta,
            "events": {"fallback": events["fallback"][:50], "fallback_count": len(events["fallback"]),
                       "slack_active": events["slack"][:50], "slack_count": len(events["slack"]),
                       "undecodable_messages": events["raw"],
                       "headway_below_tau": low[:50], "headway_below_tau_count": len(low)}}


def record_scenario(sc, path: str | Path) -> dict:
    """Run a scenario once more, recording every V2V message to MCAP (`replay --verify` re-runs
    it from the recording's metadata)."""
    from v2x_mass import config
    from v2x_mass.simulator.falsify import run_scenario, scenario_config

    rec = Recorder(path, {"run": "falsify", "seeds": json.dumps([sc.seed]), "shield": sc.shield,
                          "policy": "random", "faults": sc.faults, "scenario": sc.to_json()})
    try:
        rec.on_sample(keyspace.control("falsify"), m.encode(m.EpisodeStart(
            run="falsify", episode=0, seed=sc.seed, cavs=[], policy="random",
            config=config.to_builtins(scenario_config(sc)))))
        return run_scenario(sc, lambda key, data: rec.on_sample(keyspace.key("falsify", key), data))
    finally:
        rec.close()
