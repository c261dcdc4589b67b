"""The sans-IO vehicle core: cooperative vs worst-case parents, bad input."""

import math

import msgspec
import pytest

from v2x_mass import roadmap, shield
from v2x_mass.messages import SafeInput, State
from v2x_mass.vehicle import Observed, VehicleCore


def _obs(i, x, lane=1, speed=20.0, y=0.0):
    return Observed(i, x, y, 0.0, speed, 0.0, lane)


def _tick(deliver: bool):
    leader, follower = VehicleCore(1, "mass"), VehicleCore(2, "mass")
    a, b = _obs(1, 360.0), _obs(2, 330.0)
    st1 = leader.sense(5, a, [b])
    st2 = follower.sense(5, b, [a])
    leader.on_message(st2)
    follower.on_message(st1)
    assert leader.prepare() == ()
    _, si, gp = leader.resolve()
    parents = follower.prepare()
    assert parents == (1,)
    if deliver:
        follower.on_message(si)
        follower.on_message(gp)
    follower.resolve()
    return follower.diagnostics


def test_parent_messages_used_cooperatively_or_worst_case():
    assert _tick(True).cooperative[1] is True
    missing = _tick(False)
    assert missing.cooperative[1] is False         # worst case for that parent only
    assert missing.feasible


def test_stale_tick_messages_are_ignored():
    core = VehicleCore(2, "mass")
    core.sense(7, _obs(2, 330.0), [_obs(1, 360.0)])
    from v2x_mass.messages import SafeInput
    core.on_message(SafeInput(x=0.0, y=0.0, sender=1, tick=6, seq=1, send_time=0.4, accel=6.0, next_speed=30.0,
                              steering=0.0))
    assert core.inputs == {}


def test_bad_input_unknown_lane_and_nan():
    core = VehicleCore(2, "hss")
    with pytest.raises(shield.ShieldInputError, match="unknown lane"):
        core.sense(0, _obs(2, 10.0, lane=roadmap.N_LANES), [])
    with pytest.raises(shield.ShieldInputError, match="non-finite"):
        core.sense(0, _obs(2, float("nan")), [])
    with pytest.raises(ValueError, match="unknown shield"):
        VehicleCore(1, "magic")


def test_a_lane_change_request_survives_an_abort():
    """A merger whose permission is refused keeps announcing the lane its policy requests, so
    that MASS neighbours can yield to it (they trigger on the request, not the post-abort
    target)."""
    from v2x_mass import control
    merger = VehicleCore(2, "mass")
    blocker = _obs(1, 352.0, lane=1, speed=25.0)            # alongside: the permission fails
    merger.sense(5, _obs(2, 350.0, lane=5, speed=25.0, y=4.0), [blocker])
    merger.decide(control.LANE_LEFT)
    merger.prepare()
    merger.resolve()
    assert merger.diagnostics.lane_change not in (None, "ok")   # aborted
    st = merger.sense(6, _obs(2, 351.7, lane=5, speed=25.0, y=4.0), [blocker])
    assert st.target_lane == 1 and merger.targets.lane == 5
    merger.decide(control.IDLE)                               # the policy stops asking
    merger.prepare()
    merger.resolve()
    assert merger.sense(7, _obs(2, 353.4, lane=5, speed=25.0, y=4.0), [blocker]).target_lane == 5


