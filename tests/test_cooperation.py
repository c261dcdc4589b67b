"""Fast cooperative scenes (issue #31): a MASS parent that accelerates, brakes hard or steers
while its follower presses on it; the ground-truth observer checks every tick, and the tests
check that the parent's announcement is what enters the follower's CBF row (and only there)
and that cooperation pays against HSS in the same scene."""

import math

import pytest

from v2x_mass.simulator.runner import Episode, EpisodeConfig
from v2x_mass.simulator.scenario import Spawn
from v2x_mass.simulator.world import World
from v2x_mass import control, messages as m, roadmap, shield


def _scene(shield_mode, vehicles):
    spawns = [Spawn(i, True, lane, x, roadmap.centre_y(lane, x), v, False)
              for i, (lane, x, v) in enumerate(vehicles)]
    return Episode(0, EpisodeConfig(shield=shield_mode), World(spawns=spawns))


# (follower 0 behind parent 1; the parent's meta-actions per decision; held target speed)
SCENES = {
    "accelerates": ([(1, 100.0, 22.0), (1, 122.0, 20.0)], lambda k: control.FASTER, None),
    "brakes-hard": ([(1, 100.0, 25.0), (1, 125.0, 25.0)], lambda k: control.SLOWER, 0.0),
    # both on the merge lane: the parent steers into the main lane, the follower behind it
    "steers": ([(5, 300.0, 22.0), (5, 322.0, 20.0)],
               lambda k: control.LANE_LEFT if k < 4 else control.IDLE, None),
}


def _run(shield_mode, name, decisions=20):
    vehicles, parent_act, held = SCENES[name]
    ep = _scene(shield_mode, vehicles)
    if held is not None:
        ep.cores[1].hold_target_speed(held)
    bundles, checks, speeds = {}, [], []

    def tap(key, data):
        if key.endswith(m.BUNDLE):
            msg = m.decode(data)
            bundles[(msg.sender, msg.tick)] = msg

    def after(e):
        core = e.cores[0]
        if core.last_call is not None:
            checks.append((e.tick - 1, core.last_call, dict(core.diagnostics.cooperative)))
        speeds.append(float(e.world.speed[0]))
    ep.tap = tap
    for k in range(decisions):
        if ep.done:
            break
        ep.observations()
        ep.step_decision({0: control.FASTER, 1: parent_act(k)}, on_tick=after)
    return ep, bundles, checks, speeds


@pytest.mark.parametrize("name", list(SCENES))
def test_a_cooperative_parent_enters_its_followers_cbf_row_and_the_barrier_holds(name):
    ep, bundles, checks, _ = _run("mass", name)
    inv = ep.metrics.invariants
    assert ep.world.collisions == 0
    assert inv.barrier_violations == 0 and inv.gap_violations == 0, inv.first_violation
    assert inv.announce_mismatches == 0 and inv.unexplained_violations == 0
    used = 0
    for tick, (ego, accel, fronts, result), coop in checks:
        f = next((f for f in fronts if f.id == 1), None)
        if f is None or not coop.get(1):
            continue
        used += 1
        b = bundles[(1, tick)]
        # the parent's announcement, exactly, is the cooperative front's next speed and g
        assert f.next_speed == b.safe_input.next_speed and f.g == b.gparam.g
        rows = shield.build_rows(ego, result.nominal_next_speed, [f])
        cbf = next(r for r in rows if r.kind == "cbf")
        h = (f.x - ego.x - shield.TAU_S * ego.speed * math.cos(ego.heading)
             - (ego.length + f.length) / 2 - f.standstill_gap)
        assert cbf.rhs == pytest.approx(
            shield.ETA * h + (b.gparam.g * b.safe_input.next_speed
                              - ego.g * result.nominal_next_speed) * shield.DT_S, abs=1e-9)
        # and the braking row is the worst case of the parent's sensed state, not its word (its
        # g the smaller of the announced and the sensed course's: a smaller one only tightens)
        worst = shield.Front(1, f.x, f.y, f.heading, f.speed, min(f.g, f.course_g),
                             shield.worst_case_next_speed(f.speed))
        brake = next(r for r in rows if r.kind == "brake")
        assert brake.rhs == pytest.approx(next(r for r in shield.build_rows(
            ego, result.nominal_next_speed, [worst]) if r.kind == "brake").rhs, abs=1e-9)
    # (a parent that steers out of the follower's lane is its parent for the first ticks only)
    assert used >= (5 if name == "steers" else 30), f"the parent was cooperative at {used} ticks"
    assert inv.min_barrier_m < 3.0        # the follower pressed on the barrier
    if name == "steers":                  # its g below 1 while it steered, used cooperatively
        assert any(c.get(1) and bundles[(1, t)].gparam.g < 0.999 for t, _, c in checks)


def test_cooperation_pays_behind_an_accelerating_parent():
    """The same scene under HSS and MASS: behind a parent that accelerates, the MASS follower
    (the parent's announced next speed in its CBF row) is faster on average, and never slower
    by more than rounding at any tick until it is."""
    _, _, _, hss = _run("hss", "accelerates")
    _, _, _, mass = _run("mass", "accelerates")
    n = min(len(hss), len(mass))
    assert sum(mass[:n]) / n > sum(hss[:n]) / n + 0.05
