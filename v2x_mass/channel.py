"""The V2V fault model (DESIGN §5): receiver-side, deterministic, independent of scheduling.

Every V2V message physically arrives; the channel decides from a counter-based hash of
(experiment seed, sender, receiver, kind, tick) whether it is lost and what latency it had, so
the in-process runner and distributed agents see exactly the same faults.

Fault spec grammar (comma-separated entries; later entries override earlier ones):

    entry     := [scope ":"] key "=" value
    scope     := "state" | "safe_input" | "gparam"          per-kind override
               | SENDER ">" RECEIVER                         per-link override (vehicle ids)
    key=value := drop=P                  Bernoulli loss probability, 0..1
               | ge=P:R[:LB[:LG]]        Gilbert-Elliott: P good->bad, R bad->good per tick;
                                         loss LB in bad (default 1), LG in good (default 0)
               | latency=D               constant latency, e.g. 10ms, 0.01s, 500us
               | latency=uniform:A:B     uniform in [A, B]
               | latency=gamma:K:THETA   gamma with shape K and scale THETA (a duration)
               | jitter=D                plus uniform [0, D]
               | deadline=D              a tick's messages must arrive by tick start + D
                                         (global only; default 50ms)
               | compute=D               modelled solve time before a CAV sends (global only;
                                         default 0.5ms)
               | crash=ID@TICK           vehicle ID stops sending V2V messages from TICK
                                         (global only; repeatable)
               | range=R                 radio range, e.g. 300m, 0.5km: a message whose
                                         sender and receiver were farther apart than R at
                                         the message's tick is not received (global only)
               | pathloss=logistic:D:W   distance-dependent loss on top of drop/ge:
                                         P(lost | d) = 1 / (1 + exp(-(d - D) / W)), D the
                                         distance of 50 % loss, W the width (e.g.
                                         logistic:250m:25m; global only)

Distances are Euclidean between the sender's position carried in the message (every V2V message
carries it, as a CAM or BSM does) and the receiver's own position at the message's tick.

Examples: `drop=0.2,latency=10ms,jitter=5ms`; `ge=0.05:0.5`; `safe_input:drop=0.5`;
`3>5:drop=1`; `latency=gamma:2:5ms,crash=4@150`; `range=300m,drop=0.3`. An empty spec is a
perfect channel.
"""

from __future__ import annotations

import math
import re
from functools import cached_property
from typing import Annotated, Union

import msgspec

from .messages import V2V_KINDS
from .errors import UserError

KINDS = tuple(V2V_KINDS)          # the per-kind scopes: the messages' struct tags
_KIND_CODE = {k: i + 1 for i, k in enumerate(KINDS)}   # in the hash: never renumber
_MASK = (1 << 64) - 1


class FaultSpecError(UserError, ValueError):
    """A fault spec that does not parse."""


# the schema's bounds (a decoded spec is checked by them, not parsed again)
MAX_DURATION_S = 3600.0      # a latency, deadline or compute time longer than this is a typo
MAX_DISTANCE_M = 1e6         # a range longer than the Metres bound is a typo
Probability = Annotated[float, msgspec.Meta(ge=0.0, le=1.0)]
Duration = Annotated[float, msgspec.Meta(ge=0.0, le=MAX_DURATION_S)]      # [s]
Distance = Annotated[float, msgspec.Meta(gt=0.0, le=MAX_DISTANCE_M)]      # [m]


class LinkModel(msgspec.Struct, frozen=True, dict=True):
    """One link's loss and latency (the parsed grammar's key=value pairs)."""

    drop: Probability = 0.0
    ge: Union[tuple[Probability, Probability, Probability, Probability], None] = None
    # ^ Gilbert-Elliott (p good->bad, r bad->good, loss in bad, loss in good)
    latency: tuple = ("const", 0.0)                       # ("const", s) | ("uniform", a, b) | ("gamma", k, theta)
    jitter: Duration = 0.0

    def __post_init__(self):
        lat = tuple(self.latency)
        nums = lat[1:]
        ok = len(lat) >= 2 and all(isinstance(v, (int, float)) and 0.0 <= v < 1e6 for v in nums)
        if ok:                    # the grammar's shapes and bounds (`_field`)
            kind, durations = lat[0], nums[1:] if lat[0] == "gamma" else nums
            ok = (all(v <= MAX_DURATION_S for v in durations)
                  and ((kind == "const" and len(lat) == 2)
                       or (kind == "uniform" and len(lat) == 3 and lat[1] <= lat[2])
                       or (kind == "gamma" and len(lat) == 3 and lat[1] > 0.0)))
        if not ok:
            raise ValueError(f"bad latency {lat!r}")
        msgspec.structs.force_setattr(self, "latency", (lat[0],) + tuple(float(v) for v in lat[1:]))

    @cached_property
    def perfect(self) -> bool:
        return self.drop == 0 and self.ge is None and self.latency == ("const", 0.0) \
            and self.jitter == 0


