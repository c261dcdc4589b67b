"""The corridor: merge zones end to end, radio range, geo-partitioned keys (issue #16)."""

import copy
import math

import numpy as np
import pytest

from v2x_mass.simulator.runner import Episode, EpisodeConfig, run_episode
from v2x_mass.simulator.scenario import ScenarioError, Spawn, generate, zone_counts
from v2x_mass.simulator.world import World
from v2x_mass import channel, keyspace, messages as m, roadmap
from v2x_mass.dynamics import DT_S
from v2x_mass.mailbox import Mailbox
from v2x_mass.policy import make_policy

# Dense-merge digests measured before the corridor existed (commit 12add31): the zones, the
# range key and the windowed pair tests must not move them.
BEFORE = [
    ("mass", "provable", "", False, 180.0, "rule", 0,
     "bdf259ba078f2cadc785b35f79558359abb0e63e52cec56ed94b3bf0b896de4c"),
    ("hss", "provable", "drop=0.3", False, 180.0, "random", 1,
     "ebb3476e1f54a440df451c5d0e751924333e3b21c53d55e3077073266ead1987"),
    ("mass", "paper", "drop=0.2,latency=10ms", False, 180.0, "random", 2,
     "0fdf5164a3c157c2fda18940f982006537405345876b9c5964b4575ed28c2e2f"),
    ("mass", "provable", "ge=0.05:0.5", True, 0.0, "random", 0,
     "b94cb2f6b06559f9f77bf809d01981409f456585114ccdc6c1868576c2f26f77"),
]


@pytest.mark.parametrize("shield,profile,faults,mixed,sensing,policy,seed,digest", BEFORE)
def test_the_dense_merge_is_unchanged(shield, profile, faults, mixed, sensing, policy, seed,
                                      digest):
    config = EpisodeConfig("dense", shield, mixed, channel.parse(faults), sensing, profile)
    assert run_episode(seed, config, make_policy(policy)).digest == digest


def test_corridor_spawns_zone_by_zone():
    spawns = generate("corridor:100", 7)
    assert len(spawns) == 100 and all(s.is_cav for s in spawns)
    assert [s.id for s in spawns] == list(range(100))
    counts = zone_counts(100)
    assert sum(counts) == 100 and len(counts) == 12 and max(counts) - min(counts) <= 1
    k = 0
    for zone, n in enumerate(counts):
        mine = spawns[k:k + n]
        k += n
        assert {roadmap.zone_of(s.lane) for s in mine} == {zone}
        assert sum(not s.on_ramp for s in mine) == n // 2
        for s in mine:
            assert roadmap.local(s.lane) == (3 if s.on_ramp else 0)
            assert 0.0 <= roadmap.local_x(s.lane, s.x) <= 270.0
            assert roadmap.zone_at(s.x) == zone
    assert generate("corridor:100", 7) == spawns and generate("corridor:100", 8) != spawns
    assert len(generate("corridor", 0)) == 100
    for bad in ("corridor:0", "corridor:x", "corridor:-3", "corridor:10000000"):
        with pytest.raises(ScenarioError, match="corridor:N"):
            generate(bad, 0)
    with pytest.raises(ScenarioError, match="pure CAV"):
        generate("corridor:20", 0, mixed=True)


def _policies(ids, seed):
    out = {}
    for i in ids:
        p = copy.copy(make_policy("rule"))
        p.reset(seed, i)
        out[i] = p
    return out


