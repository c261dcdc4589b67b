"""The paper profile (`--profile paper`): the paper-time HSS/MASS against hand-built scenes and
against shield calls recorded in the authors' env.

Parity with the reference's numbers (spec §3.5's live QP dump, and the recorded calls), the
lane-change permission's truth table, the `constrain_adj` hysteresis, the standstill and
first-tick switches, and the vehicle core running the profile (abort at any time, parents, no
promise claimed).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from v2x_mass import control, paper_shield as ps
from v2x_mass.dynamics import DT_S
from v2x_mass.messages import Observed, SafeInput, GParam
from v2x_mass.vehicle import VehicleCore


def scene(mode="mass", x=0.0, speed=25.0, heading=0.0, a=0.0, leader=None, adjacent=None,
          rear=None, constrain=False, trap=True, eta=ps.ETA):
    off = ps.VIRTUAL_OFFSET_M
    return ps.Scene(mode, x, speed, speed * math.cos(heading), 1.0, a,
                    leader or ps.virtual(x + off), adjacent or ps.virtual(x + off),
                    rear or ps.virtual(x - off), constrain, trap, eta)


def test_the_reference_qp_dump_is_reproduced():
    """Spec §3.5: MASS, constrain_adj on, eta 0.03125. The dump lists x, u_ma, d, q, G and h;
    the adjacent leader's g(x_o) is not listed, 0.8173 (cos of its heading -0.556 plus its slip
    angle) is what makes h[3]; every other number is the formula's."""
    speed = 10.4682                     # v_max - v_min = 1.2333 and v_ll - v_min = 0.7811
    vx = speed * math.cos(-0.006)
    s = ps.Scene("mass", 319.32, speed, vx, 1.0, (10.416 - vx) / DT_S,
                 ps.Other(393.77, 1.368, 0.0, 1.0), ps.Other(378.21, 5.254, 0.0, 0.8173),
                 ps.virtual(138.32), constrain_adj=True, eta=0.03125)
    pr = ps.problem(s)
    assert pr.v_ll == pytest.approx(10.416)
    assert [r.coef for r in pr.rows] == pytest.approx([0.0667, 0.0667], abs=1e-4)
    assert pr.h["lon"] - (393.77 - 319.32) == pytest.approx(-15.44, abs=5e-3)        # q_lon
    assert pr.h["lona"] - (378.21 - 319.32) == pytest.approx(-17.45, abs=5e-3)       # q_lona
    assert pr.h["lonr"] - (319.32 - 138.32) == pytest.approx(-10.70, abs=5e-3)       # q_lonr
    h = [pr.rows[0].rhs, pr.hi, -pr.lo, pr.rows[1].rhs]
    assert h == pytest.approx([1.2407, 0.4522, 0.7811, 0.8867], abs=1e-3)
    # without constrain_adj there is no row 4 and no ADJ_BUFFER in h_lona
    free = ps.problem(ps.Scene(**{**{f: getattr(s, f) for f in s.__slots__},
                                  "constrain_adj": False}))
    assert len(free.rows) == 1
    assert free.h["lona"] - pr.h["lona"] == pytest.approx(ps.ADJ_BUFFER_M)


def test_hss_moves_fronts_by_their_worst_case_displacement():
    s = scene("hss", leader=ps.Other(40.0, 20.0), rear=ps.Other(-40.0, 20.0))
    pr = ps.problem(s)
    assert pr.moves["lon"] == pytest.approx(20.0 * DT_S - 0.5 * 12.5 * DT_S ** 2)
    assert pr.moves["lonr"] == pytest.approx(20.0 * DT_S + 0.5 * 6.0 * DT_S ** 2)
    m = ps.problem(scene("mass", leader=ps.Other(40.0, 20.0, accel=-3.0, g=0.9)))
    assert m.moves["lon"] == pytest.approx(0.9 * (20.0 - 3.0 * DT_S) * DT_S)