class LinkRule(msgspec.Struct, frozen=True, array_like=True):
    """A per-link override: the model of messages from `sender` to `receiver`."""

    sender: Annotated[int, msgspec.Meta(ge=0)]
    receiver: Annotated[int, msgspec.Meta(ge=0)]
    model: LinkModel


class FaultSpec(msgspec.Struct, frozen=True, dict=True):
    """A fault spec, parsed: what `parse` returns, and what a run configuration carries and
    encodes (msgpack or JSON); `text` is the spec it came from, for people."""

    text: str = ""
    base: LinkModel = LinkModel()
    per_kind: dict[str, LinkModel] = {}                   # kind -> LinkModel
    per_link: tuple[LinkRule, ...] = ()                   # (sender, receiver) overrides
    deadline: Duration = 0.050
    compute: Duration = 0.0005
    crashes: dict[int, int] = {}                          # vehicle -> tick
    range_m: Union[Distance, None] = None                 # radio range [m]; None: unlimited
    pathloss: Union[tuple[Distance, Distance], None] = None   # logistic (D [m], W [m])

    @cached_property
    def _links(self) -> dict[tuple[int, int], LinkModel]:
        return {(r.sender, r.receiver): r.model for r in self.per_link}

    def model(self, sender: int, receiver: int, kind: str) -> LinkModel:
        if self.per_link:
            m = self._links.get((sender, receiver))
            if m is not None:
                return m
        return self.per_kind.get(kind, self.base)

    @cached_property
    def perfect(self) -> bool:
        return (self.base.perfect and all(m.perfect for m in self.per_kind.values())
                and all(r.model.perfect for r in self.per_link) and not self.crashes
                and self.pathloss is None)

    @property
    def distance_matters(self) -> bool:
        """Whether a decision needs the sender's and receiver's distance."""
        return self.range_m is not None or self.pathloss is not None


_DUR = re.compile(r"^([0-9]*\.?[0-9]+(?:e-?[0-9]+)?)(us|ms|s)$")
_DIST = re.compile(r"^([0-9]*\.?[0-9]+(?:e-?[0-9]+)?)(m|km)$")


def parse_distance(text: str) -> float:
    """'300m' -> 300.0 m, '0.5km' -> 500.0 m (positive, at most MAX_DISTANCE_M)."""
    m = _DIST.match(text.strip())
    if not m:
        raise FaultSpecError(f"bad distance {text!r} (use e.g. 300m, 0.5km)")
    d = float(m.group(1)) * {"m": 1.0, "km": 1000.0}[m.group(2)]
    if not 0.0 < d <= MAX_DISTANCE_M:
        raise FaultSpecError(f"distance {text!r} outside (0, {MAX_DISTANCE_M:g}] m")
    return d


MAX_SPEC_CHARS = 4096        # a fault spec longer than this is refused (parsing stays cheap)


def parse_duration(text: str) -> float:
    """'10ms' -> 0.01 s (finite, at most MAX_DURATION_S)."""
    m = _DUR.match(text.strip())
    if not m:
        raise FaultSpecError(f"bad duration {text!r} (use e.g. 10ms, 0.5s, 200us)")
    s = float(m.group(1)) * {"us": 1e-6, "ms": 1e-3, "s": 1.0}[m.group(2)]
    if not s <= MAX_DURATION_S:          # also inf (1e400s)
        raise FaultSpecError(f"duration {text!r} longer than {MAX_DURATION_S:g} s")
    return s


def _prob(text: str, what: str) -> float:
    try:
        p = float(text)
    except ValueError:
        raise FaultSpecError(f"{what}: not a number: {text!r}") from None
    if not 0.0 <= p <= 1.0:
        raise FaultSpecError(f"{what}: probability {p} outside [0, 1]")
    return p