def test_yield_rows_are_cbf_only_with_the_derived_buffer():
    from v2x_mass.dynamics import A_MAX_MPS2, DT_S
    rear = VehicleCore(1, "mass")
    rear.on_message(State(sender=2, tick=4, seq=1, send_time=4 * DT_S, x=340.0, y=4.0,
                          heading=0.0, speed=25.0, course=0.0, lane=5, hl_action=0,
                          target_lane=1))
    rear.sense(5, _obs(1, 320.0, lane=1, speed=25.0), [_obs(2, 341.7, lane=5, speed=25.0, y=4.0)])
    rear.prepare()
    rear.resolve()
    (y,) = [f for f in rear.last_call[2] if f.role == "yield"]
    assert y.optional and not y.barrier
    # the merger's permission at the yield equilibrium: one tick of +a_max, the half diagonals
    # of the barrier's gap against the CBF row's half lengths, and the slack
    expected = (0.5 * A_MAX_MPS2 * DT_S + 2 * (math.hypot(5.0, 2.0) / 2 - 2.5)
                + shield.YIELD_SLACK_M)
    assert y.standstill_gap == pytest.approx(shield.STANDSTILL_GAP_M + expected)
    rows = [r for r in shield.build_rows(rear.last_call[0], 25.0, [y])]
    assert [r.kind for r in rows] == ["cbf"]
    assert rear.diagnostics.counts()["yield_rows"] == 1


def test_driving_the_core_out_of_order_is_a_protocol_error():
    from v2x_mass import control
    from v2x_mass.vehicle import Phase, ProtocolError
    core = VehicleCore(1, "mass")
    with pytest.raises(ProtocolError, match=r"'prepare' in phase 'idle'") as e:
        core.prepare()
    assert e.value.event == "prepare" and e.value.phase is Phase.IDLE
    with pytest.raises(ProtocolError, match="'observation' in phase 'idle'"):
        core.observation()
    state = core.sense(0, _obs(1, 100.0), [])
    assert core.phase is Phase.HEARING
    with pytest.raises(ProtocolError, match="'resolve' in phase 'hearing'; it takes it in parents"):
        core.resolve()
    with pytest.raises(ProtocolError, match="'sense' in phase 'hearing'"):
        core.sense(1, _obs(1, 101.0), [])
    si = SafeInput(x=0.0, y=0.0, sender=2, tick=0, seq=1, send_time=0.0, accel=0.0, next_speed=20.0, steering=0.0)
    with pytest.raises(ProtocolError, match="'hear SafeInput' in phase 'hearing'"):
        core.hear(si)                       # a parent's input before the parents are known
    core.hear(msgspec.structs.replace(state, sender=2))
    core.states_in()
    with pytest.raises(ProtocolError, match="'hear State' in phase 'deciding'"):
        core.hear(msgspec.structs.replace(state, sender=3))     # after the States closed
    assert core.observation().shape == (30,) and core.decision_due
    core.decide(control.FASTER)
    core.prepare()
    with pytest.raises(ProtocolError, match="'decide' in phase 'parents'"):
        core.decide(control.IDLE)
    core.hear(si)
    core.resolve()
    with pytest.raises(ProtocolError, match="'prepare' in phase 'resolved'"):
        core.prepare()
    core.sense(1, _obs(1, 101.0), [])      # the next tick
    assert core.phase is Phase.HEARING and not core.decision_due


def test_a_bad_sensing_leaves_the_phase_unchanged():
    from v2x_mass.vehicle import Phase
    core = VehicleCore(1, "mass")
    with pytest.raises(shield.ShieldInputError):
        core.sense(0, _obs(1, float("nan")), [])
    assert core.phase is Phase.IDLE


def test_a_parent_is_used_cooperatively_only_after_a_quiet_second():
    """MASS degrades to HSS on a flaky link: after a tick with the parent's input missing, the
    follower treats that parent worst case for LINK_QUIET_TICKS ticks even when its messages
    come, then cooperates again."""
    from v2x_mass.vehicle import LINK_QUIET_TICKS
    leader, follower = VehicleCore(1, "mass"), VehicleCore(2, "mass")
    coop = []
    for tick in range(40):
        a, b = _obs(1, 360.0 + 20.0 * tick / 15), _obs(2, 330.0 + 20.0 * tick / 15)
        st1, st2 = leader.sense(tick, a, [b]), follower.sense(tick, b, [a])
        leader.hear(st2)
        follower.hear(st1)
        leader.prepare()
        _, si, gp = leader.resolve()
        assert follower.prepare() == (1,)
        if tick != 10:                      # the only loss
            follower.hear(si)
            follower.hear(gp)
        follower.resolve()
        coop.append(follower.diagnostics.cooperative[1])
    assert all(coop[:10])
    assert not any(coop[10:11 + LINK_QUIET_TICKS])
    assert all(coop[11 + LINK_QUIET_TICKS:])