def test_the_qp_keeps_the_cbf_row_and_the_bounds():
    # a slower leader close ahead: the row binds below the nominal speed
    r = ps.solve(scene("hss", a=6.0, leader=ps.Other(33.0, 20.0)))
    assert "lon" in r.active and r.slack == 0.0
    assert r.next_vx < 25.0 + 6.0 * DT_S
    pr = ps.problem(scene("hss", a=6.0, leader=ps.Other(33.0, 20.0)))
    nxt = pr.h["lon"] + pr.moves["lon"] - r.next_vx * DT_S
    assert nxt >= (1 - ps.ETA) * pr.h["lon"] - 1e-9
    # a leader far too close: infeasible, strongest braking and a slack (the reference's eps)
    r = ps.solve(scene("hss", leader=ps.Other(8.0, 0.0)))
    assert r.slack > 0 and r.next_vx == pytest.approx(25.0 - 12.5 * DT_S)


@pytest.mark.parametrize("case, adjacent, rear, reason", [
    ("all safe and invariant", ps.Other(40.0, 25.0), ps.Other(-40.0, 25.0), "ok"),
    ("h_lona < 0", ps.Other(15.0, 35.0), None, "adjacent-front"),
    ("h_lona >= 0, not invariant", ps.Other(23.5, 15.0), None, "adjacent-front"),
    ("h_lona < 0 though growing", ps.Other(20.0, 45.0), None, "adjacent-front"),
    ("h_lonr < 0", None, ps.Other(-15.0, 10.0), "adjacent-rear"),
    ("h_lonr >= 0, not invariant", None, ps.Other(-30.0, 35.0), "adjacent-rear"),
])
def test_the_permission_truth_table(case, adjacent, rear, reason):
    s = scene("hss", adjacent=adjacent, rear=rear)
    r = ps.solve(s)
    pr = ps.problem(s)
    move = r.next_vx * DT_S
    lona = (pr.h["lona"] >= 0, pr.h["lona"] + pr.moves["lona"] - move
            - (1 - ps.ETA) * pr.h["lona"] >= 0)
    lonr = (pr.h["lonr"] >= 0, pr.h["lonr"] + move - pr.moves["lonr"]
            - (1 - ps.ETA) * pr.h["lonr"] >= 0)
    assert r.reason == reason, (case, pr.h, lona, lonr)
    assert r.lane_change_ok == (all(lona) and all(lonr))
    if case.startswith("h_lona >= 0") or case.startswith("h_lonr >= 0"):
        assert (lona if "lona" in case else lonr) == (True, False)
    if "growing" in case:
        assert lona == (False, True)


def test_constrain_adj_needs_the_last_ticks_invariance_and_a_request():
    ego = Observed(1, 350.0, 0.0, 0.0, 25.0, 0.0, 1)            # main lane, merge section
    oa = Observed(2, 360.0, 4.0, 0.0, 20.0, 0.0, 5)              # merge lane, ahead
    left, idle = control.LANE_LEFT, control.IDLE
    assert ps.constrain_adjacent(True, ego, idle, oa, left)      # it requests the ego's lane
    assert not ps.constrain_adjacent(False, ego, idle, oa, left)  # hysteresis: not invariant
    assert not ps.constrain_adjacent(True, ego, idle, oa, idle)   # nobody requests a lane
    assert not ps.constrain_adjacent(True, ego, idle, oa, None)   # its intent is unknown
    merger = Observed(3, 350.0, 4.0, 0.0, 20.0, 0.0, 5)
    main = Observed(4, 365.0, 0.0, 0.0, 25.0, 0.0, 1)
    assert ps.constrain_adjacent(True, merger, left, main, idle)  # the ego requests its lane
    ob = Observed(-1, 420.0, 4.0, 0.0, 0.0, 0.0, 5, 2.0, 2.0, False)
    assert not ps.constrain_adjacent(True, ego, left, ob, left)   # the obstacle: never


def test_collaborate_adj_is_the_invariance_of_h_lona_at_the_safe_input():
    # adjacent leader well ahead and as fast: invariant
    assert ps.solve(scene("mass", adjacent=ps.Other(60.0, 25.0, 0.0, 1.0))).collaborate_adj
    # close and much slower: h_lona would shrink faster than eta allows
    assert not ps.solve(scene("mass", adjacent=ps.Other(25.0, 5.0, 0.0, 1.0))).collaborate_adj
    # HSS never collaborates, and ignores a constrain flag
    r = ps.solve(scene("hss", adjacent=ps.Other(60.0, 25.0), constrain=True))
    assert not r.collaborate_adj
    assert "lona" not in r.active and len(ps.problem(scene("hss", constrain=True)).rows) == 1