def _field(key: str, value: str) -> tuple[str, object]:
    """One link-model entry -> (LinkModel field, its parsed value)."""
    if key == "drop":
        return "drop", _prob(value, "drop")
    if key == "ge":
        parts = value.split(":")
        if not 2 <= len(parts) <= 4:
            raise FaultSpecError("ge=P:R[:LB[:LG]] needs 2 to 4 numbers")
        p, r = _prob(parts[0], "ge p"), _prob(parts[1], "ge r")
        lb = _prob(parts[2], "ge loss in bad") if len(parts) > 2 else 1.0
        lg = _prob(parts[3], "ge loss in good") if len(parts) > 3 else 0.0
        return "ge", (p, r, lb, lg)
    if key == "latency":
        parts = value.split(":")
        if parts[0] == "uniform" and len(parts) == 3:
            a, b = parse_duration(parts[1]), parse_duration(parts[2])
            if b < a:
                raise FaultSpecError("latency=uniform:A:B needs A <= B")
            return "latency", ("uniform", a, b)
        if parts[0] == "gamma" and len(parts) == 3:
            try:
                k = float(parts[1])
            except ValueError:
                raise FaultSpecError(f"gamma shape {parts[1]!r} is not a number") from None
            if not 0 < k < 1e6:                    # also NaN and inf
                raise FaultSpecError("gamma shape must be a number in (0, 1e6)")
            return "latency", ("gamma", k, parse_duration(parts[2]))
        if len(parts) == 1:
            return "latency", ("const", parse_duration(parts[0]))
        raise FaultSpecError(f"bad latency {value!r}")
    if key == "jitter":
        return "jitter", parse_duration(value)
    raise FaultSpecError(f"unknown fault key {key!r}")


def parse(text: str | None) -> FaultSpec:
    """Parse a fault spec (see the module docstring); raises FaultSpecError. Linear in the
    spec's length: "later entries override earlier ones" is, per link-model field, the last
    entry that set it among the global entries and the scope's own."""
    text = (text or "").strip()
    if len(text) > MAX_SPEC_CHARS:
        raise FaultSpecError(f"fault spec of {len(text)} characters (at most {MAX_SPEC_CHARS})")
    spec = FaultSpec(text=text)
    if not text:
        return spec
    glob: dict[str, tuple[int, object]] = {}       # field -> (entry index, value)
    scoped: dict[object, dict[str, tuple[int, object]]] = {}    # kind or (s, r) -> the same
    deadline, compute, crashes = spec.deadline, spec.compute, {}
    range_m, pathloss = None, None
    for n, entry in enumerate(e.strip() for e in text.split(",")):
        if not entry:
            continue
        if "=" not in entry:
            raise FaultSpecError(f"entry {entry!r} is not KEY=VALUE")
        lhs, value = entry.split("=", 1)
        scope, _, key = lhs.rpartition(":")
        key, value = key.strip(), value.strip()
        if key in ("deadline", "compute", "crash", "range", "pathloss"):
            if scope:
                raise FaultSpecError(f"{key} is global only")
            if key == "deadline":
                deadline = parse_duration(value)
            elif key == "compute":
                compute = parse_duration(value)
            elif key == "range":
                range_m = parse_distance(value)
            elif key == "pathloss":
                parts = value.split(":")
                if len(parts) != 3 or parts[0] != "logistic":
                    raise FaultSpecError(f"pathloss=logistic:D:W, got {value!r}")
                pathloss = (parse_distance(parts[1]), parse_distance(parts[2]))
            else:
                try:
                    vid, tick = value.split("@")
                    crashes[int(vid)] = int(tick)
                except ValueError:
                    raise FaultSpecError(f"crash=ID@TICK, got {value!r}") from None
            continue
        name, parsed = _field(key, value)
        if not scope:
            glob[name] = (n, parsed)
        elif scope in KINDS:
            scoped.setdefault(scope, {})[name] = (n, parsed)
        elif re.match(r"^\d+>\d+$", scope):
            s, r = (int(v) for v in scope.split(">"))
            scoped.setdefault((s, r), {})[name] = (n, parsed)
        else:
            raise FaultSpecError(f"unknown scope {scope!r} (use a kind or SENDER>RECEIVER)")

    def model(own: dict) -> LinkModel:
        fields = {}
        for name in set(glob) | set(own):
            g, o = glob.get(name, (-1, None)), own.get(name, (-1, None))
            fields[name] = (o if o[0] > g[0] else g)[1]
        return LinkModel(**fields)
    per_kind = {k: model(v) for k, v in scoped.items() if isinstance(k, str)}
    per_link = tuple(LinkRule(k[0], k[1], model(v)) for k, v in scoped.items()
                     if isinstance(k, tuple))
    return FaultSpec(text, model({}), per_kind, per_link, deadline, compute, crashes, range_m,
                     pathloss)


