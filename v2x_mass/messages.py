"""The wire schema: every message of a run as msgspec Structs (the schema is the code).

V2V messages (State, SafeInput, GParam) carry sender, tick, sequence number and the virtual time
at which they were sent. They form one tagged union (tag field "kind") with a schema version;
`decode` validates types, finiteness and ranges and rejects with `MessageError(reason)`.
"""

from __future__ import annotations

import math
from typing import Union

import msgspec

from .dynamics import LENGTH_M, WIDTH_M

SCHEMA_VERSION = 3      # 2: SenseBatch with one vehicle table, CommandBatch; 3: sensing only


class _V2V(msgspec.Struct, tag_field="kind", frozen=True, kw_only=True):
    v: int = SCHEMA_VERSION
    sender: int
    tick: int
    seq: int
    send_time: float          # virtual seconds


class State(_V2V, tag="state"):
    """A CAV's pose, speed, lane and intent."""

    x: float
    y: float
    heading: float
    speed: float
    course: float             # heading + slip angle of the command in effect
    lane: int
    hl_action: int            # last meta-action (0..4), -1 before the first decision
    target_lane: int


class SafeInput(_V2V, tag="safe_input"):
    """The safe input a CAV applies this tick."""

    accel: float
    next_speed: float
    steering: float


class GParam(_V2V, tag="gparam"):
    """The actuated-dynamics coefficient g = cos(psi + beta) for this tick."""

    g: float


V2VMessage = Union[State, SafeInput, GParam]
_encoder = msgspec.msgpack.Encoder()
_decoder = msgspec.msgpack.Decoder(V2VMessage)


class MessageError(ValueError):
    """A message that failed validation; `reason` is a short counter key."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def encode(msg: V2VMessage) -> bytes:
    return _encoder.encode(msg)


_FLOATS = {"state": ("x", "y", "heading", "speed", "course", "send_time"),
           "safe_input": ("accel", "next_speed", "steering", "send_time"),
           "gparam": ("g", "send_time")}


def validate(msg: V2VMessage) -> V2VMessage:
    """Range checks beyond the types; raises MessageError."""
    if msg.v != SCHEMA_VERSION:
        raise MessageError("version", f"schema {msg.v} != {SCHEMA_VERSION}")
    kind = type(msg).__struct_config__.tag
    for name in _FLOATS[kind]:
        if not math.isfinite(getattr(msg, name)):
            raise MessageError("non-finite", name)
    if msg.sender < 0 or msg.tick < 0 or msg.seq < 0 or msg.send_time < 0:
        raise MessageError("range", "negative sender, tick, seq or time")
    if isinstance(msg, State):
        if msg.speed < 0 or msg.speed > 100 or not 0 <= msg.lane < 6 or not 0 <= msg.target_lane < 6:
            raise MessageError("range", "state out of range")
        if not -1 <= msg.hl_action < 5:
            raise MessageError("range", "hl_action")
    elif isinstance(msg, SafeInput):
        if msg.next_speed < 0 or msg.next_speed > 100 or abs(msg.accel) > 100:
            raise MessageError("range", "safe input out of range")
    elif isinstance(msg, GParam) and abs(msg.g) > 1.0 + 1e-9:
        raise MessageError("range", "g outside [-1, 1]")
    return msg


def _decode_with(decoder, data: bytes):
    try:
        return decoder.decode(data)
    except msgspec.ValidationError as e:
        raise MessageError("schema", str(e)) from None
    except msgspec.DecodeError as e:
        raise MessageError("garbage", str(e)) from None


def decode(data: bytes) -> V2VMessage:
    """Bytes -> validated message; raises MessageError with a counter reason."""
    return validate(_decode_with(_decoder, data))


# -- world links: sense, command, episode control ------------------------------------------------

class Observed(msgspec.Struct, array_like=True, frozen=True):
    """What a CAV knows of one vehicle (or the obstacle): as the world's sensors report it, on
    the wire inside `SenseBatch`, and in the vehicle core's knowledge (one type, no
    conversions)."""

    id: int
    x: float                 # [m]
    y: float                 # [m]
    heading: float           # [rad]
    speed: float             # [m/s]
    course: float            # heading + slip angle of its command in effect [rad]
    lane: int
    length: float = LENGTH_M  # [m]
    width: float = WIDTH_M    # [m]
    is_cav: bool = True
    age_ticks: int = 0       # 0: sensed this tick; k: from a message k ticks old


class _World(msgspec.Struct, tag_field="kind", frozen=True, kw_only=True):
    v: int = SCHEMA_VERSION


class EpisodeStart(_World, tag="episode_start"):
    run: str
    episode: int
    seed: int
    cavs: list[int]
    shield: str
    faults: str
    sensing_range: float
    policy: str


class Sensed(msgspec.Struct, array_like=True, frozen=True):
    """One CAV's part of a SenseBatch: indices into the batch's `vehicles`."""

    vehicle: int
    own: int
    seen: list[int]


class SenseBatch(_World, tag="sense_batch"):
    """Every live CAV's sensing of one tick in one sample (one publication per tick). Each
    sensed vehicle travels once (a dense tick: 12 states instead of ~120). Sensing only: a CAV
    computes its policy's observation from its own knowledge (`v2x_mass.observation`)."""

    tick: int
    vehicles: list[Observed]
    senses: list[Sensed]
    live: list[int] = []                      # CAVs whose messages to expect this tick
    deadline_unix: float = 0.0                # real-time mode: the tick's wall deadline; 0 = lockstep
    tick_start_unix: float = 0.0