def test_a_zone_is_the_reference_merge_shifted():
    """The same vehicles placed in zone 3 drive as in the dense merge (zone 0): the same lanes
    in their zone, the same positions less the zone's offset (to rounding), the same metrics."""
    zone, seed = 3, 4
    base = generate("dense", seed)
    off = roadmap.zone_offset_m(zone)
    shifted = [Spawn(s.id, s.is_cav, roadmap.lane_id(zone, s.lane), s.x + off, s.y, s.speed,
                     s.on_ramp) for s in base]
    runs = []
    for spawns in (base, shifted):
        ep = Episode(seed, EpisodeConfig(shield="mass"), World(spawns=spawns))
        pols = _policies(ep.world.cav_ids, seed)
        track = []
        while not ep.done:
            obs = ep.observations()
            ep.step_decision({i: pols[i].act(obs[k]) for k, i in enumerate(ep.world.cav_ids)},
                             on_tick=lambda e: track.append((e.world.x.copy(),
                                                             e.world.lane % 6)))
        runs.append((ep.finish(), track))
    (m0, t0), (m1, t1) = runs
    assert len(t0) == len(t1) == 300
    for (x0, l0), (x1, l1) in zip(t0, t1):
        assert np.array_equal(l0, l1)
        assert np.allclose(x1 - off, x0, atol=1e-6)
    assert m0.collisions == m1.collisions == 0
    assert m0.merge_percent == m1.merge_percent
    assert math.isclose(m0.min_headway_s, m1.min_headway_s, abs_tol=1e-6)


def _state(sender, tick, x, y=0.0):
    return m.State(sender=sender, tick=tick, seq=tick, send_time=tick * DT_S, x=x, y=y,
                   heading=0.0, speed=25.0, course=0.0, lane=2, hl_action=-1, target_lane=2)


def test_range_is_receiver_side_from_both_positions_at_the_message_tick():
    ch = channel.Channel(channel.parse("range=300m"), 1)
    inbox = channel.Inbox(ch, 9, DT_S)
    inbox.at(5, 1000.0, 0.0)
    inbox.at(6, 1100.0, 0.0)          # the receiver has moved on: tick 5's position counts
    for sender, x in ((1, 1299.0), (2, 1301.0), (3, 800.0), (4, 699.0)):
        inbox.receive_state(_state(sender, 5, x))
    due = inbox.states_due(6)
    assert sorted(s.sender for _, s in due) == [1, 3]
    assert inbox.counts["lost"] == 0          # out of range is not heard, not lost
    # diagonal: 299 m along x and 30 m across is beyond 300 m
    inbox.receive_state(_state(5, 5, 1299.0, 30.0))
    assert inbox.states_due(6) == []


def test_pathloss_follows_its_logistic_curve_deterministically():
    spec = channel.parse("pathloss=logistic:250m:25m")
    ch = channel.Channel(spec, 3)

    def loss(d):
        lost = sum(ch.decide(1, 2, "state", t, d) is None for t in range(4000))
        return lost / 4000
    assert loss(50.0) < 0.01 and loss(450.0) > 0.99
    assert abs(loss(250.0) - 0.5) < 0.04
    assert abs(loss(275.0) - 1 / (1 + math.exp(-1))) < 0.04
    again = channel.Channel(spec, 3)
    assert [again.decide(1, 2, "state", t, 260.0) for t in range(200)] == \
        [ch.decide(1, 2, "state", t, 260.0) for t in range(200)]
    for bad, what in (("range=300", "bad distance"), ("range=0m", "outside"),
                      ("pathloss=250m:25m", "logistic"), ("state:range=3m", "global only")):
        with pytest.raises(channel.FaultSpecError, match=what):
            channel.parse(bad)


def test_radios_hear_only_within_range_and_the_promise_holds_on_the_corridor():
    """Every State a core used came from a sender within range at its tick (and many did);
    with drops on top the barrier invariants hold at every tick."""
    radio = 300.0
    ep = Episode(11, EpisodeConfig("corridor:30", "mass",
                                   faults=channel.parse("range=300m,drop=0.3")))
    pols = {i: copy.copy(make_policy("random")) for i in ep.world.cav_ids}
    for i, p in pols.items():
        p.reset(11, i)
    used = far = 0

    def check(e):
        nonlocal used, far
        w = e.world
        for i, core in e.cores.items():
            for st in core.last_state.values():
                if st.tick == core.tick:
                    used += 1
                    own = core.inbox._at[st.tick]
                    far += math.hypot(st.x - own[0], st.y - own[1]) > radio
    while not ep.done:
        obs = ep.observations()
        ep.step_decision({i: pols[i].act(obs[k]) for k, i in enumerate(ep.world.cav_ids)}, check)
    res = ep.finish()
    assert used > 30 * 300 and far == 0
    assert res.collisions == 0 and res.min_headway_s >= 0.5
    inv = ep.metrics.invariants
    assert inv.barrier_violations == 0 and inv.gap_violations == 0, inv.first_violation
    assert inv.unexplained_violations == 0 and inv.announce_mismatches == 0


