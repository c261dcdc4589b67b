"""The wire schema: every message of a run as msgspec Structs (the schema is the code).

V2V messages (State, SafeInput, GParam) carry sender, tick, sequence number and the virtual time
at which they were sent; on the wire a CAV's SafeInput and GParam of a tick travel together
(`ParentInputs`). They form one tagged union (tag field "kind", the one name of each
kind) with a schema version. Every number has a constrained type (`Annotated[..., Meta(...)]`):
decoding rejects NaN, infinities and out-of-range values, and the bounds are in the JSON schema
(`msgspec.json.schema(V2VMessage)`). `decode` raises `MessageError(reason)` with reason
"garbage" (not msgpack), "schema" (wrong types or fields), "range" (a bound, NaN or inf) or
"version".
"""

from __future__ import annotations

import re
from typing import Annotated, Any, Union

import msgspec
from msgspec import Meta

from . import roadmap
from .dynamics import A_MAX_MPS2, A_MIN_MPS2, LENGTH_M, MAX_STEERING_RAD, WIDTH_M

SCHEMA_VERSION = 10     # 2: SenseBatch with one vehicle table, CommandBatch; 3: sensing only;
                        # 4: EpisodeStart.profile; 5: State.speed_cap (yield commitments);
                        # 6: SenseBatch.episode, CommandBatch.episode; 7: ParentInputs;
                        # 8: every V2V message carries its sender's position, geo keys
                        # (road cells), EpisodeStart.radio_range; 9: MisbehaviourReport;
                        # 10: EpisodeStart.config (the run configuration, parsed)

# constrained numbers (a bound also rejects NaN; a finite bound rejects inf)
Count = Annotated[int, Meta(ge=0)]
Seconds = Annotated[float, Meta(ge=0.0, le=1e10)]                 # virtual or wall time [s]
Metres = Annotated[float, Meta(ge=-1e6, le=1e6)]                  # a position [m]
Radians = Annotated[float, Meta(ge=-1e3, le=1e3)]                 # an angle, not wrapped [rad]
Speed = Annotated[float, Meta(ge=0.0, le=100.0)]                  # [m/s]
Accel = Annotated[float, Meta(ge=-100.0, le=100.0)]               # [m/s^2]
Size = Annotated[float, Meta(gt=0.0, le=100.0)]                   # a footprint side [m]
Cosine = Annotated[float, Meta(ge=-1.0 - 1e-9, le=1.0 + 1e-9)]    # g = cos(psi + beta)
Lane = Annotated[int, Meta(ge=0, le=roadmap.N_LANES - 1)]          # roadmap lane id (global)
MetaAction = Annotated[int, Meta(ge=-1, le=4)]                    # -1: none yet
Slack = Annotated[float, Meta(ge=0.0, le=1e6)]
# what the world applies: within the actuators' limits (a command outside them is rejected)
Actuation = Annotated[float, Meta(ge=A_MIN_MPS2 - 1e-9, le=A_MAX_MPS2 + 1e-9)]       # [m/s^2]
Steering = Annotated[float, Meta(ge=-MAX_STEERING_RAD - 1e-9, le=MAX_STEERING_RAD + 1e-9)]
Name = Annotated[str, Meta(max_length=64)]                        # a counter's name


class _V2V(msgspec.Struct, tag_field="kind", frozen=True, kw_only=True):
    v: int = SCHEMA_VERSION
    sender: Count
    tick: Count
    seq: Count
    send_time: Seconds          # virtual seconds
    x: Metres                   # the sender's position at the message's tick (the radio
    y: Metres                   # range and path loss are decided from it)


class State(_V2V, tag="state"):
    """A CAV's pose, speed, lane and intent."""

    heading: Radians
    speed: Speed
    course: Radians           # heading + slip angle of the command in effect
    lane: Lane
    hl_action: MetaAction     # last meta-action (0..4), -1 before the first decision
    target_lane: Lane
    # a yield commitment (MASS): this sender's speed after this tick will not exceed it [m/s]
    speed_cap: Union[Speed, None] = None


class SafeInput(_V2V, tag="safe_input"):
    """The safe input a CAV applies this tick."""

    accel: Accel
    next_speed: Speed
    steering: Radians


class GParam(_V2V, tag="gparam"):
    """The actuated-dynamics coefficient g = cos(psi + beta) for this tick."""

    g: Cosine