def _merger_tick(core, tick, merger, seen, msgs=()):
    from v2x_mass import control
    core.sense(tick, merger, seen)
    core.states_in()
    if core.decision_due:
        core.decide(control.LANE_LEFT)
    parents = core.prepare()
    for msg in msgs:
        if msg.sender in parents:
            core.hear(msg)
    core.resolve()
    return parents


def _gap_for(ego_v, front_v, front_next):
    """The centre distance at which a merger braking at the maximum is just safe behind an
    adjacent front whose next speed is front_next (scene set-up, by bisection)."""
    from v2x_mass.dynamics import DT_S
    lo, hi = 5.0, 200.0
    for _ in range(60):
        mid = (lo + hi) / 2
        f = shield.Front(2, 360.0 + mid, 0.0, 0.0, front_v, 1.0, front_next)
        gap = shield.next_gap(360.0, ego_v, 1.0, 5.0, 2.0, f)
        ok = shield.braking_barrier(gap, max(0.0, ego_v - 12.5 * DT_S), front_next,
                                    shield.STANDSTILL_GAP_M) >= 0
        lo, hi = (lo, mid) if ok else (mid, hi)
    return hi


def test_the_mass_permission_never_takes_the_adjacent_front_at_its_word():
    """A merger closing fast on an adjacent front, at a gap between the front's worst case and
    its announced input: refused, and the lane change aborted, although the front (a parent)
    announces it keeps its speed. A front that announced so and then braked at the maximum would
    leave the merger inside its braking barrier; the permission takes it worst case (as HSS)."""
    from v2x_mass.messages import GParam
    worst = shield.worst_case_next_speed(20.0)
    d = (_gap_for(30.0, 20.0, worst) + _gap_for(30.0, 20.0, 20.0)) / 2   # between the two
    merger = _obs(1, 360.0, lane=5, speed=30.0, y=4.0)
    front = _obs(2, 360.0 + d, lane=1, speed=20.0)
    msgs = (SafeInput(x=0.0, y=0.0, sender=2, tick=0, seq=1, send_time=0.0, accel=0.0, next_speed=20.0,
                      steering=0.0), GParam(x=0.0, y=0.0, sender=2, tick=0, seq=2, send_time=0.0, g=1.0))
    for mode in ("mass", "hss"):
        core = VehicleCore(1, mode)
        _merger_tick(core, 0, merger, [front], msgs)
        assert core.diagnostics.lane_change == "adjacent-front" and core.targets.lane == 5
        assert all(f.role != "target-front" for f in core.last_call[2])   # it stays in lane
    # and at a gap the worst case allows, it goes
    ok = VehicleCore(1, "mass")
    _merger_tick(ok, 0, merger, [_obs(2, 360.0 + _gap_for(30.0, 20.0, worst) + 0.5, lane=1,
                                      speed=20.0)], msgs)
    assert ok.diagnostics.lane_change == "ok" and ok.targets.lane == 1


