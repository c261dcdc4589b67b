"""What a receiver may believe of a neighbour: physical plausibility checks on V2V announcements.

A signature proves who sent a message, not that it is true (IEEE 1609.2 promises authenticity
only; correctness is misbehaviour detection's job: ETSI TR 103 460, TS 103 759). Each check here
is a pure function of a received message and what the receiver already knows (its sensing, the
sender's earlier messages); it returns None, or a `Finding` (reason, evidence). The vehicle core
runs them before a shield uses anything a neighbour announced, revokes cooperation with a sender
that fails one, and reports it (`messages.MisbehaviourReport`).

The checks never make the promise: the braking barrier takes every front worst case whatever
it announced (`shield.barrier_terms`), so a lie that passes them (a plausible one) costs only
efficiency. What they add is that the lie is seen and cooperation with the liar ends.

Reasons (counter keys, one per check):
* `state-vs-sensed`: a State of this tick whose pose, speed or lane differs from what the
  receiver senses of its sender (sensing is exact in this world: `SENSED_TOL`);
* `state-kinematics`: a State that no vehicle could reach from the sender's previous State
  (speed change beyond the acceleration limits, a jump along or across the road);
* `speed-cap`: a yield commitment below the sender's own speed (braking could not honour it);
* `speed-cap-broken`: a sender sensed faster than the yield commitment it stated a tick before;
* `next-speed`: an announced next speed no acceleration within the limits reaches in one tick
  from the sender's speed, or one that does not follow from the announced acceleration;
* `gparam`: a g-parameter no steering reaches from the sender's heading, or (provable profile)
  one that is not cos(heading + slip) of the announced steering;
* `announce-vs-sensed`: a sender sensed at a speed other than the next speed it announced for
  the tick before (what it applied is not what it broadcast).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .dynamics import A_MAX_MPS2, A_MIN_MPS2, DT_S, MAX_STEERING_RAD, course_cos, slip_angle

SENSED_TOL = 1e-6            # [m], [m/s], [rad]: sensing and States come from one world state
KINEMATIC_TOL = 1e-6         # [m], [m/s]: float rounding of a sender's own integration
MAX_SLIP_RAD = slip_angle(MAX_STEERING_RAD)
QUIET_TICKS = 150            # cooperation with a sender stays revoked 10 s after its last finding
REASONS = ("state-vs-sensed", "state-kinematics", "speed-cap", "speed-cap-broken", "next-speed",
           "gparam", "announce-vs-sensed")


@dataclass(frozen=True, slots=True)
class Finding:
    reason: str          # one of REASONS
    evidence: float      # by how much the check failed, in the unit of what it checks


def _over(value: float, lo: float, hi: float) -> float:
    """How far value lies outside [lo, hi] (0 inside)."""
    return lo - value if value < lo else (value - hi if value > hi else 0.0)


def reachable_speeds(speed: float, ticks: int = 1) -> tuple[float, float]:
    """[lowest, highest] speed a vehicle at `speed` reaches in `ticks` ticks [m/s]."""
    return max(0.0, speed + A_MIN_MPS2 * DT_S * ticks), speed + A_MAX_MPS2 * DT_S * ticks


def state_vs_sensed(st, sensed) -> Finding | None:
    """A State of this tick against the receiver's exact sensing of its sender."""
    err = max(abs(st.x - sensed.x), abs(st.y - sensed.y), abs(st.speed - sensed.speed),
              abs(st.heading - sensed.heading))
    if err > SENSED_TOL or st.lane != sensed.lane:
        return Finding("state-vs-sensed", err if st.lane == sensed.lane else math.inf)
    return None


def state_kinematics(st, prev) -> Finding | None:
    """A State against the sender's previous State (`prev`, an earlier tick): speed within the
    acceleration limits over the ticks between, and a displacement its speeds could cover
    (forward along x, at most the distance at full acceleration in any direction)."""
    k = st.tick - prev.tick
    if k <= 0:
        return None
    lo, hi = reachable_speeds(prev.speed, k)
    bad = _over(st.speed, lo - KINEMATIC_TOL, hi + KINEMATIC_TOL)
    reach = DT_S * (k * prev.speed + A_MAX_MPS2 * DT_S * k * (k - 1) / 2.0) + KINEMATIC_TOL
    bad = max(bad, _over(st.x - prev.x, -KINEMATIC_TOL, reach), _over(abs(st.y - prev.y), 0.0, reach))
    return Finding("state-kinematics", bad) if bad > 0.0 else None


def speed_cap(st) -> Finding | None:
    """A yield commitment must be one its sender can honour by braking: >= its speed."""
    if st.speed_cap is not None and st.speed_cap < st.speed - KINEMATIC_TOL:
        return Finding("speed-cap", st.speed - st.speed_cap)
    return None


def cap_kept(cap: float, speed_now: float) -> Finding | None:
    """A sender sensed at `speed_now` one tick after it stated the yield commitment `cap`."""
    if speed_now > cap + SENSED_TOL:
        return Finding("speed-cap-broken", speed_now - cap)
    return None


def safe_input(si, speed: float) -> Finding | None:
    """An announced SafeInput against its sender's speed now [m/s]: the next speed is reachable
    in one tick and is what the announced acceleration gives."""
    lo, hi = reachable_speeds(speed)
    bad = max(_over(si.next_speed, lo - KINEMATIC_TOL, hi + KINEMATIC_TOL),
              abs(si.next_speed - max(0.0, speed + si.accel * DT_S)) - KINEMATIC_TOL)
    return Finding("next-speed", bad) if bad > 0.0 else None


def gparam(gp, heading: float, steering: float | None) -> Finding | None:
    """An announced g = cos(heading + slip) against its sender's heading [rad]: within what any
    steering reaches and, given the announced `steering`, equal to its cos (None: range only)."""
    a = abs(heading)
    hi = 1.0 if a <= MAX_SLIP_RAD else math.cos(a - MAX_SLIP_RAD)
    bad = _over(gp.g, math.cos(a + MAX_SLIP_RAD) - KINEMATIC_TOL, hi + KINEMATIC_TOL)
    if steering is not None:
        bad = max(bad, abs(gp.g - course_cos(heading, steering)) - KINEMATIC_TOL)
    return Finding("gparam", bad) if bad > 0.0 else None


def announced_vs_sensed(next_speed: float, speed_now: float) -> Finding | None:
    """The next speed a sender announced for the last tick against its speed sensed now."""
    err = abs(next_speed - speed_now)
    return Finding("announce-vs-sensed", err) if err > SENSED_TOL else None
