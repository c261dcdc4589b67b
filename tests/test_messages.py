"""The wire schema: constrained types reject what the shield must never see."""

import math

import msgspec
import pytest

from v2x_mass import messages as m, roadmap

GOOD = m.State(sender=2, tick=5, seq=7, send_time=0.3, x=100.0, y=4.0, heading=0.0, speed=20.0,
               course=0.0, lane=5, hl_action=1, target_lane=1)


def _raw(msg, **changes) -> bytes:
    tag = type(msg).__struct_config__.tag
    return msgspec.msgpack.encode(msgspec.structs.asdict(msg) | {"kind": tag} | changes)


def test_a_good_message_round_trips():
    assert m.decode(m.encode(GOOD)) == GOOD


@pytest.mark.parametrize("changes,reason", [
    ({"x": math.nan}, "range"), ({"speed": math.inf}, "range"), ({"speed": -0.1}, "range"),
    ({"lane": roadmap.N_LANES}, "range"), ({"target_lane": -1}, "range"), ({"hl_action": 5}, "range"),
    ({"sender": -1}, "range"), ({"send_time": math.nan}, "range"),
    ({"x": "far"}, "schema"), ({"lane": 1.5}, "schema"), ({"v": 99}, "version"),
])
def test_bad_states_are_rejected_by_reason(changes, reason):
    with pytest.raises(m.MessageError) as e:
        m.decode(_raw(GOOD, **changes))
    assert e.value.reason == reason


def test_parent_messages_have_bounds_too():
    si = m.SafeInput(x=0.0, y=0.0, sender=1, tick=2, seq=3, send_time=0.1, accel=-3.0, next_speed=19.8,
                     steering=0.0)
    gp = m.GParam(x=0.0, y=0.0, sender=1, tick=2, seq=4, send_time=0.1, g=0.99)
    assert m.decode(m.encode(si)) == si and m.decode(m.encode(gp)) == gp
    for raw in (_raw(si, next_speed=math.nan), _raw(si, accel=1e9), _raw(gp, g=1.5)):
        with pytest.raises(m.MessageError, match="range"):
            m.decode(raw)
    with pytest.raises(m.MessageError) as e:
        m.decode(b"\xc1" * 8)
    assert e.value.reason == "garbage"


def test_the_bounds_are_in_the_json_schema():
    schema = msgspec.json.schema(m.V2VMessage)
    state = schema["$defs"]["State"]["properties"]
    assert state["speed"]["minimum"] == 0.0 and state["speed"]["maximum"] == 100.0
    assert state["lane"]["maximum"] == roadmap.N_LANES - 1
    assert set(m.V2V_KINDS) == {"state", "safe_input", "gparam"}
    assert set(m.WIRE_KINDS) == {"state", "parent_inputs"}


def test_a_command_batch_with_a_non_finite_command_is_rejected():
    c = m.Command(sender=1, tick=3, accel=0.0, steering=0.0)
    ok = m.CommandBatch(sender=1, tick=3, commands=[c])
    assert m.decode_world(m.encode(ok)) == ok
    bad = msgspec.structs.replace(ok, commands=[msgspec.structs.replace(c, accel=math.nan)])
    with pytest.raises(m.MessageError, match="range"):
        m.decode_world(m.encode(bad))
    other = msgspec.structs.replace(ok, commands=[msgspec.structs.replace(c, tick=4)])
    with pytest.raises(m.MessageError, match="another tick"):
        m.decode_world(m.encode(other))
