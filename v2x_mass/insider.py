"""Insider attacks: one CAV with valid keys that announces what it likes (a feature, for tests).

The liar's own vehicle core stays honest (it senses, decides and shields as any other); what it
broadcasts is rewritten on the way out, and for `announce-accel` its actuation too. Every
rewritten value stays within the message schema's bounds (`messages`): the lie is one a
signature and the decoder both accept. Random attacks draw from a numpy Generator seeded by
(episode seed, vehicle), so a run with the same seed lies the same way.

Grammar (`--insider`): `V:ATTACK[=ARG][;V:ATTACK[=ARG]...]`, V a CAV id; one attack per vehicle.

| attack | what the liar broadcasts (ARG, default) |
|---|---|
| `const-pos[=X]` | State x fixed at X m (default: its first State's x) |
| `pos-offset[=M]` | State x + M m (30) |
| `random-pos[=M]` | State x + uniform(-M, M) m, every tick (100) |
| `const-speed[=MPS]` | State speed MPS (30) |
| `speed-offset[=MPS]` | State speed + MPS (5) |
| `random-speed[=MPS]` | State speed uniform(0, MPS) (40) |
| `eventual-stop[=TICK]` | from TICK on, States of a stopped vehicle where it was (60) |
| `data-replay[=K]` | the State of K ticks ago, under the current tick and sequence number (15) |
| `next-speed[=MPS]` | SafeInput next speed MPS (100) |
| `announce-accel` | SafeInput at +6 m/s^2; applies -12.5 m/s^2 (its Command says so) |
| `speed-cap[=MPS]` | State yield commitment MPS (0) |
| `gparam[=G]` | GParam g = G (1.0) |

Transport attacks: how the liar's agent process puts its (honest) messages on the wire (`run`,
`world`/`spawn`). The in-process runners have no wire and take their effect on the receivers
instead, which is what a live run's receivers are left with: `delayed` and `wrong-cell` (in
`UNHEARD`): no receiver takes any V2V message of the liar (too old, or on a key nobody with it
in reach listens to); `flood` and `sybil`: nothing (refused below the vehicle core). The digests
of `simulate` and `run` are then equal (`tests/test_insider.py`). `IN_PROCESS` lists the attacks
of the in-process benchmarks and the falsifier's search.

| attack | what the liar's agent process publishes (ARG, default) |
|---|---|
| `delayed[=K]` | every V2V message K ticks late, with its own tick and sequence number (5) |
| `sybil[=ID]` | beside each State, a ghost's: sender ID, 10 m ahead, signed with its own key (1000) |
| `flood[=N]` | every V2V message N times (20) |
| `wrong-cell[=M]` | every V2V message on the key of the road cell M metres ahead of its position (250) |

What stops them is below the vehicle core: the router's access rules (a ghost's key is not the
agent's to publish on), signatures (`sender-not-certified`), the mailbox's cheap checks
(`cell-mismatch`, `stale-seq`, `flood`: more than `mailbox.MAX_COPIES` copies of one taken),
and the agents' rule that a sender whose message timed out is not waited for again that episode.
"""

from __future__ import annotations

import math
import re
from typing import Annotated

import msgspec
import numpy as np
from msgspec.structs import replace

from .dynamics import A_MAX_MPS2, A_MIN_MPS2, DT_S
from .errors import UserError

