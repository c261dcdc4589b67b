"""Algorithm 1: parents, the cut-in rule, lane changers, and acyclicity for any input."""

from hypothesis import example, given, settings, strategies as st

from v2x_mass import topology
from v2x_mass.topology import Node


def test_leader_and_adjacent_leader():
    ego = Node(0, 330.0, 1, 1)
    lead = Node(1, 360.0, 1, 1)
    adj = Node(2, 340.0, 5, 5)
    rear_adj = Node(3, 320.5, 5, 1)
    p = topology.parents_of(ego, [lead, adj, rear_adj])
    assert (p.leader, p.adjacent_leader, p.parents) == (1, 2, (1,))


def test_cut_in_replaces_leader():
    ego = Node(0, 330.0, 1, 1)
    lead = Node(1, 360.0, 1, 1)
    merging = Node(2, 340.0, 5, 1)     # adjacent leader changing into ego's lane, before the leader
    assert topology.parents_of(ego, [lead, merging]).parents == (2,)
    far_merging = Node(2, 370.0, 5, 1)  # beyond the leader: the leader stays the parent
    assert topology.parents_of(ego, [lead, far_merging]).parents == (1,)


def test_lane_changer_adds_target_lane_leader_and_rear_is_never_parent():
    ego = Node(0, 350.0, 5, 1)           # merge lane, changing left
    lead = Node(1, 380.0, 5, 5)
    adj_front = Node(2, 360.0, 1, 1)
    adj_rear = Node(3, 345.0, 1, 1)
    p = topology.parents_of(ego, [lead, adj_front, adj_rear])
    assert p.parents == (1, 2) and 3 not in p.parents


def test_tie_rule_smaller_id_is_ahead():
    a, b = Node(1, 100.0, 0), Node(2, 100.0, 0)
    assert topology.ahead(a, b) and not topology.ahead(b, a)
    assert topology.parents_of(b, [a]).parents == (1,)
    assert topology.parents_of(a, [b]).parents == ()


nodes_st = st.lists(st.tuples(st.floats(0, 500), st.sampled_from([0, 1, 2, 3, 4, 5]),
                              st.one_of(st.none(), st.sampled_from([0, 1, 2, 3, 4, 5]))),
                    min_size=1, max_size=12)


@settings(max_examples=400, deadline=None)
@given(raw=nodes_st, ties=st.booleans())
# ties as explicit examples, found every run (issue #31: found only sometimes by the search)
@example(raw=[(100.0, 1, None), (100.0, 1, None), (100.0, 1, None)], ties=True)
@example(raw=[(100.0, 1, 5), (100.0, 5, 1), (90.0, 1, None), (90.0, 5, None)], ties=True)
def test_no_input_makes_a_cycle(raw, ties):
    """In the resolution order every parent comes before its child (so one front-to-rear pass
    resolves every CAV), and parent chains are at most as long as the fleet."""
    nodes = [Node(i, round(x, 0) if ties else x, lane, tl) for i, (x, lane, tl) in enumerate(raw)]
    by_id = {n.id: n for n in nodes}
    order = topology.topological_order((n.id, n.x) for n in nodes)
    assert sorted(order) == sorted(by_id)
    pos = {v: k for k, v in enumerate(order)}
    depth: dict[int, int] = {}
    for vid in order:
        parents = topology.parents_of(by_id[vid], nodes).parents
        for p in parents:
            assert pos[p] < pos[vid]
        depth[vid] = 1 + max((depth[p] for p in parents), default=0)
    assert 0 < max(depth.values()) <= len(nodes)


def test_the_leader_is_the_nearest_vehicle_ahead():
    ego = Node(0, 300.0, 1, 1)
    far, near = Node(1, 380.0, 1, 1), Node(2, 330.0, 1, 1)
    far_adj, near_adj = Node(3, 390.0, 5, 5), Node(4, 310.0, 5, 5)
    p = topology.parents_of(ego, [far, near, far_adj, near_adj])
    assert (p.leader, p.adjacent_leader) == (2, 4)
