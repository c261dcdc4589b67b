"""The key space of a run (DESIGN §7): every key is built and parsed here, nowhere else.

    v2x/<run>/<vehicle>/<kind>                V2V; kind: a wire struct tag (state,
                                              parent_inputs; safe_input, gparam accepted)
    v2x/<run>/world/sense                     the world's SenseBatch of a tick
    v2x/<run>/world/control                   episode control (start, end, shutdown)
    v2x/<run>/world/<command|ready|report>/<sender>
    v2x/<run>/alive/<vehicle>                 liveliness tokens
"""

from __future__ import annotations

from functools import lru_cache

ROOT = "v2x"
WORLD = "world"
ALIVE = "alive"
ANY = "*"


def key(run: str, *parts) -> str:
    """`v2x/<run>/<parts...>` (parts may be `ANY`, a chunk wildcard)."""
    return "/".join((ROOT, run) + tuple(str(p) for p in parts))


def world(run: str, *parts) -> str:
    """A world-link key: `v2x/<run>/world/<parts...>`."""
    return key(run, WORLD, *parts)


def v2v(run: str, vehicle, kind: str) -> str:
    """A V2V key: `v2x/<run>/<vehicle>/<kind>` (vehicle may be `ANY`)."""
    return key(run, vehicle, kind)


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
    """The first chunk after `v2x/<run>/`: a vehicle id (V2V), `world` or `alive`."""
    return tail(k).split("/", 1)[0]


@lru_cache(maxsize=4096)       # a run has a few keys per vehicle, each seen every tick
def v2v_parts(k: str) -> tuple[int, str] | None:
    """(sender, kind) of a V2V key, or None if `k` is not one (the kind is not checked)."""
    parts = k.split("/")
    if len(parts) != 4 or parts[0] != ROOT or not _is_id(parts[2]):
        return None
    return int(parts[2]), parts[3]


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