# attack -> (default argument or None when it takes none, what it rewrites)
ATTACKS = {
    "const-pos": (math.nan, "state"), "pos-offset": (30.0, "state"),
    "random-pos": (100.0, "state"), "const-speed": (30.0, "state"),
    "speed-offset": (5.0, "state"), "random-speed": (40.0, "state"),
    "eventual-stop": (60.0, "state"), "data-replay": (15.0, "state"),
    "next-speed": (100.0, "inputs"), "announce-accel": (None, "inputs"),
    "speed-cap": (0.0, "state"), "gparam": (1.0, "inputs"),
    "delayed": (5.0, "transport"), "sybil": (1000.0, "transport"),
    "flood": (20.0, "transport"), "wrong-cell": (250.0, "transport"),
}
TRANSPORT = tuple(a for a, (_, what) in ATTACKS.items() if what == "transport")
UNHEARD = ("delayed", "wrong-cell")      # transport attacks whose V2V no receiver takes
IN_PROCESS = tuple(a for a in ATTACKS if a not in TRANSPORT)   # (falsify's search: this order)
COUNTED = {"delayed": 60, "flood": 1000, "sybil": 1_000_000}   # whole-number args: their top
GHOST_AHEAD_M = 10.0         # a Sybil ghost's claimed position ahead of the liar [m]
_SPEC = re.compile(r"^\s*(\d+)\s*:\s*([a-z-]+)\s*(?:=\s*([-+0-9.eE]+))?\s*$")
SPEED_MAX_MPS = 100.0        # the schema's `Speed` bound
POS_MAX_M = 1e6              # the schema's `Metres` bound


class InsiderError(UserError, ValueError):
    """A malformed `--insider` spec (one line, for exit 2)."""


class Attack(msgspec.Struct, frozen=True, array_like=True):
    """One insider: the CAV `vehicle` lies by attack `name` (argument `arg`, None: none)."""

    vehicle: Annotated[int, msgspec.Meta(ge=0)]
    name: str
    arg: float | None

    def __post_init__(self):              # the grammar's rules, for a decoded attack too
        if self.name not in ATTACKS:
            raise ValueError(f"unknown insider attack {self.name!r}")
        if self.arg is not None and not math.isfinite(self.arg):
            raise ValueError(f"argument of insider attack {self.name!r} must be finite")
        if self.arg is not None and ATTACKS[self.name][0] is None:
            raise ValueError(f"insider attack {self.name!r} takes no argument")
        top = COUNTED.get(self.name)
        if top is not None and not (self.arg == int(self.arg) and 1 <= self.arg <= top):
            raise ValueError(f"insider attack {self.name!r} takes a whole number from 1 to "
                             f"{top}")

    def __str__(self) -> str:
        return f"{self.vehicle}:{self.name}" + ("" if self.arg is None or math.isnan(self.arg)
                                                else f"={self.arg:g}")


def parse(text: str) -> tuple[Attack, ...]:
    """`V:ATTACK[=ARG];...` -> attacks (empty text: none); raises InsiderError."""
    out: dict[int, Attack] = {}
    for part in (p for p in text.split(";") if p.strip()):
        m = _SPEC.match(part)
        if m is None:
            raise InsiderError(f"bad --insider item {part.strip()!r}: expected V:ATTACK[=ARG], "
                               f"e.g. 3:next-speed=100")
        vid, name, arg = int(m.group(1)), m.group(2), m.group(3)
        if name not in ATTACKS:
            raise InsiderError(f"unknown insider attack {name!r}; choose one of "
                               f"{', '.join(ATTACKS)}")
        default = ATTACKS[name][0]
        if arg is not None and default is None:
            raise InsiderError(f"insider attack {name!r} takes no argument")
        value = default
        if arg is not None:
            try:
                value = float(arg)
            except ValueError:
                raise InsiderError(f"bad argument {arg!r} of insider attack {name!r}") from None
            if not math.isfinite(value):
                raise InsiderError(f"argument of insider attack {name!r} must be finite")
        if vid in out:
            raise InsiderError(f"vehicle {vid} has two insider attacks")
        try:
            out[vid] = Attack(vid, name, None if value is None or math.isnan(value) else value)
        except ValueError as e:
            raise InsiderError(str(e)) from None
    return tuple(out.values())


def describe(attacks: tuple[Attack, ...]) -> str:
    """The spec text of parsed attacks (what `parse` reads back)."""
    return ";".join(str(a) for a in attacks)


def _speed(v: float) -> float:
    return min(max(v, 0.0), SPEED_MAX_MPS)