def test_a_yielding_rear_commits_not_to_accelerate_and_the_merger_takes_it_at_its_word():
    from v2x_mass import control
    from v2x_mass.dynamics import DT_S
    rear = VehicleCore(2, "mass")
    # a merger 30 m ahead at 18 m/s: the yield row binds within the rear's feasible speeds
    merger_state = State(sender=1, tick=0, seq=1, send_time=0.0, x=360.0, y=4.0, heading=0.0,
                         speed=18.0, course=0.0, lane=5, hl_action=0, target_lane=1)
    rear.sense(0, _obs(2, 330.0, lane=1, speed=21.0), [_obs(1, 360.0, lane=5, speed=18.0, y=4.0)])
    rear.hear(merger_state)
    rear.states_in()
    rear.decide(control.FASTER)
    rear.prepare()
    rear.resolve()
    assert rear.yielding                                   # its yield row bound
    st = rear.sense(1, _obs(2, 331.4, lane=1, speed=20.9), [])
    assert st.speed_cap == pytest.approx(20.9)
    # the merger gives up: no yield row now, the rear is free to accelerate but committed
    rear.hear(msgspec.structs.replace(merger_state, tick=1, seq=2, send_time=DT_S, x=361.2,
                                      hl_action=1, target_lane=5))
    rear.states_in()
    rear.prepare()
    (_, _), si, _ = rear.resolve()
    assert not any(f.role == "yield" for f in rear.last_call[2])
    assert si.next_speed == pytest.approx(20.9)            # honoured, though FASTER
    # a merger whose rear check fails at +6 m/s^2 but holds at the rear's committed speed
    gap_next = 15.3                                        # between 5.2 + 0.5 * 20 and + 20.4
    dx = gap_next + math.hypot(5.0, 2.0)                  # plus the two half diagonals
    merger = _obs(1, 360.0, lane=5, speed=20.0, y=4.0)
    back = _obs(3, 360.0 - dx, lane=1, speed=20.0)
    for cap, reason in ((None, "adjacent-rear"), (20.0, "ok")):
        core = VehicleCore(1, "mass")
        core.sense(0, merger, [back])
        core.hear(State(sender=3, tick=0, seq=1, send_time=0.0, x=back.x, y=0.0, heading=0.0,
                        speed=20.0, course=0.0, lane=1, hl_action=3, target_lane=1,
                        speed_cap=cap))
        core.states_in()
        core.decide(control.LANE_LEFT)
        core.prepare()
        core.resolve()
        assert core.diagnostics.lane_change == reason, cap
        assert core.sense(1, merger, [back]).speed_cap is None    # it never yielded


# -- lane-change permission edge cases (issue #31) --------------------------------------------

def _rear_state(tick, x, cap):
    return State(sender=3, tick=tick, seq=tick + 1, send_time=0.0, x=x, y=0.0, heading=0.0,
                 speed=20.0, course=0.0, lane=1, hl_action=3, target_lane=1, speed_cap=cap)


def _merge_with_rear(tick, back_x, states):
    """A merger at 360 m on the ramp asking LANE_LEFT, with a rear in the target lane."""
    from v2x_mass import control
    core = VehicleCore(1, "mass")
    for st in states[:-1]:         # earlier ticks' States, heard on their own ticks
        core.sense(st.tick, _obs(1, 360.0, lane=5, y=4.0), [_obs(3, back_x, lane=1)])
        core.hear(st)
        core.states_in()
        core.prepare()
        core.resolve()
    core.sense(tick, _obs(1, 360.0, lane=5, y=4.0), [_obs(3, back_x, lane=1)])
    core.hear(states[-1])
    core.states_in()
    if core.decision_due:
        core.decide(control.LANE_LEFT)
    core.prepare()
    core.resolve()
    return core


def test_a_stale_yield_commitment_is_not_trusted():
    """A rear's commitment is for the tick it was stated in: at the next tick, with no new
    State, the merger takes the rear at +6 m/s^2 again and is refused."""
    dx = 15.3 + math.hypot(5.0, 2.0)
    fresh = _merge_with_rear(0, 360.0 - dx, [_rear_state(0, 360.0 - dx, 20.0)])
    assert fresh.diagnostics.lane_change == "ok"
    # the commitment came one tick before; this tick's State (none arrives) is missing
    stale = _merge_with_rear(3, 360.0 - dx, [_rear_state(2, 360.0 - dx, 20.0),
                                              _rear_state(2, 360.0 - dx, 20.0)])
    assert stale.diagnostics.lane_change == "adjacent-rear"