def _mix(*words: int) -> int:
    """splitmix64 over a tuple of integers."""
    h = 0x9E3779B97F4A7C15
    for w in words:
        h = (h ^ (w & _MASK)) & _MASK
        h = (h + 0x9E3779B97F4A7C15) & _MASK
        z = h
        z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK
        z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK
        h = z ^ (z >> 31)
    return h


def uniform(*words: int) -> float:
    """A uniform float in [0, 1) from a counter-based hash."""
    return (_mix(*words) >> 11) * (1.0 / (1 << 53))


def _gamma(k: float, theta: float, words: tuple) -> float:
    """Gamma(k, theta) by Marsaglia-Tsang, driven by counter-based uniforms."""
    boost = 1.0
    if k < 1.0:
        boost = uniform(*words, 99) ** (1.0 / k)
        k += 1.0
    d = k - 1.0 / 3.0
    c = 1.0 / math.sqrt(9.0 * d)
    for i in range(64):
        u1 = max(uniform(*words, 2 * i), 1e-300)
        u2 = uniform(*words, 2 * i + 1)
        n = math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)
        v = (1.0 + c * n) ** 3
        if v <= 0:
            continue
        if math.log(max(uniform(*words, 200 + i), 1e-300)) < 0.5 * n * n + d - d * v + d * math.log(v):
            return d * v * theta * boost
    return d * theta * boost


class Channel:
    """Fault decisions for one experiment. Stateless but for a Gilbert-Elliott memo."""

    def __init__(self, spec: FaultSpec, seed: int):
        self.spec = spec
        self.seed = seed
        self._ge: dict[tuple, tuple[int, bool]] = {}     # (s, r, kind) -> (tick, bad)

    def _bad(self, s: int, r: int, kind: str, tick: int, p: float, rr: float) -> bool:
        key = (s, r, kind)
        t, bad = self._ge.get(key, (-1, False))
        if t > tick:                     # asked about the past: replay from the start
            t, bad = -1, False
        code = _KIND_CODE[kind]
        while t < tick:
            t += 1
            u = uniform(self.seed, s, r, code, t, 7)
            bad = (u >= rr) if bad else (u < p)
        self._ge[key] = (tick, bad)
        return bad

    def in_range(self, distance_m: float | None) -> bool:
        """Whether a receiver `distance_m` [m] from the sender hears it at all (None: unknown,
        taken as in range)."""
        r = self.spec.range_m
        return r is None or distance_m is None or distance_m <= r

    def decide(self, sender: int, receiver: int, kind: str, tick: int,
               distance_m: float | None = None) -> float | None:
        """The message's latency [s], or None if it is lost (`distance_m`: sender to receiver
        at the message's tick [m], for the path loss; the range is `in_range`'s)."""
        spec = self.spec
        if spec.perfect:
            return 0.0
        crash = spec.crashes.get(sender)
        if crash is not None and tick >= crash:
            return None
        m = spec.model(sender, receiver, kind)
        code = _KIND_CODE[kind]
        words = (self.seed, sender, receiver, code, tick)
        if spec.pathloss is not None and distance_m is not None:
            d50, width = spec.pathloss
            z = (distance_m - d50) / width
            p_loss = 1.0 / (1.0 + math.exp(-z)) if z > -700.0 else 0.0
            if uniform(*words, 6) < p_loss:
                return None
        if m.perfect:
            return 0.0
        loss = m.drop
        if m.ge is not None:
            p, rr, lb, lg = m.ge
            loss = 1.0 - (1.0 - loss) * (1.0 - (lb if self._bad(sender, receiver, kind, tick, p, rr)
                                                 else lg))
        if loss > 0.0 and uniform(*words, 1) < loss:
            return None
        lat = m.latency
        if lat[0] == "const":
            value = lat[1]
        elif lat[0] == "uniform":
            value = lat[1] + (lat[2] - lat[1]) * uniform(*words, 3)
        else:
            value = _gamma(lat[1], lat[2], (*words, 4))
        if m.jitter:
            value += m.jitter * uniform(*words, 5)
        return value