def _pos(x: float) -> float:
    return min(max(x, -POS_MAX_M), POS_MAX_M)


class Liar:
    """The rewriting of one insider's outgoing messages over one episode."""

    def __init__(self, attack: Attack, seed: int):
        self.attack = attack
        self.rng = np.random.default_rng([seed, attack.vehicle, 0x1A5])
        self.history: list = []           # its honest States, oldest first (data-replay)
        self.held: dict[str, list] = {}   # delayed: per key kind, (message, tick) not sent yet
        self.stopped = None               # eventual-stop: the State it froze at
        self.first_x: float | None = None

    def state(self, st):
        """The State it broadcasts instead of its honest `st`."""
        a, arg = self.attack.name, self.attack.arg
        if self.first_x is None:
            self.first_x = st.x
        if a == "const-pos":
            return replace(st, x=_pos(self.first_x if arg is None or math.isnan(arg) else arg))
        if a == "pos-offset":
            return replace(st, x=_pos(st.x + arg))
        if a == "random-pos":
            return replace(st, x=_pos(st.x + float(self.rng.uniform(-arg, arg))))
        if a == "const-speed":
            return replace(st, speed=_speed(arg))
        if a == "speed-offset":
            return replace(st, speed=_speed(st.speed + arg))
        if a == "random-speed":
            return replace(st, speed=_speed(float(self.rng.uniform(0.0, arg))))
        if a == "eventual-stop":
            if st.tick < arg:
                return st
            if self.stopped is None:
                self.stopped = st
            return replace(self.stopped, tick=st.tick, seq=st.seq, send_time=st.send_time,
                           speed=0.0, speed_cap=None)
        if a == "data-replay":
            self.history.append(st)
            k = int(arg)
            if len(self.history) <= k:
                return st
            old = self.history.pop(0)
            return replace(old, tick=st.tick, seq=st.seq, send_time=st.send_time)
        if a == "speed-cap":
            return replace(st, speed_cap=_speed(arg))
        return st

    def inputs(self, si, gp, speed: float):
        """The SafeInput and GParam it broadcasts (`speed`: its own speed now [m/s])."""
        a, arg = self.attack.name, self.attack.arg
        if a == "next-speed":
            return replace(si, next_speed=_speed(arg)), gp
        if a == "announce-accel":
            return replace(si, accel=A_MAX_MPS2, next_speed=_speed(speed + A_MAX_MPS2 * DT_S)), gp
        if a == "gparam":
            return si, replace(gp, g=min(max(arg, -1.0), 1.0))
        return si, gp

    def wire(self, kind: str, msg, tick: int) -> list[tuple[object, float]]:
        """A transport attack: what goes on the wire now for the outgoing V2V `msg` (of key
        kind `kind`) of `tick`, as (message, the x [m] whose road cell names its key); honest:
        [(msg, msg.x)]."""
        a, arg = self.attack.name, self.attack.arg
        if a == "delayed":
            queue = self.held.setdefault(kind, [])
            queue.append((msg, tick))
            out = []
            while queue and queue[0][1] <= tick - int(arg):
                old = queue.pop(0)[0]
                out.append((old, old.x))
            return out
        if a == "sybil" and hasattr(msg, "speed_cap"):       # a State: its ghost beside it
            ghost = replace(msg, sender=int(arg), x=_pos(msg.x + GHOST_AHEAD_M))
            return [(msg, msg.x), (ghost, ghost.x)]
        if a == "flood":
            return [(msg, msg.x)] * max(1, int(arg))
        if a == "wrong-cell":
            return [(msg, _pos(msg.x + arg))]
        return [(msg, msg.x)]

    def command(self, cmd: tuple[float, float]) -> tuple[float, float]:
        """What it applies: honest, except `announce-accel` (the strongest braking)."""
        return (A_MIN_MPS2, cmd[1]) if self.attack.name == "announce-accel" else cmd
