"""One compromised CAV with valid keys, announcing what it likes (issue #27).

The liar's outgoing messages are rewritten in a live in-process episode (`v2x_mass.insider`);
the world's ground-truth observer (`simulator.invariants`) checks every honest CAV at every tick.
"""

import json
import subprocess
import sys

import msgspec
import pytest

from v2x_mass.simulator.runner import EpisodeConfig, run_episode
from v2x_mass.simulator.world import World
from v2x_mass import channel, insider, plausibility, shield
from v2x_mass.messages import GParam, SafeInput, State
from v2x_mass.policy import make_policy

# the attacks that got through before (issue #27's table), with sensing on: what each must be
# seen as (a MisbehaviourReport reason) and whether the observer sees the broadcast differ from
# what was applied
ATTACKS = [("next-speed=100", {"next-speed"}, True),
           ("announce-accel", {"announce-vs-sensed"}, True),
           ("speed-cap=0", {"speed-cap"}, True),
           ("pos-offset=30", {"state-vs-sensed"}, False)]


def _liars(seed):
    ids = World("dense", seed).cav_ids
    return ids[0], ids[len(ids) // 2], ids[-2]


@pytest.mark.parametrize("attack,reasons,mismatch", ATTACKS)
def test_one_insider_cannot_break_the_promise_and_is_seen(attack, reasons, mismatch):
    """Every honest CAV keeps the braking barrier (>= 0 m), a headway >= 0.5 s at every tick and
    has no collision; the lie is reported (by its reason) wherever it reached a receiver."""
    seen = 0
    for liar in _liars(0):
        config = EpisodeConfig("dense", "mass", False, channel.FaultSpec(), 180.0, "provable",
                               insider.parse(f"{liar}:{attack}"))
        m = run_episode(0, config, make_policy("random"))
        assert m.collisions == 0, (liar, attack)
        assert m.min_headway_tick_s >= 0.5, (liar, attack, m.min_headway_tick_s)
        assert m.min_barrier_m >= 0.0 and m.barrier_violations == 0, (liar, attack, m.min_barrier_m)
        assert set(m.misbehaviour_by_reason) <= reasons, m.misbehaviour_by_reason
        seen += m.misbehaviour_reports > 0
        if mismatch:      # the observer checks what was broadcast, not only the Command
            assert m.announce_mismatches > 0
    assert seen >= 2, f"{attack} seen in {seen} of 3 liar positions"


def test_honest_cavs_report_no_one():
    """No false positive: honest traffic on a lossy, late channel, both shields and profiles."""
    for shield_mode, profile, seed in (("mass", "provable", 1), ("hss", "provable", 2),
                                       ("mass", "paper", 3)):
        config = EpisodeConfig("dense", shield_mode, False,
                               channel.parse("drop=0.3,latency=40ms"), 180.0, profile)
        m = run_episode(seed, config, make_policy("random"))
        assert m.misbehaviour_reports == 0, (shield_mode, profile, m.misbehaviour_by_reason)


def test_the_barrier_takes_a_cooperative_front_worst_case_whatever_it_announces():
    """A cooperative front announcing any next speed and g: the braking row is HSS's, or tighter
    for a g below its sensed course's (a lie moves only the paper's CBF row, never loosens the
    barrier)."""
    ego = shield.Ego(0.0, 0.0, 0.0, 30.0, 1.0)
    honest = shield.Front(1, 30.0, 0.0, 0.0, 20.0, 1.0, shield.worst_case_next_speed(20.0))
    rows_hss = shield.build_rows(ego, 30.0, [honest])
    hss_brake = [r for r in rows_hss if r.kind == "brake"][0].rhs
    for nxt, g in ((100.0, 1.0), (20.4, 1.0), (0.0, 1.0), (100.0, -1.0)):
        liar = shield.Front(1, 30.0, 0.0, 0.0, 20.0, g, nxt, cooperative=True, course_g=1.0)
        brake = [r for r in shield.build_rows(ego, 30.0, [liar]) if r.kind == "brake"][0].rhs
        if g >= 1.0:
            assert brake == pytest.approx(hss_brake)
        else:
            assert brake < hss_brake


def _state(**kw):
    base = dict(sender=2, tick=5, seq=1, send_time=0.0, x=100.0, y=0.0, heading=0.0, speed=20.0,
                course=0.0, lane=1, hl_action=0, target_lane=1)
    return State(**{**base, **kw})


def test_plausibility_checks_catch_impossible_announcements_and_pass_possible_ones():
    from v2x_mass.dynamics import DT_S
    si = SafeInput(sender=2, tick=5, seq=2, send_time=0.0, x=0.0, y=0.0, accel=6.0,
                   next_speed=20.0 + 6.0 * DT_S, steering=0.0)
    assert plausibility.safe_input(si, 20.0) is None
    assert plausibility.safe_input(si.__class__(**{**_fields(si), "next_speed": 100.0}),
                                   20.0).reason == "next-speed"
    # a next speed that does not follow from the announced acceleration
    assert plausibility.safe_input(si.__class__(**{**_fields(si), "accel": 0.0}), 20.0) is not None
    gp = GParam(sender=2, tick=5, seq=3, send_time=0.0, x=0.0, y=0.0, g=1.0)
    assert plausibility.gparam(gp, 0.0, 0.0) is None
    assert plausibility.gparam(gp, 0.0, 0.5).reason == "gparam"     # steering says otherwise
    assert plausibility.gparam(gp, 1.2, None).reason == "gparam"      # no steering reaches 1
    assert plausibility.speed_cap(_state(speed_cap=0.0)).reason == "speed-cap"
    assert plausibility.speed_cap(_state(speed_cap=20.0)) is None
    prev = _state(tick=4, x=100.0 - 20.0 * DT_S)
    assert plausibility.state_kinematics(_state(), prev) is None
    assert plausibility.state_kinematics(_state(x=130.0), prev).reason == "state-kinematics"
    assert plausibility.state_kinematics(_state(speed=30.0), prev).reason == "state-kinematics"
    assert plausibility.announced_vs_sensed(20.4, 19.2).reason == "announce-vs-sensed"
    assert plausibility.cap_kept(20.0, 20.4).reason == "speed-cap-broken"


def _fields(msg):
    return {f: getattr(msg, f) for f in msg.__struct_fields__}


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "v2x_mass.tools.cli", *args], capture_output=True,
                          text=True, timeout=300)


