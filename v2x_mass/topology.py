"""Algorithm 1 of the paper: the interaction topology (parents of each CAV).

Pure functions over plain data. A CAV's parents are the vehicles whose safe inputs it uses:

* its leader C_ol: the nearest vehicle ahead on its own lane or a lane downstream of it;
* its adjacent leader C_oal: the nearest vehicle ahead on the adjacent lane (merge section);
* if C_oal is changing lane into the CAV's lane and is closer than C_ol (it cuts in between the
  CAV and its leader), C_oal replaces C_ol;
* if the CAV itself is changing lane and C_oal exists, C_oal is added;
* the adjacent rear vehicle is never a parent (it has not decided yet; paper §III-B).

"Ahead" is strict in the total order key(v) = (x, -id): larger x, or equal x and smaller id.
Every parent is therefore ahead of its child, so the graph is acyclic and a front-to-rear pass in
`order` resolves it in one sweep.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, NamedTuple, Sequence

from . import roadmap


class Node(NamedTuple):
    """What the topology needs to know of a vehicle. target_lane None = intent unknown.
    (A tuple: every CAV builds one per known vehicle and tick.)"""

    id: int
    x: float
    lane: int
    target_lane: int | None = None


@dataclass(frozen=True)
class Parents:
    leader: int | None
    adjacent_leader: int | None
    parents: tuple[int, ...]


def ahead(a: Node, b: Node) -> bool:
    """Whether a is strictly ahead of b in the order (x, -id)."""
    return a.x > b.x or (a.x == b.x and a.id < b.id)


def is_changing_lane(node: Node) -> bool:
    """A target lane that is not on the vehicle's own path is a lane change."""
    return node.target_lane is not None and node.target_lane not in roadmap.DOWNSTREAM[node.lane]


def merging_into(node: Node, lane: int) -> bool:
    """Whether `node` is changing lane into `lane` (or a lane `lane` flows into)."""
    return (is_changing_lane(node) and node.target_lane is not None
            and (node.target_lane == lane or node.target_lane in roadmap.DOWNSTREAM[lane]))


def _nearest_ahead(ego: Node, others: Iterable[Node], lanes: frozenset[int]) -> Node | None:
    best = None
    for o in others:
        if o.id != ego.id and o.lane in lanes and ahead(o, ego):
            if best is None or ahead(best, o):
                best = o
    return best


def parents_of(ego: Node, others: Sequence[Node]) -> Parents:
    """Algorithm 1 for one CAV, from what it knows of the others."""
    ol = _nearest_ahead(ego, others, roadmap.DOWNSTREAM[ego.lane])
    oal = _nearest_ahead(ego, others, roadmap.ADJACENT[ego.lane])
    chosen: list[int] = [] if ol is None else [ol.id]
    if oal is not None and merging_into(oal, ego.lane) and (ol is None or ahead(ol, oal)):
        chosen = [oal.id]
    if oal is not None and is_changing_lane(ego) and oal.id not in chosen:
        chosen.append(oal.id)
    return Parents(None if ol is None else ol.id, None if oal is None else oal.id, tuple(chosen))


def topological_order(positions: Iterable[tuple[int, float]]) -> tuple[int, ...]:
    """Vehicle ids of (id, x [m]) pairs front to rear: x descending, ties by id ascending (the
    order `ahead` is strict in, so every parent comes before its children)."""
    return tuple(i for i, _ in sorted(positions, key=lambda p: (-p[1], p[0])))