class Sense(msgspec.Struct, frozen=True):
    """One CAV's view of a SenseBatch, as its agent uses it (not a wire message)."""

    tick: int
    vehicle: int
    own: Observed
    seen: list[Observed]
    live: list[int]
    deadline_unix: float
    tick_start_unix: float


def senses_of(batch: SenseBatch, vehicles) -> list[Sense]:
    """The Senses of the given CAVs in a (validated) batch."""
    table = batch.vehicles
    return [Sense(batch.tick, s.vehicle, table[s.own], [table[k] for k in s.seen],
                  batch.live, batch.deadline_unix, batch.tick_start_unix)
            for s in batch.senses if s.vehicle in vehicles]


class Command(_World, tag="command"):
    """One CAV's safe input for the world to apply this tick."""

    sender: int
    tick: int
    accel: float
    steering: float
    fallback: Union[str, None] = None
    slack: float = 0.0
    next_speed: Union[float, None] = None   # the announced next speed [m/s] (None: no shield)


class CommandBatch(_World, tag="command_batch"):
    """The Commands of one tick from all CAVs of one agent process, in one sample (one
    publication per process and tick: a Zenoh put that reaches a subscriber costs tens of µs,
    with ms tails). `sender` is the process's first vehicle, the last part of the key."""

    sender: int
    tick: int
    commands: list[Command]
    published_unix: float = 0.0     # wall time [s] the batch (so the last safe input) went out


class Ready(_World, tag="ready"):
    sender: int
    episode: int


class Report(_World, tag="report"):
    sender: int
    episode: int
    vehicles: list[int]
    rejected: dict[str, int]
    channel: dict[str, int]
    fallbacks: dict[str, int]
    transport_faults: int
    security: str = "off"


class EpisodeEnd(_World, tag="episode_end"):
    episode: int


class Shutdown(_World, tag="shutdown"):
    reason: str = "done"


WorldMessage = Union[EpisodeStart, SenseBatch, CommandBatch, Ready, Report, EpisodeEnd, Shutdown]
_world_decoder = msgspec.msgpack.Decoder(WorldMessage)


def decode_world(data: bytes):
    """Bytes -> a world-link message; raises MessageError."""
    msg = _decode_with(_world_decoder, data)
    if msg.v != SCHEMA_VERSION:
        raise MessageError("version", f"schema {msg.v} != {SCHEMA_VERSION}")
    if isinstance(msg, SenseBatch):
        n = len(msg.vehicles)
        for s in msg.senses:
            if not (0 <= s.own < n and all(0 <= k < n for k in s.seen)):
                raise MessageError("range", "sense index outside the batch")
    if isinstance(msg, CommandBatch):
        for c in msg.commands:
            if c.tick != msg.tick:
                raise MessageError("range", "command of another tick in the batch")
            if not (math.isfinite(c.accel) and math.isfinite(c.steering) and math.isfinite(c.slack)):
                raise MessageError("non-finite", "command")
    return msg


def key(run: str, *parts) -> str:
    """Key expression `v2x/<run>/...` (DESIGN §7)."""
    return "/".join(("v2x", run) + tuple(str(p) for p in parts))
