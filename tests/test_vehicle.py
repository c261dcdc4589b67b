"""The sans-IO vehicle core: cooperative vs worst-case parents, bad input."""

import pytest

from v2x_mass import shield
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
    core.on_message(SafeInput(sender=1, tick=6, seq=1, send_time=0.4, accel=6.0, next_speed=30.0,
                              steering=0.0))
    assert core.inputs == {}


def test_bad_input_unknown_lane_and_nan():
    core = VehicleCore(2, "hss")
    with pytest.raises(shield.ShieldInputError, match="unknown lane"):
        core.sense(0, _obs(2, 10.0, lane=9), [])
    with pytest.raises(shield.ShieldInputError, match="non-finite"):
        core.sense(0, _obs(2, float("nan")), [])
    with pytest.raises(ValueError, match="unknown shield"):
        VehicleCore(1, "magic")