def test_the_standstill_trap_is_a_switch():
    # a stopped MASS CAV with a free road: the paper-time formula cannot restart it
    trapped = ps.solve(scene("mass", speed=0.3, a=6.0, trap=True))
    freed = ps.solve(scene("mass", speed=0.3, a=6.0, trap=False))
    assert trapped.accel < 0.0
    assert freed.accel == pytest.approx(6.0)
    # paper-time HSS takes the acceleration of the speed: no trap
    assert ps.solve(scene("hss", speed=0.3, a=6.0, trap=True)).accel > 0.0


def _core(shield="mass"):
    return VehicleCore(1, shield, profile="paper")


def _tick(core, tick, own, seen, action=None, parents_msgs=()):
    core.sense(tick, own, seen)
    core.states_in()
    if action is not None:
        core.decide(action)
    parents = core.prepare()
    for msg in parents_msgs:
        if msg.sender in parents:
            core.hear(msg)
    return parents, core.resolve()


def test_the_first_ticks_are_unshielded_then_the_leader_is_a_parent():
    core = _core()
    own = Observed(1, 100.0, 0.0, 0.0, 25.0, 0.0, 0)
    lead = Observed(2, 112.0, 0.0, 0.0, 25.0, 0.0, 0)          # 7 m bumper gap: far too close
    for tick in (0, 1):
        parents, ((accel, _), si, _) = _tick(core, tick, own, [lead],
                                             control.IDLE if tick == 0 else None)
        assert parents == () and accel == pytest.approx(0.0)   # nominal (target 25 m/s)
    msgs = (SafeInput(x=0.0, y=0.0, sender=2, tick=2, seq=1, send_time=2 * DT_S, accel=0.0, next_speed=25.0,
                      steering=0.0), GParam(x=0.0, y=0.0, sender=2, tick=2, seq=2, send_time=2 * DT_S, g=1.0))
    parents, ((accel, _), _, _) = _tick(core, 2, own, [lead], None, msgs)
    assert parents == (2,)
    assert accel == pytest.approx(-12.5)                        # now shielded: brakes
    assert core.diagnostics.cooperative == {2: True}


def test_the_core_aborts_a_lane_change_at_any_tick():
    core = _core("hss")
    merger = Observed(1, 360.0, 4.0, 0.0, 20.0, 0.0, 5)
    for tick in (0, 1):
        _tick(core, tick, merger, [], control.LANE_LEFT if tick == 0 else None)
    _tick(core, 2, merger, [])
    assert core.targets.lane == 1 and core.diagnostics.lane_change == "ok"
    rear = Observed(2, 345.0, 0.0, 0.0, 30.0, 0.0, 1)           # a fast rear appears
    _tick(core, 3, merger, [rear])
    assert core.diagnostics.lane_change == "adjacent-rear"
    assert core.targets.lane == 5                               # back to its own lane


def test_an_unknown_profile_is_refused():
    with pytest.raises(ValueError, match="unknown profile 'fast'"):
        VehicleCore(1, "mass", profile="fast")


REFERENCE_CALLS = Path(__file__).parent / "data" / "reference-paper-calls.jsonl"


def reference_scene(r: dict) -> ps.Scene:
    off = ps.VIRTUAL_OFFSET_M

    def other(d, virtual_x):
        if d is None:
            return ps.virtual(virtual_x)
        if "accel" in d:                     # MASS: the parent's applied safe input and g
            return ps.Other(d["x"], d["vx"], d["accel"], d["g"])
        return ps.Other(d["x"], d["vx"])

    return ps.Scene(r["mode"], r["x"], r["speed"], r["vx"], r["g"], r["nominal_accel"],
                    other(r["leader"], r["x"] + off), other(r["adjacent"], r["x"] + off),
                    other(r["adjacent_rear"], r["x"] - off), r["constrain_adj"], True)


