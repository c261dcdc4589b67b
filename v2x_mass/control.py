"""Meta-actions and the low-level controller that turns targets into (acceleration, steering).

Spec §2.3 (highway-env `ControlledVehicle` / `MDPVehicle` gains): a = KP_A (v_target - v);
steering by the lateral -> heading -> heading-rate cascade, delta = atan(2 tan(beta_cmd)) as in
highway-env 1.12 (the 2020 reference returned the slip angle itself; with the model's
beta = atan(tan(delta) / 2) the 1.12 form makes the realised slip equal the commanded one).
Scalar `math` code: it runs once per CAV per tick inside each vehicle core.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from . import roadmap
from .dynamics import A_MAX_MPS2, A_MIN_MPS2, LENGTH_M, MAX_SPEED_MPS, MAX_STEERING_RAD

LANE_LEFT, IDLE, LANE_RIGHT, FASTER, SLOWER = range(5)
N_ACTIONS = 5
TARGET_SPEEDS_MPS = (10.0, 15.0, 20.0, 25.0, 30.0)

KP_A = 1.0 / 0.6            # 1/s
KP_HEADING = 1.0 / 0.2      # 1/s
KP_LATERAL = 1.0 / 0.6      # 1/s  (highway-env 1.12 TAU_LATERAL = 0.6 s)
TAU_PURSUIT_S = 0.1
MAX_HEADING_CMD_RAD = math.pi / 4.0


def _not_zero(v: float, eps: float = 1e-2) -> float:
    if abs(v) > eps:
        return v
    return eps if v >= 0 else -eps


def _wrap_to_pi(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def speed_to_index(speed: float) -> int:
    """Index of the target speed nearest to `speed` (highway-env rounding: half to even)."""
    lo, hi = TARGET_SPEEDS_MPS[0], TARGET_SPEEDS_MPS[-1]
    idx = round((speed - lo) / (hi - lo) * (len(TARGET_SPEEDS_MPS) - 1))
    return int(min(max(idx, 0), len(TARGET_SPEEDS_MPS) - 1))


@dataclass
class Targets:
    """The set-points a meta-action moves: target lane and target speed."""

    lane: int
    speed: float


def initial_targets(lane: int, speed: float) -> Targets:
    """highway-env MDPVehicle: target speed snapped to the grid, target lane = current lane."""
    return Targets(lane, TARGET_SPEEDS_MPS[speed_to_index(speed)])


def apply_meta_action(targets: Targets, action: int, x: float, y: float, speed: float) -> Targets:
    """Move the set-points by one meta-action (spec §2.3). Returns new Targets."""
    if action == FASTER or action == SLOWER:
        idx = speed_to_index(speed) + (1 if action == FASTER else -1)
        idx = min(max(idx, 0), len(TARGET_SPEEDS_MPS) - 1)
        return Targets(targets.lane, TARGET_SPEEDS_MPS[idx])
    if action == LANE_LEFT or action == LANE_RIGHT:
        cand = roadmap.side_lane(targets.lane, -1 if action == LANE_LEFT else +1)
        if cand is not None and roadmap.is_reachable_from(cand, x, y):
            return Targets(cand, targets.speed)
        return targets
    if action == IDLE:
        return targets
    raise ValueError(f"unknown meta-action {action!r}")


def follow_road(target_lane: int, x: float) -> int:
    """At the end of the target lane, continue on its next lane."""
    if roadmap.after_end(target_lane, x, LENGTH_M):
        return roadmap.next_lane(target_lane)
    return target_lane


def speed_control(speed: float, target_speed: float) -> float:
    """Acceleration [m/s^2] towards the target speed, clipped to the CAV limits."""
    a = KP_A * (target_speed - speed)
    a = min(max(a, A_MIN_MPS2), A_MAX_MPS2)
    if speed > MAX_SPEED_MPS:
        a = min(a, MAX_SPEED_MPS - speed)
    return a


def steering_control(lane: int, x: float, y: float, heading: float, speed: float,
                     paper_steering: bool = False) -> float:
    """Steering angle [rad] that tracks the centre line of `lane`. `paper_steering` (the paper
    profile's `steering=paper-time` switch): the commanded slip angle itself, as the authors'
    paper-time controller returns it (the realised slip is then atan(tan(beta_cmd) / 2))."""
    s, r = roadmap.local_coordinates(lane, x, y)
    future_heading = roadmap.heading_at(lane, s + speed * TAU_PURSUIT_S)
    v_lat = -KP_LATERAL * r
    heading_cmd = math.asin(min(max(v_lat / _not_zero(speed), -1.0), 1.0))
    heading_ref = future_heading + min(max(heading_cmd, -MAX_HEADING_CMD_RAD), MAX_HEADING_CMD_RAD)
    rate_cmd = KP_HEADING * _wrap_to_pi(heading_ref - heading)
    slip = math.asin(min(max(LENGTH_M / 2.0 / _not_zero(speed) * rate_cmd, -1.0), 1.0))
    steer = slip if paper_steering else math.atan(2.0 * math.tan(slip))
    return min(max(steer, -MAX_STEERING_RAD), MAX_STEERING_RAD)


def nominal_command(targets: Targets, x: float, y: float, heading: float,
                    speed: float, paper_steering: bool = False) -> tuple[float, float]:
    """(acceleration [m/s^2], steering [rad]) the controller wants this tick."""
    return speed_control(speed, targets.speed), steering_control(targets.lane, x, y, heading,
                                                                 speed, paper_steering)