def test_an_attacked_simulate_exits_3_with_the_reason_and_counts_it():
    p = _cli("simulate", "--episodes", "1", "--seed", "0", "--insider", "3:next-speed=100",
             "--json")
    assert p.returncode == 3, p.stderr
    s = json.loads(p.stdout)["summary"]
    assert s["misbehaviour_reports"] > 0 and set(s["misbehaviour_by_reason"]) == {"next-speed"}
    assert s["collisions"] == 0 and s["min_headway_tick_s"] >= 0.5 and s["min_barrier_m"] >= 0
    assert "misbehaviour reports" in p.stderr and "next-speed" in p.stderr


def test_compare_attacks_both_shields_alike_and_counts_what_mass_saw():
    """`compare --insider`: the same lie on both sides; the promise holds on both, and the
    MASS side (which reads the liar's SafeInputs) reports it."""
    p = _cli("compare", "--episodes", "2", "--workers", "1", "--insider", "1:next-speed=100",
             "--json")
    assert p.returncode == 0, p.stderr
    d = json.loads(p.stdout)
    assert d["insider"] == "1:next-speed=100"
    for side in d["shields"].values():
        assert side["collisions"] == 0 and side["min_headway_tick_s"] >= 0.5
        assert side["barrier_violations"] == 0
    assert d["shields"]["mass"]["misbehaviour_reports"] > 0


