"""The V2V fault model: grammar, each key's effect, determinism, per-kind and per-link scope."""

import pytest

from v2x_mass import channel
from v2x_mass.dynamics import DT_S
from v2x_mass.messages import SafeInput, State


def _rate(spec, n=4000, kind="state"):
    ch = channel.Channel(channel.parse(spec), seed=3)
    return sum(ch.decide(1, 2, kind, t) is None for t in range(n)) / n


def test_grammar_and_bad_specs():
    s = channel.parse("drop=0.2,latency=10ms,jitter=5ms,safe_input:drop=1,3>5:latency=1s,"
                      "deadline=40ms,compute=1ms,crash=4@150")
    assert s.base.drop == 0.2 and s.base.latency == ("const", 0.010) and s.base.jitter == 0.005
    assert s.model(1, 2, "safe_input").drop == 1.0
    assert s.model(3, 5, "state").latency == ("const", 1.0)
    assert s.deadline == 0.040 and s.compute == 0.001 and s.crashes == {4: 150}
    assert channel.parse("").perfect
    for bad in ("drop=2", "latency=fast", "nonsense=1", "ge=0.5", "drop"):
        with pytest.raises(channel.FaultSpecError):
            channel.parse(bad)


def test_drop_rate_and_determinism():
    assert _rate("drop=0.3") == pytest.approx(0.3, abs=0.03)
    assert _rate("") == 0.0
    a = [channel.Channel(channel.parse("drop=0.5"), 9).decide(1, 2, "state", t) for t in range(50)]
    b = [channel.Channel(channel.parse("drop=0.5"), 9).decide(1, 2, "state", t) for t in range(50)]
    assert a == b
    c = [channel.Channel(channel.parse("drop=0.5"), 10).decide(1, 2, "state", t) for t in range(50)]
    assert a != c


def test_bursts_are_longer_than_independent_losses():
    def mean_run(spec):
        ch = channel.Channel(channel.parse(spec), seed=1)
        lost = [ch.decide(1, 2, "state", t) is None for t in range(6000)]
        runs, k = [], 0
        for x in lost + [False]:
            if x:
                k += 1
            elif k:
                runs.append(k)
                k = 0
        return sum(runs) / len(runs), sum(lost) / len(lost)
    burst, rate = mean_run("ge=0.05:0.25")          # stationary loss 1/6, mean burst 4 ticks
    assert rate == pytest.approx(0.05 / 0.30, abs=0.04)
    assert burst == pytest.approx(4.0, rel=0.3)
    assert mean_run("drop=0.1667")[0] < 1.4


def test_latency_deadline_and_late_messages():
    spec = channel.parse("latency=60ms")                 # past the 50 ms deadline
    box = channel.Inbox(channel.Channel(spec, 0), receiver=2, dt=DT_S)
    si = SafeInput(x=0.0, y=0.0, sender=1, tick=4, seq=1, send_time=4 * DT_S, accel=0.0, next_speed=20.0,
                   steering=0.0)
    assert box.admit(si, 4) is None and box.counts["late"] == 1
    ok = channel.Inbox(channel.Channel(channel.parse("latency=20ms"), 0), receiver=2, dt=DT_S)
    assert ok.admit(si, 4) == pytest.approx(4 * DT_S + 0.020)
    assert ok.admit(si, 5) is None                       # another tick's input is never used


def test_late_state_is_used_at_a_later_tick():
    box = channel.Inbox(channel.Channel(channel.parse("latency=100ms"), 0), receiver=2, dt=DT_S)
    st = State(sender=1, tick=3, seq=1, send_time=3 * DT_S, x=0.0, y=0.0, heading=0.0,
               speed=20.0, course=0.0, lane=0, hl_action=1, target_lane=0)
    box.receive_state(st)
    assert box.states_due(3) == []                       # 0.30 s > 0.20 s + 50 ms
    (arrival, msg), = box.states_due(4)                  # 0.30 s <= 0.267 s + 50 ms
    assert msg is st and arrival == pytest.approx(3 * DT_S + 0.1)


def test_crash_and_scopes():
    ch = channel.Channel(channel.parse("crash=4@10,state:drop=1,3>5:drop=1"), 0)
    assert ch.decide(4, 2, "gparam", 9) == 0.0 and ch.decide(4, 2, "gparam", 10) is None
    assert ch.decide(1, 2, "state", 0) is None and ch.decide(1, 2, "gparam", 0) == 0.0
    assert ch.decide(3, 5, "gparam", 0) is None and ch.decide(5, 3, "gparam", 0) == 0.0


def test_parsing_is_linear_and_later_entries_override(monkeypatch):
    """Each entry is parsed once, however many scopes came before a global entry (the parser
    once re-applied every global entry to every per-link scope so far: 80 KB took 16 s); the
    last entry that sets a field wins, among the global ones and the scope's own."""
    calls = []
    field = channel._field
    monkeypatch.setattr(channel, "_field", lambda k, v: calls.append(k) or field(k, v))
    entries = [f"{i}>{i + 1}:drop=0.1,drop=0.2" for i in range(150)]
    spec = channel.parse(",".join(entries))
    assert len(calls) == 300 and len(spec.per_link) == 150
    assert spec.model(0, 1, "state").drop == 0.2 and spec.base.drop == 0.2
    s = channel.parse("latency=5ms,1>2:drop=0.5,drop=0.1,state:jitter=2ms,1>2:latency=1ms")
    assert s.model(1, 2, "state") == channel.LinkModel(drop=0.1, latency=("const", 0.001))
    assert s.model(3, 4, "state") == channel.LinkModel(drop=0.1, latency=("const", 0.005),
                                                       jitter=0.002)
    assert s.model(3, 4, "gparam") == channel.LinkModel(drop=0.1, latency=("const", 0.005))
