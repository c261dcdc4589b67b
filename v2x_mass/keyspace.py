"""The key space of a run (DESIGN §7): every key is built and parsed here, nowhere else.

    v2x/<run>/cell/<cell>/<vehicle>/<kind>    V2V; cell: the road cell of the sender's
                                              position at the message's tick (`cell_of`);
                                              kind: a wire struct tag (state, parent_inputs;
                                              safe_input, gparam accepted)
    v2x/<run>/world/sense/<process>           the world's SenseBatch of a tick for one agent
                                              process (named by its first vehicle): only its
                                              vehicles' sensing
    v2x/<run>/world/control                   episode control (start, end, shutdown)
    v2x/<run>/world/<command|ready|report>/<sender>
    v2x/<run>/alive/<vehicle>                 liveliness tokens
"""

from __future__ import annotations

import math
from functools import lru_cache

ROOT = "v2x"
WORLD = "world"
ALIVE = "alive"
CELL = "cell"
CONTROL = "control"     # world/control: EpisodeStart, EpisodeEnd, Shutdown
ANY = "*"
CELL_M = 250.0          # a road cell: this much road along x [m]
MAX_CELL = 10 ** 6      # cells 0 .. MAX_CELL - 1 (x before the road: cell 0)


def cell_of(x_m: float) -> int:
    """The road cell of position x [m]."""
    return min(max(int(math.floor(x_m / CELL_M)), 0), MAX_CELL - 1)


def cells_within(x_m: float, reach_m: float) -> range:
    """The cells a radio at x [m] reaching `reach_m` [m] along the road can hear."""
    return range(cell_of(x_m - reach_m), cell_of(x_m + reach_m) + 1)


def key(run: str, *parts) -> str:
    """`v2x/<run>/<parts...>` (parts may be `ANY`, a chunk wildcard)."""
    return "/".join((ROOT, run) + tuple(str(p) for p in parts))


def world(run: str, *parts) -> str:
    """A world-link key: `v2x/<run>/world/<parts...>`."""
    return key(run, WORLD, *parts)


def control(run: str) -> str:
    """The episode-control key: `v2x/<run>/world/control`."""
    return world(run, CONTROL)


def is_control(k: str) -> bool:
    """Whether `k` is a run's episode-control key (the one key that carries several kinds)."""
    return tail(k) == f"{WORLD}/{CONTROL}"


def v2v(run: str, vehicle, kind: str, cell=ANY) -> str:
    """A V2V key: `v2x/<run>/cell/<cell>/<vehicle>/<kind>` (vehicle, kind, cell may be `ANY`)."""
    return key(run, CELL, cell, vehicle, kind)


def v2v_rel(vehicle: int, kind: str, x_m: float) -> str:
    """The tail (after `v2x/<run>/`) of the V2V key of a message sent at x [m]."""
    return f"{CELL}/{cell_of(x_m)}/{vehicle}/{kind}"


def alive(run: str, vehicle) -> str:
    """A liveliness token key (vehicle may be `ANY`)."""
    return key(run, ALIVE, vehicle)


def everything(run: str) -> str:
    """The key expression of every key of a run."""
    return key(run, "**")


def tail(k: str) -> str:
    """The part of a key after `v2x/<run>/`."""
    return k.split("/", 2)[2] if k.count("/") >= 2 else ""


def area(k: str) -> str:
    """What a key is about: a vehicle id (V2V), `world` or `alive`."""
    v2v = v2v_parts(k)
    return str(v2v[0]) if v2v is not None else tail(k).split("/", 1)[0]


@lru_cache(maxsize=65536)      # a run has a few keys per vehicle and cell
def v2v_cell_parts(k: str) -> tuple[int, int, str] | None:
    """(cell, sender, kind) of a V2V key, or None if `k` is not one (the kind is not checked)."""
    parts = k.split("/")
    if (len(parts) != 6 or parts[0] != ROOT or parts[2] != CELL or not _is_id(parts[3])
            or not _is_id(parts[4])):
        return None
    return int(parts[3]), int(parts[4]), parts[5]


def v2v_parts(k: str) -> tuple[int, str] | None:
    """(sender, kind) of a V2V key, or None if `k` is not one (the kind is not checked)."""
    p = v2v_cell_parts(k)
    return None if p is None else (p[1], p[2])


def last_chunk(k: str) -> str:
    """The last chunk: the sender of a world key, the vehicle of a liveliness token."""
    return k.rsplit("/", 1)[-1]


def vehicle_of_token(k: str) -> int | None:
    """The vehicle of a liveliness token key, or None."""
    last = last_chunk(k)
    return int(last) if _is_id(last) else None


def _is_id(chunk: str) -> bool:
    """A vehicle id: ASCII digits only ('²' and '٣' are digits to str.isdigit, not to int)."""
    return chunk.isascii() and chunk.isdigit() and len(chunk) <= 9