def test_a_fault_sweep_with_an_insider_keeps_it_in_every_cell_and_its_key(tmp_path):
    """`faults --insider`: every cell attacked, the reports counted per cell, the promise kept;
    the cell files are keyed by the attack (a sweep without it does not reuse them)."""
    p = _cli("faults", "--grid", "drop=0", "--episodes", "1", "--workers", "1", "--insider",
             "3:next-speed=100", "--out", str(tmp_path), "--json")
    assert p.returncode == 0, p.stderr
    doc = json.loads((tmp_path / "results.json").read_text())
    (cell,) = doc["cells"]
    assert doc["insider"] == cell["insider"] == "3:next-speed=100"
    assert cell["misbehaviour_reports"] > 0 and cell["collisions"] == 0
    assert cell["min_headway_tick_s"] >= 0.5
    assert "insider 3:next-speed=100" in (tmp_path / "summary.md").read_text()
    q = _cli("faults", "--grid", "drop=0", "--episodes", "1", "--workers", "1", "--out",
             str(tmp_path), "--json")
    assert q.returncode == 0, q.stderr
    assert len(list((tmp_path / "cells").glob("*.json"))) == 2
    assert _cli("faults", "--grid", "drop=0", "--insider", "99:gparam=0.5", "--out",
                str(tmp_path / "x")).returncode == 2


@pytest.mark.parametrize("spec,says", [("3", "expected V:ATTACK"), ("3:lie", "unknown insider"),
                                       ("99:next-speed", "no CAV"),
                                       ("3:announce-accel=2", "takes no argument"),
                                       ("3:flood=2.5", "whole number")])
def test_a_bad_insider_spec_is_one_line_and_exit_2(spec, says):
    p = _cli("simulate", "--episodes", "1", "--insider", spec)
    assert p.returncode == 2 and says in p.stderr and len(p.stderr.strip().splitlines()) == 1


def _scene(vehicles, attack, shield_mode="mass"):
    from v2x_mass.simulator.runner import Episode
    from v2x_mass.simulator.scenario import Spawn
    from v2x_mass import roadmap
    spawns = [Spawn(i, True, lane, x, roadmap.centre_y(lane, x), v, False)
              for i, (lane, x, v) in enumerate(vehicles)]
    config = EpisodeConfig(shield=shield_mode, insider=insider.parse(attack))
    return Episode(0, config, World(spawns=spawns))


@pytest.mark.parametrize("attack", ["1:announce-accel", "1:next-speed=100", "1:gparam=0.5"])
def test_a_follower_closing_fast_on_a_lying_parent_keeps_its_barrier(attack):
    """The scene where an announcement would enter the barrier: a follower at 30 m/s closing on
    a slow parent that brakes to a standstill (closing speed above tau b: the braking run binds
    after the front stops). The parent announces more than it does; the follower's barrier holds at every tick, and
    the lie is reported."""
    from v2x_mass import control
    ep = _scene([(0, 100.0, 30.0), (0, 175.0, 12.0)], attack)
    ep.cores[1].hold_target_speed(0.0)        # the parent brakes to a standstill
    while not ep.done and ep.tick < 120:
        ep.observations()
        ep.step_decision({0: control.FASTER, 1: control.SLOWER})
    inv = ep.metrics.invariants
    assert ep.world.collisions == 0
    assert inv.barrier_violations == 0 and inv.min_barrier_m >= 0.0, inv.first_violation
    assert inv.min_barrier_m < 2.5            # the follower pressed on the barrier
    m = ep.finish()
    assert m.min_headway_tick_s >= 0.5
    assert m.misbehaviour_reports >= 1 and not ep.cores[0].trusted(1)   # seen, revoked