def test_the_port_gives_the_reference_calls_outputs():
    """Shield calls recorded in the authors' paper-time env (hkbharath/MARL-MASS at 77c365c,
    `tools/reference_env`: rule and random policies, MASS and HSS, seeds 9200-9207): our
    closed form gives the reference's safe acceleration (cvxopt is off by up to 2.8e-3 m/s^2 at
    a bound), its lane-change permission and its `collaborate_adj`, call by call. The fixture
    holds calls whose adjacent row binds: there the permission is decided within 2e-15 m, and
    without `PERMISSION_TOL_M` the port refuses lane changes the reference allows."""
    recs = [json.loads(line) for line in REFERENCE_CALLS.read_text().splitlines()]
    assert {r["mode"] for r in recs} == {"mass", "hss"} and len(recs) > 150
    binding = 0
    for r in recs:
        s = reference_scene(r)
        out = ps.solve(s)
        where = f"seed {r['seed']}, {r['mode']} at x={r['x']:.2f}"
        assert abs(out.accel - r["out_accel"]) < 5e-3, where
        assert out.lane_change_ok == r["lane_change_ok"], where
        if r["mode"] == "mass":
            assert out.collaborate_adj == r["collaborate_adj"], where
        binding += s.constrain_adj and "lona" in out.active
    assert binding >= 20            # the fixture exercises the permission's tolerance


def test_the_env_switches_parse_and_the_batch_leaves_them_to_the_scalar_path():
    from v2x_mass.config import EpisodeConfig, Profile
    from v2x_mass.simulator.batch.episodes import unsupported
    sw = Profile("paper:steering=paper-time,stepped-ahead=on").switches
    assert sw.paper_steering and sw.stepped_ahead and sw.standstill_trap
    assert Profile("paper").switches == ps.Switches()
    with pytest.raises(ps.ProfileError, match="steering=paper-time"):
        Profile("paper:steering=2020")
    assert "scalar only" in unsupported(EpisodeConfig(shield="mass",
                                                      profile="paper:stepped-ahead=on"))
    assert unsupported(EpisodeConfig(shield="mass", profile="paper")) is None


def test_the_paper_steering_is_the_commanded_slip_angle():
    """Off the lane's centre the two forms differ: 1.12 steers atan(2 tan(beta)), the paper-time
    controller beta itself (so its realised slip atan(tan(beta) / 2) is about half)."""
    lane, x, y, speed = 4, 256.9, 10.5, 25.0        # the sine lane, 2 m off its centre
    v112 = control.steering_control(lane, x, y, 0.0, speed)
    paper_time = control.steering_control(lane, x, y, 0.0, speed, paper_steering=True)
    assert paper_time < 0 and v112 < 0
    assert math.isclose(v112, math.atan(2.0 * math.tan(paper_time)), rel_tol=1e-12)


REFERENCE_TRACES = Path(__file__).parent / "data"
AS_THEIR_ENV = "paper:steering=paper-time,stepped-ahead=on"


@pytest.mark.parametrize("name", ["hss-9101", "mass-9143"])
def test_with_the_env_switches_our_episode_follows_theirs(name):
    """Two episodes traced in the authors' env (`reference_runs.py trace rule SHIELD SEED`: every
    vehicle after each of 100 decision steps, the rule policy): ours from the same scene with
    both env switches follows theirs to 1e-2 m and m/s (1.4e-3 m/s at the first step: cvxopt
    stops inside a bound); with the defaults, or either switch alone, it parts from theirs by
    more than 0.4 m (HSS 9101: a CAV spawned 2 m off the sine lane's centre steers twice as
    hard; MASS 9143: a main-lane CAV crossing into c-d at x = 420 m is, for one tick, the
    leader of the merge-lane CAV behind it). Their last decision step is two ticks short."""
    import importlib.util
    path = Path(__file__).parents[1] / "tools" / "reference_env" / "on_their_scenes.py"
    spec = importlib.util.spec_from_file_location("on_their_scenes", path)
    ots = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(ots)
    trace = REFERENCE_TRACES / f"reference-trace-{name}.jsonl"

    def parted(profile):
        rows = ots.trace(str(trace), profile)["per_step"][:-1]
        assert len(rows) == 100
        return max(max(r["max_dx"], r["max_dy"], r["max_dspeed"]) for r in rows)
    assert parted(AS_THEIR_ENV) < 1e-2
    for profile in ("paper", "paper:steering=paper-time", "paper:stepped-ahead=on"):
        assert parted(profile) > 0.4, profile
