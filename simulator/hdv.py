"""Human-driven vehicles (mixed traffic only): IDM longitudinal control and a simple merge rule.

IDM constants are highway-env's (spec §1.5): comfort acceleration 3, comfort braking -5 m/s^2,
jam distance 10 m (centre to centre), time gap 1.5 s, delta 4, clipped to +-6 m/s^2, target speed =
initial speed. A ramp HDV on the merge lane moves left when MOBIL's safety criterion holds for
its new follower (it would brake no harder than 9 m/s^2, the reference's MAX_BRAKING_IMPOSED);
politeness 0.
"""

from __future__ import annotations

import math

from v2x_mass import control, roadmap

COMFORT_ACC_MAX = 3.0
COMFORT_ACC_MIN = -5.0
ACC_MAX = 6.0
DISTANCE_WANTED_M = 10.0
TIME_WANTED_S = 1.5
DELTA = 4.0
MAX_BRAKING_IMPOSED = 9.0


def idm_acceleration(speed: float, target_speed: float, gap_centre: float | None,
                     front_speed: float) -> float:
    """IDM acceleration [m/s^2]; `gap_centre` is the centre-to-centre distance to the leader."""
    a = COMFORT_ACC_MAX * (1.0 - (max(speed, 0.0) / max(target_speed, 1e-2)) ** DELTA)
    if gap_centre is not None:
        dv = speed - front_speed
        ab = -COMFORT_ACC_MAX * COMFORT_ACC_MIN
        desired = DISTANCE_WANTED_M + speed * TIME_WANTED_S + speed * dv / (2.0 * math.sqrt(ab))
        a -= COMFORT_ACC_MAX * (desired / max(gap_centre, 1e-2)) ** 2
    return min(max(a, -ACC_MAX), ACC_MAX)


def front_on(lanes: frozenset[int], x: float, others) -> tuple[float | None, float]:
    """Nearest (gap, speed) ahead of x among `others` = iterable of (x, lane, speed)."""
    best, best_v = None, 0.0
    for ox, olane, ov in others:
        if olane in lanes and ox > x and (best is None or ox - x < best):
            best, best_v = ox - x, ov
    return best, best_v


def rear_on(lanes: frozenset[int], x: float, others) -> tuple[float | None, float]:
    """Nearest (gap, speed) behind x among `others`."""
    best, best_v = None, 0.0
    for ox, olane, ov in others:
        if olane in lanes and ox < x and (best is None or x - ox < best):
            best, best_v = x - ox, ov
    return best, best_v


def hdv_command(targets: control.Targets, x: float, y: float, heading: float, speed: float,
                lane: int, target_speed: float, others,
                paper_steering: bool = False) -> tuple[control.Targets, float, float]:
    """(targets, acceleration, steering) of one HDV this tick; `others` as in `front_on`;
    `paper_steering`: `control.steering_control`'s."""
    main = roadmap.main_merge_lane_of(lane)
    if roadmap.is_merge_lane(lane) and targets.lane == lane:
        gap_r, v_r = rear_on(roadmap.DOWNSTREAM[main], x, others)
        gap_f, v_f = front_on(roadmap.DOWNSTREAM[main], x, others)
        ok_rear = gap_r is None or idm_acceleration(v_r, 30.0, gap_r, speed) >= -MAX_BRAKING_IMPOSED
        ok_front = gap_f is None or gap_f > DISTANCE_WANTED_M
        if ok_rear and ok_front and roadmap.is_reachable_from(main, x, y):
            targets = control.Targets(main, targets.speed)
    targets = control.Targets(control.follow_road(targets.lane, x), targets.speed)
    front_lanes = roadmap.DOWNSTREAM[lane] | roadmap.DOWNSTREAM[targets.lane]
    gap, v_front = front_on(front_lanes, x, others)
    if roadmap.is_merge_lane(lane) and targets.lane == lane:
        gap_o = roadmap.obstacle_x_m(lane) - x
        if gap_o > 0 and (gap is None or gap_o < gap):
            gap, v_front = gap_o, 0.0
    a = idm_acceleration(speed, target_speed, gap, v_front)
    steer = control.steering_control(targets.lane, x, y, heading, speed, paper_steering)
    return targets, a, steer