class ParentInputs(msgspec.Struct, tag_field="kind", tag="parent_inputs", frozen=True,
                   kw_only=True):
    """A CAV's SafeInput and GParam of one tick in one sample: what its children always use
    together, so one publication, one signature and one hop instead of two. The wire carries
    it; the vehicle cores and the channel still see (and drop, delay) two messages."""

    v: int = SCHEMA_VERSION
    safe_input: SafeInput
    gparam: GParam

    @property
    def sender(self) -> int:
        return self.safe_input.sender

    @property
    def tick(self) -> int:
        return self.safe_input.tick

    @property
    def seq(self) -> int:
        return self.safe_input.seq

    @property
    def send_time(self) -> float:
        return self.safe_input.send_time

    @property
    def x(self) -> float:
        return self.safe_input.x


V2VMessage = Union[State, SafeInput, GParam, ParentInputs]
V2V_KINDS = {cls.__struct_config__.tag: cls for cls in (State, SafeInput, GParam)}   # tag -> type
PARENT_KINDS = (SafeInput.__struct_config__.tag, GParam.__struct_config__.tag)   # what parents send
BUNDLE = ParentInputs.__struct_config__.tag
WIRE_KINDS = {"state": State, BUNDLE: ParentInputs}     # what an agent publishes, per vehicle
KEY_KINDS = {**V2V_KINDS, **WIRE_KINDS}                 # what a V2V key may carry
_encoder = msgspec.msgpack.Encoder()
_decoder = msgspec.msgpack.Decoder(V2VMessage)


class MessageError(ValueError):
    """A message that failed validation; `reason` is a short counter key."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


def encode(msg) -> bytes:
    return _encoder.encode(msg)


_BOUND = re.compile(r"Expected `(?:int|float)` [<>]")   # msgspec's text for a Meta bound


def _decode_with(decoder, data: bytes):
    try:
        msg = decoder.decode(data)
    except msgspec.ValidationError as e:
        text = str(e)
        raise MessageError("range" if _BOUND.search(text) else "schema", text) from None
    except msgspec.DecodeError as e:
        raise MessageError("garbage", str(e)) from None
    if msg.v != SCHEMA_VERSION:
        raise MessageError("version", f"schema {msg.v} != {SCHEMA_VERSION}")
    return msg


def decode(data: bytes) -> V2VMessage:
    """Bytes -> validated message; raises MessageError with a counter reason."""
    msg = _decode_with(_decoder, data)
    if isinstance(msg, ParentInputs):
        si, gp = msg.safe_input, msg.gparam
        if si.v != SCHEMA_VERSION or gp.v != SCHEMA_VERSION:
            raise MessageError("version", f"a bundle of schemas {si.v}, {gp.v}")
        if si.sender != gp.sender or si.tick != gp.tick:
            raise MessageError("schema", "a bundle of two senders or ticks")
    return msg


def unbundled(msg) -> tuple:
    """The core's messages in a wire message (a ParentInputs carries two)."""
    return (msg.safe_input, msg.gparam) if isinstance(msg, ParentInputs) else (msg,)


# -- world links: sense, command, episode control ------------------------------------------------

class Observed(msgspec.Struct, array_like=True, frozen=True):
    """What a CAV knows of one vehicle (or the obstacle): as the world's sensors report it, on
    the wire inside `SenseBatch`, and in the vehicle core's knowledge (one type, no
    conversions)."""

    id: int                  # vehicle id; negative: the obstacle, virtual fronts
    x: Metres
    y: Metres
    heading: Radians
    speed: Speed
    course: Radians          # heading + slip angle of its command in effect
    lane: Lane               # roadmap lane (the obstacle's: the merge lane it ends)
    length: Size = LENGTH_M
    width: Size = WIDTH_M
    is_cav: bool = True
    age_ticks: Count = 0     # 0: sensed this tick; k: from a message k ticks old


class _World(msgspec.Struct, tag_field="kind", frozen=True, kw_only=True):
    v: int = SCHEMA_VERSION


class EpisodeStart(_World, tag="episode_start"):
    """An episode begins: its CAVs, its policy and its run configuration, carried whole as
    plain data (`v2x_mass.config.to_builtins`: the fault spec and insider attacks parsed, so
    a receiver checks it by the configuration's schema and parses nothing again)."""

    run: str
    episode: int
    seed: int
    cavs: list[int]
    policy: str
    config: dict[str, Any]
    # every radio's range this episode [m] (None: unlimited) and where each CAV of `cavs`
    # starts along x [m] (a vehicle knows where it is: its radio's first cells)
    radio_range: Union[Annotated[float, Meta(gt=0.0, le=1e6)], None] = None
    start_x: list[Metres] = []


class Sensed(msgspec.Struct, array_like=True, frozen=True):
    """One CAV's part of a SenseBatch: indices into the batch's `vehicles`; `hears`: the
    radio medium's reach (the live CAVs within radio range along the road this tick, whose
    States physically come; None: every live CAV): when a lockstep tick's hearing is over."""

    vehicle: int
    own: int
    seen: list[int]
    hears: Union[list[int], None] = None