def test_a_corridor_without_range_still_has_finite_radios():
    ep = Episode(0, EpisodeConfig("corridor:20"))
    assert ep.channel.spec.range_m == 1000.0
    assert Episode(0, EpisodeConfig("dense")).channel.spec.range_m is None


def test_cell_keys_and_a_message_said_from_another_cell_is_rejected():
    assert keyspace.cell_of(-5.0) == 0 and keyspace.cell_of(249.9) == 0
    assert keyspace.cell_of(250.0) == 1
    assert list(keyspace.cells_within(1000.0, 300.0)) == [2, 3, 4, 5]
    k = keyspace.v2v("r1", 4, "state", 3)
    assert k == "v2x/r1/cell/3/4/state" and keyspace.v2v_cell_parts(k) == (3, 4, "state")
    assert keyspace.v2v_parts(k) == (4, "state") and keyspace.area(k) == "4"
    assert keyspace.v2v_parts("v2x/r1/4/state") is None       # schema 7's keys are not V2V
    box = Mailbox("r1", frozenset({9}))
    box.on_bus(keyspace.v2v("r1", 4, "state", 3), m.encode(_state(4, 0, 1100.0)))
    assert box.rejected == {"cell-mismatch": 1} and not box.v2v
    box.on_bus(keyspace.v2v("r1", 4, "state", 3), m.encode(_state(4, 0, 760.0)))
    assert ("state", 4, 0) in box.v2v


@pytest.mark.slow
def test_a_distributed_corridor_hears_only_its_neighbourhood_with_in_process_digests():
    """20 CAVs on three merge zones in 2 agent processes (signed, access rules on), each behind
    the relay router of its stretch of road (a line: world - stretch 0 - stretch 1), lockstep,
    radios of 200 m: the digest of the in-process run, and each vehicle's core heard exactly
    the CAVs within range along the road at each tick (no more: the cells it did not listen to
    never reached it; no fewer: the cells it moved into as it drove were listened to in time)."""
    import json
    import subprocess
    import sys
    args = ["--traffic", "corridor:20", "--faults", "range=200m", "--seed", "5",
            "--policy", "random", "--json"]
    p = subprocess.run([sys.executable, "-m", "v2x_mass.tools.cli", "run", "--processes", "2",
                        "--routers", "2", "--router-topology", "line"] + args,
                       capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    doc = json.loads(p.stdout)
    config = EpisodeConfig("corridor:20", "mass", faults=channel.parse("range=200m"))
    heard = []

    def count(e):            # the radio's reach of each CAV at the tick just sensed
        x = e.world.x[e.world.cav_ids]
        heard.extend((np.abs(x[:, None] - x[None, :]) <= 200.0).sum(axis=1) - 1)
    ep = Episode(5, config)
    pols = {i: copy.copy(make_policy("random")) for i in ep.world.cav_ids}
    for i, pol in pols.items():
        pol.reset(5, i)
    count(ep)
    while not ep.done:
        obs = ep.observations()
        ep.step_decision({i: pols[i].act(obs[k]) for k, i in enumerate(ep.world.cav_ids)},
                         lambda e: None if e.done else count(e))
    assert doc["episodes"][0]["digest"] == ep.finish().digest
    rt = doc["runtime"]
    assert rt["routers"] == 3 and rt["access"] == "zenoh-usrpwd-acl"
    assert rt["transport_faults"] == 0 and rt["rejected"] == {}
    load = rt["v2v_load"]
    assert load["vehicle_ticks"] == len(heard) == 20 * 300
    assert load["states_heard_max"] == max(heard) < 19
    assert math.isclose(load["states_heard_per_vehicle_tick"], float(np.mean(heard)))