class Inbox:
    """One receiver's view of the channel: which physically received messages it may use.

    Virtual time (`receive_state`, `states_due`, `admit`): State messages are kept until their
    virtual arrival passes a tick's deadline (a late State is used at a later tick, aged). A
    SafeInput/GParam is usable only for its own tick and only if it arrived by that tick's
    deadline. Wall time (`admit_realtime`): the channel really delays or withholds what was
    physically received. Counters: lost, late, used.
    """

    POSITION_TICKS = 512        # how many ticks of own positions are kept (> an episode)

    def __init__(self, channel: Channel, receiver: int, dt: float):
        self.channel = channel
        self.receiver = receiver
        self.dt = dt
        self._states: list[tuple[float, object]] = []
        self._at: dict[int, tuple[float, float]] = {}     # tick -> own (x, y) [m]
        self.counts = {"lost": 0, "late": 0, "used": 0}

    def at(self, tick: int, x: float, y: float) -> None:
        """The receiver's own position [m] at `tick` (the range and path loss need it)."""
        self._at[tick] = (x, y)
        self._at.pop(tick - self.POSITION_TICKS, None)

    def distance_m(self, msg) -> float | None:
        """Sender (as the message says) to this receiver (at the message's tick) [m]; None if
        the channel has no use for it or the receiver's position then is unknown."""
        if not self.channel.spec.distance_matters:
            return None
        own = self._at.get(msg.tick)
        if own is None:
            return None
        return math.hypot(msg.x - own[0], msg.y - own[1])

    def deadline(self, tick: int) -> float:
        return tick * self.dt + self.channel.spec.deadline

    def _latency(self, msg, distance_m: float | None) -> float | None:
        """The channel's latency [s] for this message to this receiver, or None (counted lost).
        A message out of radio range is not received at all: the callers ask `in_range` first
        (no counter: as if never sent)."""
        lat = self.channel.decide(msg.sender, self.receiver, type(msg).__struct_config__.tag,
                                  msg.tick, distance_m)
        if lat is None:
            self.counts["lost"] += 1
        return lat

    def _arrival(self, msg, distance_m: float | None) -> float | None:
        lat = self._latency(msg, distance_m)
        return None if lat is None else msg.send_time + lat

    def receive_state(self, msg) -> None:
        d = self.distance_m(msg)
        if not self.channel.in_range(d):
            return
        arrival = self._arrival(msg, d)
        if arrival is not None:
            self._states.append((arrival, msg))

    def usable_by(self, msg, tick: int) -> bool:
        """Whether a State would have arrived by `tick`'s deadline (no counter moves): where a
        catch-up of States not heard before may stop (`VehicleCore.hear_deferred`)."""
        d = self.distance_m(msg)
        if not self.channel.in_range(d):
            return False
        lat = self.channel.decide(msg.sender, self.receiver, type(msg).__struct_config__.tag,
                                  msg.tick, d)
        return lat is not None and msg.send_time + lat <= self.deadline(tick) + 1e-12

    def states_due(self, tick: int) -> list[tuple[float, object]]:
        """State messages that have arrived by this tick's deadline, oldest first."""
        d = self.deadline(tick) + 1e-12
        due = [(a, m) for a, m in self._states if a <= d]
        self._states = [(a, m) for a, m in self._states if a > d]
        self.counts["used"] += len(due)
        return sorted(due, key=lambda am: (am[1].tick, am[0], am[1].sender))

    def admit(self, msg, tick: int) -> float | None:
        """Arrival time of this tick's SafeInput/GParam, or None if lost or late."""
        d = self.distance_m(msg)
        if not self.channel.in_range(d):
            return None
        if msg.tick != tick:
            self.counts["late"] += 1
            return None
        arrival = self._arrival(msg, d)
        if arrival is None:
            return None
        if arrival > self.deadline(tick) + 1e-12:
            self.counts["late"] += 1
            return None
        self.counts["used"] += 1
        return arrival

    def admit_realtime(self, msg, received_unix: float, tick: int, deadline_unix: float,
                       tick_start_unix: float) -> tuple[float, float] | None:
        """Real-time mode: a message physically received at `received_unix` [s] is usable if
        that time plus the channel's latency is before the tick's wall deadline. Returns (the
        wall time [s] from which it may be used, its virtual arrival [s]), or None if it is lost
        or late; the driver waits until the first before handing it to the core."""
        d = self.distance_m(msg)
        if not self.channel.in_range(d):
            return None
        lat = self._latency(msg, d)
        if lat is None:
            return None
        at = received_unix + lat
        if at > deadline_unix:
            self.counts["late"] += 1
            return None
        self.counts["used"] += 1
        return at, tick * self.dt + max(0.0, at - tick_start_unix)
