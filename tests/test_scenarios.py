"""Constructed scenes: the shield's behaviour in the situations that matter."""

import pytest

from v2x_mass.simulator.metrics import headways
from v2x_mass.simulator.runner import Episode, EpisodeConfig
from v2x_mass.simulator.scenario import Spawn
from v2x_mass import control, roadmap
from v2x_mass.shield import OBSTACLE_STOP_GAP_M


def _episode(vehicles, shield="mass"):
    spawns = [Spawn(i, True, lane, x, roadmap.centre_y(lane, x), v, lane in (3, 4, 5))
              for i, (lane, x, v) in enumerate(vehicles)]
    from v2x_mass.simulator.world import World
    return Episode(0, EpisodeConfig(shield=shield), World(spawns=spawns))


def _run(ep, actions_fn, decisions, forced=None):
    """Run decisions; `forced` {id: accel} overrides a CAV's command after the shield (a
    misbehaving leader the followers cannot know about)."""
    mins = []
    if forced:
        end = ep.end_tick

        def misbehave(commands, *reports):
            end({i: (forced.get(i, c[0]), c[1]) for i, c in commands.items()}, *reports)
        ep.end_tick = misbehave
    for k in range(decisions):
        ep.step_decision(actions_fn(k), on_tick=lambda e: mins.append(headways(e.world).min()))
        if ep.done:
            break
    return min(mins)


def _assert_invariants(ep):
    """The proven invariants at every tick, not only the outcome: the braking barrier and the
    gap on ground truth, and every announced next speed applied by the world."""
    inv = ep.metrics.invariants
    assert inv.barrier_violations == 0, inv.first_violation
    assert inv.gap_violations == 0 and inv.min_barrier_m >= 0.0
    assert inv.announce_mismatches == 0 and inv.unexplained_violations == 0


@pytest.mark.parametrize("shield", ["hss", "mass"])
def test_leader_brakes_at_the_maximum(shield):
    ep = _episode([(0, 100.0, 25.0), (0, 125.0, 25.0), (0, 150.0, 25.0)], shield)
    # the leader (id 2) brakes to standstill: a scripted driver holds its target at 0 m/s
    def acts(k):
        return {0: control.FASTER, 1: control.FASTER, 2: control.SLOWER}
    ep.cores[2].hold_target_speed(0.0)
    h = _run(ep, acts, 60)
    assert ep.world.collisions == 0 and h >= 0.5
    assert ep.world.speed[2] < 1.0
    _assert_invariants(ep)
    # the followers pressed against the barrier (FASTER behind a braking leader)
    assert ep.metrics.invariants.min_barrier_m < 1.0


@pytest.mark.parametrize("shield", ["hss", "mass"])
def test_closing_fast_on_a_braking_front_keeps_the_barrier(shield):
    # 30 m/s behind a 12 m/s front that brakes to standstill: closing faster than tau b
    ep = _episode([(0, 100.0, 30.0), (0, 175.0, 12.0)], shield)
    ep.cores[1].hold_target_speed(0.0)
    _run(ep, lambda k: {0: control.FASTER, 1: control.SLOWER}, 40)
    assert ep.world.collisions == 0
    _assert_invariants(ep)
    assert ep.metrics.invariants.min_barrier_m < 2.5   # the bound's conservatism at speed


def test_a_leader_breaking_its_announcement_is_detected():
    """A leader that brakes harder than it announced is counted by the observer and seen by its
    follower (announce-vs-sensed); the follower's barrier holds: it takes every front worst case
    whatever it announced (`shield.barrier_terms`): the scene starts inside the barrier, and
    every violation is one the follower's shield reported (strongest braking)."""
    ep = _episode([(0, 100.0, 25.0), (0, 119.0, 25.0)], "mass")
    _run(ep, lambda k: {0: control.FASTER, 1: control.IDLE}, 6, forced={1: -12.5})
    inv = ep.metrics.invariants
    assert inv.announce_mismatches > 0
    assert inv.unexplained_violations == 0 and ep.world.collisions == 0
    assert not ep.cores[0].trusted(1)


@pytest.mark.parametrize("shield", ["hss", "mass"])
def test_cut_in_from_the_ramp(shield):
    # a ramp CAV at the start of the merge lane, main-road CAVs alongside and behind it
    ep = _episode([(0, 280.0, 25.0), (0, 312.0, 25.0), (5, 330.0, 22.0), (1, 350.0, 25.0)], shield)
    h = _run(ep, lambda k: {0: control.FASTER, 1: control.FASTER, 2: control.LANE_LEFT,
                            3: control.IDLE}, 40)
    assert ep.world.collisions == 0 and h >= 0.5
    assert ep.world.merge_percent() == 100.0
    _assert_invariants(ep)


@pytest.mark.parametrize("shield", ["hss", "mass"])
def test_simultaneous_lane_changes(shield):
    ep = _episode([(5, 325.0, 22.0), (5, 350.0, 22.0), (5, 375.0, 22.0), (0, 290.0, 25.0),
                   (1, 335.0, 25.0)], shield)
    h = _run(ep, lambda k: {i: control.LANE_LEFT for i in range(5)}, 60)
    assert ep.world.collisions == 0 and h >= 0.5
    assert ep.world.merge_percent() > 0
    _assert_invariants(ep)


def test_ramp_cav_stops_at_the_obstacle_and_restarts_when_a_gap_opens():
    # the ramp CAV idles towards the obstacle while a platoon passes on the main road
    platoon = [(0, 250.0 - 21.0 * k, 20.0) for k in range(6)]   # spaced at their barrier
    ep = _episode([(5, 340.0, 20.0)] + platoon, "mass")
    stopped_at = None
    for k in range(100):
        # idle until it stands (MASS neighbours yield to a request: asking earlier merges
        # before it ever stops), then ask to merge
        ramp_action = control.IDLE if stopped_at is None else control.LANE_LEFT
        ep.step_decision({0: ramp_action, **{i: control.FASTER for i in range(1, 7)}})
        assert ep.world.collisions == 0
        _assert_invariants(ep)
        if stopped_at is None and ep.world.speed[0] < 0.5:
            stopped_at = float(ep.world.x[0])
        if ep.done:
            break
    assert stopped_at is not None, "the ramp CAV never stopped"
    gap = roadmap.OBSTACLE_X_M - 1.0 - stopped_at - 2.5
    assert gap >= OBSTACLE_STOP_GAP_M - 0.5
    assert not roadmap.is_ramp(int(ep.world.lane[0])), "it never merged"
    assert ep.world.x[0] > roadmap.OBSTACLE_X_M