class SenseBatch(_World, tag="sense_batch"):
    """Every live CAV's sensing of one tick in one sample (one publication per tick). Each
    sensed vehicle travels once (a dense tick: 12 states instead of ~120). Sensing only: a CAV
    computes its policy's observation from its own knowledge (`v2x_mass.observation`)."""

    tick: Count
    vehicles: list[Observed]
    senses: list[Sensed]
    episode: Count = 0                        # the episode this tick belongs to
    live: list[int] = []                      # CAVs whose messages to expect this tick
    deadline_unix: Seconds = 0.0              # real-time: the tick's wall deadline; 0: lockstep
    tick_start_unix: Seconds = 0.0


class Sense(msgspec.Struct, frozen=True):
    """One CAV's view of a SenseBatch, as its agent uses it (not a wire message)."""

    tick: int
    vehicle: int
    own: Observed
    seen: list[Observed]
    live: list[int]
    deadline_unix: float
    tick_start_unix: float
    hears: Union[list[int], None] = None


def senses_of(batch: SenseBatch, vehicles) -> list[Sense]:
    """The Senses of the given CAVs in a (validated) batch."""
    table = batch.vehicles
    return [Sense(batch.tick, s.vehicle, table[s.own], [table[k] for k in s.seen],
                  batch.live, batch.deadline_unix, batch.tick_start_unix, s.hears)
            for s in batch.senses if s.vehicle in vehicles]


class Command(_World, tag="command"):
    """One CAV's safe input for the world to apply this tick."""

    sender: Count
    tick: Count
    accel: Actuation
    steering: Steering
    fallback: Union[Name, None] = None
    slack: Slack = 0.0
    next_speed: Union[Speed, None] = None   # the announced next speed (None: no shield)


class CommandBatch(_World, tag="command_batch"):
    """The Commands of one tick from all CAVs of one agent process, in one sample (one
    publication per process and tick: a Zenoh put that reaches a subscriber costs tens of µs,
    with ms tails). `sender` is the process's first vehicle, the last part of the key."""

    sender: Count
    tick: Count
    commands: list[Command]
    published_unix: Seconds = 0.0     # wall time [s] the batch (so the last safe input) went out
    episode: Count = 0                # the episode of its tick (a late one of another is stale)


class Ready(_World, tag="ready"):
    sender: int
    episode: int
    process: Union[Count, None] = None     # its agent process (first vehicle): its sensing's key


class MisbehaviourReport(msgspec.Struct, array_like=True, frozen=True, kw_only=True):
    """What a vehicle found implausible in a neighbour's announcement (`v2x_mass.plausibility`):
    the suspect lost its cooperation from `tick` on. Carried in its agent's signed `Report`."""

    reporter: Count
    suspect: Count
    tick: Count
    reason: Name                # one of `plausibility.REASONS`
    evidence: Annotated[float, Meta(ge=0.0, le=1e6)]   # how far the check failed (its unit)


class Report(_World, tag="report"):
    sender: int
    episode: int
    vehicles: list[Count]
    rejected: dict[Name, Count]
    channel: dict[Name, Count]
    fallbacks: dict[Name, Count]
    transport_faults: Count
    security: Name = "off"
    # V2V load: samples received from the bus, States heard by the cores, vehicle-ticks, and
    # the most States one vehicle heard in one tick
    v2v: dict[Name, Count] = {}
    cpu_s: Seconds = 0.0     # the agent process's CPU time over the episode, all its threads [s]
    misbehaviour: list[MisbehaviourReport] = []   # its vehicles' findings (at most MAX_REPORTS)


MAX_REPORTS = 1000           # misbehaviour reports one agent sends per episode


class EpisodeEnd(_World, tag="episode_end"):
    episode: int


class Shutdown(_World, tag="shutdown"):
    reason: str = "done"


WorldMessage = Union[EpisodeStart, SenseBatch, CommandBatch, Ready, Report, EpisodeEnd, Shutdown]
_world_decoder = msgspec.msgpack.Decoder(WorldMessage)


def decode_world(data: bytes):
    """Bytes -> a world-link message; raises MessageError."""
    msg = _decode_with(_world_decoder, data)
    if isinstance(msg, SenseBatch):
        n = len(msg.vehicles)
        for s in msg.senses:
            if not (0 <= s.own < n and all(0 <= k < n for k in s.seen)):
                raise MessageError("range", "sense index outside the batch")
            if msg.vehicles[s.own].id != s.vehicle:
                raise MessageError("range", "a sensing whose own state is another vehicle's")
    if isinstance(msg, CommandBatch):
        for c in msg.commands:
            if c.tick != msg.tick:
                raise MessageError("range", "command of another tick in the batch")
    return msg