@pytest.mark.slow
def test_a_lying_agent_process_is_seen_by_the_world_and_its_neighbours(tmp_path):
    """The liar is a real agent process with its vehicle's real keys (`run --insider`): it
    broadcasts +6 m/s^2 and brakes at -12.5 m/s^2 with a Command that says so. The world's
    observer sees the broadcast differ from what was applied, its neighbours report it, the
    honest CAVs keep the promise, the run exits 3 with the reason, and the trajectory is
    simulate's, bit for bit; its recording carries the attack, so that `replay --verify`
    re-runs it identically."""
    rec = tmp_path / "insider.mcap"
    p = _cli("run", "--seed", "0", "--policy", "random", "--insider", "3:announce-accel",
             "--record", str(rec), "--json")
    assert p.returncode == 3, p.stderr
    doc = json.loads(p.stdout)
    s = doc["summary"]
    assert s["announce_mismatches"] > 0
    assert s["collisions"] == 0 and s["min_headway_tick_s"] >= 0.5 and s["min_barrier_m"] >= 0
    assert s["misbehaviour_by_reason"] == {"announce-vs-sensed": s["misbehaviour_reports"]} != {}
    assert doc["runtime"]["misbehaviour"] == s["misbehaviour_by_reason"]
    assert "misbehaviour reports" in p.stderr and "announce-vs-sensed" in p.stderr
    q = _cli("simulate", "--seed", "0", "--policy", "random", "--insider", "3:announce-accel",
             "--json")
    assert [e["digest"] for e in json.loads(q.stdout)["episodes"]] == \
        [e["digest"] for e in doc["episodes"]]
    v = _cli("replay", str(rec), "--verify", "--json")
    assert v.returncode == 0 and json.loads(v.stdout)["identical"] is True, v.stdout


def test_transport_attacks_put_honest_messages_on_the_wire_as_the_attacker_would():
    """`Liar.wire`: what the liar's agent process publishes for each outgoing message (the
    mailbox and the access rules, tested live below, are what must stop it)."""
    state = State(sender=3, tick=7, seq=1, send_time=0.7, x=120.0, y=4.0, heading=0.0,
                  speed=25.0, course=0.0, lane=1, hl_action=1, target_lane=1, speed_cap=30.0)
    flood = insider.Liar(insider.parse("3:flood=4")[0], 0).wire("state", state, 7)
    assert flood == [(state, 120.0)] * 4
    wrong = insider.Liar(insider.parse("3:wrong-cell")[0], 0).wire("state", state, 7)
    assert wrong == [(state, 370.0)]
    ghosts = insider.Liar(insider.parse("3:sybil=77")[0], 0).wire("state", state, 7)
    assert [m.sender for m, _ in ghosts] == [3, 77]
    assert ghosts[1][0].x == ghosts[1][1] == 120.0 + insider.GHOST_AHEAD_M
    late = insider.Liar(insider.parse("3:delayed=2")[0], 0)
    out = [late.wire("state", msgspec.structs.replace(state, tick=t), t) for t in range(7, 11)]
    assert [[m.tick for m, _ in o] for o in out] == [[], [], [7], [8]]   # 2 ticks late, own tick


@pytest.mark.slow
@pytest.mark.parametrize("attack,reason", [("wrong-cell", "cell-mismatch"), ("flood", "flood")])
def test_a_transport_attack_by_a_live_agent_process_is_refused_and_stalls_nothing(attack,
                                                                                   reason):
    """The liar's agent process publishes its messages on a road cell 250 m ahead (the run
    stalled before: not done after 3 min 45 s) or 20 times each: the receivers' mailboxes
    refuse them by reason, no vehicle-tick goes without a command (a sender that timed out is
    not waited for again), the honest CAVs keep the promise, and the run exits 3 naming it.
    `simulate` takes the attack's effect (`insider.UNHEARD`: the liar's V2V taken by nobody; a
    flood: nothing) and gives the same digest."""
    p = _cli("run", "--seed", "0", "--policy", "random", "--insider", f"3:{attack}", "--json")
    assert p.returncode == 3, p.stderr
    doc = json.loads(p.stdout)
    s, rt = doc["summary"], doc["runtime"]
    assert s["collisions"] == 0 and s["min_headway_tick_s"] >= 0.5 and s["min_barrier_m"] >= 0
    assert rt["rejected"].get(reason, 0) > 0 and rt["dead_vehicle_ticks"] == 0
    assert f"{reason} " in p.stderr and "rejected messages" in p.stderr
    digests = {}
    for spec in (f"3:{attack}", None):
        q = _cli("simulate", "--seed", "0", "--policy", "random", "--json",
                 *(("--insider", spec) if spec else ()))
        assert q.returncode == 0, q.stderr
        digests[spec] = json.loads(q.stdout)["episodes"][0]["digest"]
    assert doc["episodes"][0]["digest"] == digests[f"3:{attack}"]
    assert (digests[f"3:{attack}"] == digests[None]) == (attack not in insider.UNHEARD)