def test_the_permission_holds_exactly_at_its_threshold():
    """The core's permission flips where the shield's exact barrier does, for the merger's own
    g (its steering into the target lane) and the front's worst case: 1 um beyond the threshold
    it goes, 1 mm short it is refused (no tolerance beyond the barrier's rounding allowance)."""
    from v2x_mass import control
    from v2x_mass.dynamics import DT_S, course_cos
    worst = shield.worst_case_next_speed(20.0)
    g = course_cos(0.0, control.steering_control(1, 360.0, 4.0, 0.0, 30.0))
    lo, hi = 5.0, 200.0
    for _ in range(60):
        mid = (lo + hi) / 2
        f = shield.Front(2, 360.0 + mid, 0.0, 0.0, 20.0, 1.0, worst)
        gap = shield.next_gap(360.0, 30.0, g, 5.0, 2.0, f)
        ok = shield.braking_barrier(gap, max(0.0, 30.0 - 12.5 * DT_S), worst,
                                    shield.STANDSTILL_GAP_M) >= 0
        lo, hi = (lo, mid) if ok else (mid, hi)
    merger = _obs(1, 360.0, lane=5, speed=30.0, y=4.0)
    at = VehicleCore(1, "mass")
    _merger_tick(at, 0, merger, [_obs(2, 360.0 + hi + 1e-6, lane=1, speed=20.0)])
    assert at.diagnostics.lane_change == "ok"
    short = VehicleCore(1, "mass")
    _merger_tick(short, 0, merger, [_obs(2, 360.0 + hi - 1e-3, lane=1, speed=20.0)])
    assert short.diagnostics.lane_change == "adjacent-front"


def test_the_permission_assumes_the_merger_brakes_at_the_maximum_for_its_rear():
    """The rear's check puts the merger at its strongest braking (the worst case for the rear):
    a rear closing at 10 m/s that would be safe behind a merger keeping its speed, but not
    behind one braking, refuses the merge."""
    from v2x_mass import control
    from v2x_mass.dynamics import A_MAX_MPS2, DT_S
    from v2x_mass.dynamics import course_cos
    rear_next = 30.0 + A_MAX_MPS2 * DT_S
    d0 = shield.STANDSTILL_GAP_M
    g = course_cos(0.0, control.steering_control(1, 360.0, 4.0, 0.0, 20.0))  # the merger's

    def ok_at(dx, merger_next):
        me = shield.Front(1, 360.0, 4.0, 0.0, 20.0, g, merger_next)
        gap = shield.next_gap(360.0 - dx, 30.0, 1.0, 5.0, 2.0, me)
        return shield.braking_barrier(gap, rear_next, g * merger_next, d0) >= 0.0
    dx = next(x / 100 for x in range(1000, 8000) if ok_at(x / 100, 20.0))
    assert not ok_at(dx, shield.worst_case_next_speed(20.0))
    core = VehicleCore(1, "mass")
    back = Observed(3, 360.0 - dx, 0.0, 0.0, 30.0, 0.0, 1)
    core.sense(0, _obs(1, 360.0, lane=5, speed=20.0, y=4.0), [back])
    core.states_in()
    core.decide(control.LANE_LEFT)
    core.prepare()
    core.resolve()
    assert core.diagnostics.lane_change == "adjacent-rear"


def test_a_permitted_lane_change_keeps_the_target_lanes_front_as_a_row():
    """While a permitted lane change is under way the adjacent leader in the target lane is a
    front of the shield (role target-front, a braking-barrier row)."""
    worst = shield.worst_case_next_speed(20.0)
    d = _gap_for(20.0, 20.0, worst) + 3.0
    core = VehicleCore(1, "mass")
    _merger_tick(core, 0, _obs(1, 360.0, lane=5, speed=20.0, y=4.0),
                 [_obs(2, 360.0 + d, lane=1, speed=20.0)])
    assert core.diagnostics.lane_change == "ok" and core.targets.lane == 1
    fronts = {f.id: f for f in core.last_call[2]}
    assert fronts[2].role == "target-front" and fronts[2].barrier
    rows = shield.build_rows(core.last_call[0], core.last_call[0].speed, [fronts[2]])
    assert any(r.kind == "brake" for r in rows)


@pytest.mark.parametrize("cfg", [
    {},                                                    # sensing on, perfect channel
    {"sensing_range": 0.0},                                # V2V only: every CAV by its State
    {"sensing_range": 60.0, "faults": "drop=0.3,latency=90ms"},   # old States, aged
    {"faults": "range=120m"},                              # radios that do not reach all
    {"profile": "paper"},
], ids=["sensing", "v2v-only", "short-sensing-lossy", "radio-range", "paper"])
def test_parent_candidates_cover_every_parent_prepare_names(cfg, monkeypatch):
    """The agent listens for bundles only from its core's `parent_candidates` of the tick
    (computed before the States arrive): every parent `prepare` then names must be among them,
    in random-policy episodes (lane changes, cut-ins, overtakes), with and without sensing,
    over lossy links and limited radios. And the rule is narrow: with sensing on it names
    about two CAVs a tick, not all of them."""
    from v2x_mass.policy import RandomPolicy
    from v2x_mass.simulator.runner import Episode, EpisodeConfig, run_episode

    seen = {"ticks": 0, "parents": 0, "candidates": 0, "missed": []}
    sense, prepare = VehicleCore.sense, VehicleCore.prepare

    def sense_then_candidates(self, tick, own, others):
        st = sense(self, tick, own, others)
        self._candidates = self.parent_candidates(CAVS)
        seen["ticks"] += 1
        seen["candidates"] += len(self._candidates)
        return st

    def prepare_checked(self):
        parents = prepare(self)
        seen["parents"] += len([p for p in parents if p in CAVS])
        seen["missed"] += [(self.id, self.tick, p) for p in parents
                           if p in CAVS and p not in self._candidates]
        return parents

    monkeypatch.setattr(VehicleCore, "sense", sense_then_candidates)
    monkeypatch.setattr(VehicleCore, "prepare", prepare_checked)
    config = EpisodeConfig(shield="mass", **cfg)
    for seed in range(4):
        CAVS = frozenset(Episode(seed, config).world.cav_ids)   # read by the wrappers above
        run_episode(seed, config, RandomPolicy())
    assert seen["missed"] == []
    assert seen["parents"] > 0.5 * seen["ticks"]        # the check had parents to check
    if not cfg or "profile" in cfg:
        assert seen["candidates"] / seen["ticks"] < 3.0


@pytest.mark.parametrize("cfg", [
    {"shield": "mass"},
    {"shield": "mass", "sensing_range": 0.0, "faults": "drop=0.3,latency=uniform:5ms:40ms"},
    {"shield": "mass", "sensing_range": 60.0, "faults": "drop=0.3,latency=90ms,range=120m"},
    {"shield": "hss", "faults": "drop=0.2"},
    {"shield": "mass", "profile": "paper", "faults": "drop=0.3"},
], ids=["mass", "v2v-only-lossy", "short-sensing-late-short-radio", "hss", "paper"])
def test_hearing_only_the_states_a_core_needs_changes_nothing(cfg, monkeypatch):
    """A driver hears only the States of `state_needs` (and catches a sender up when it becomes
    needed): random-policy episodes give the digests of cores that hear every State."""
    from v2x_mass.policy import RandomPolicy
    from v2x_mass.simulator.runner import EpisodeConfig, run_episode

    config = EpisodeConfig(**cfg)
    lazy = [run_episode(s, config, RandomPolicy()).digest for s in range(3)]
    monkeypatch.setattr(VehicleCore, "state_needs",
                        lambda self, cavs: frozenset(j for j in cavs if j != self.id))
    assert [run_episode(s, config, RandomPolicy()).digest for s in range(3)] == lazy
