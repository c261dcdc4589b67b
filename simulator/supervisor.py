"""MARL-CS: the centralised priority-based safety supervisor (reference spec §3.10).

Once per decision it may replace the CAVs' meta-actions. CAVs are served in priority order
(smaller first): p = 0.5 ln(headway / (tau v)) (0 at standstill), merge-lane CAVs additionally
-0.5 - (100 - distance to the merge end) / 100, plus U(0, 0.001) to break ties (a Generator keyed
by (episode seed, tick)). For each CAV, only the vehicles concerned are predicted - the CAV and
its front/rear neighbours on its own and the side path - over 24 ticks (1.6 s, paper-time
n_step 8) with the same controller and bicycle model the vehicles use; vehicles already predicted
for a higher-priority CAV are reused. If the CAV is predicted to collide, each available action
is rolled out and the one with the largest "safety room" (the smallest gap over the horizon to
the relevant neighbours) replaces it. Unlike the reference, nothing is deep-copied, FASTER/SLOWER
are applied once (not at every predicted tick) and predicted vehicles follow their lanes.
It is not a barrier-based shield and does not give the headway guarantee (paper: MARL-CS
collides).
"""

from __future__ import annotations

import math

import numpy as np

from v2x_mass import control, roadmap
from v2x_mass.dynamics import DT_S, LENGTH_M, WIDTH_M, bicycle_step
from v2x_mass.geometry import rectangles_overlap

from v2x_mass.shield import TAU_S

from .rewards import headway_distances, neighbours

HORIZON_TICKS = 24


def _rollout(x, y, h, v, targets: control.Targets, ticks: int,
             paper_steering: bool) -> list[tuple]:
    """(x [m], y [m], heading [rad], speed [m/s]) after each of `ticks` ticks of the nominal
    controller (`paper_steering`: the world's steering form, `World.paper_steering`)."""
    out = []
    for _ in range(ticks):
        t = control.Targets(control.follow_road(targets.lane, x), targets.speed)
        targets = t
        a, d = control.nominal_command(t, x, y, h, v, paper_steering)
        x, y, h, v = (float(z) for z in bicycle_step(x, y, h, v, a, d, DT_S))
        out.append((x, y, h, v))
    return out


def prediction(world, j: int, targets: control.Targets,
               ticks: int = HORIZON_TICKS) -> list[tuple]:
    """Vehicle `j`'s predicted (x [m], y [m], heading [rad], speed [m/s]) after each of the
    next `ticks` ticks under `targets`, stepped as the world steps an unshielded CAV."""
    return _rollout(float(world.x[j]), float(world.y[j]), float(world.heading[j]),
                    float(world.speed[j]), targets, ticks, world.paper_steering)


def _available(targets: control.Targets, x, y, speed) -> list[int]:
    acts = [control.IDLE]
    for a in (control.LANE_LEFT, control.LANE_RIGHT):
        if control.apply_meta_action(targets, a, x, y, speed).lane != targets.lane:
            acts.append(a)
    idx = control.speed_to_index(speed)
    if idx < len(control.TARGET_SPEEDS_MPS) - 1:
        acts.append(control.FASTER)
    if idx > 0:
        acts.append(control.SLOWER)
    return acts


class PrioritySupervisor:
    def filter(self, world, cores, actions: dict[int, int]) -> dict[int, int]:
        actions = dict(actions)
        rng = np.random.default_rng([world.seed, world.tick, 0xC5])
        d = headway_distances(world)
        prio = {}
        for i in world.cav_ids:
            v = float(world.speed[i])
            p = 0.5 * math.log(d[i] / (TAU_S * v)) if v > 0 else 0.0
            lane = int(world.lane[i])
            if roadmap.is_merge_lane(lane):
                room = roadmap.MERGE_END_M - roadmap.local_x(lane, world.x[i])
                p += -0.5 - (100.0 - room) / 100.0
            prio[i] = p + rng.uniform(0.0, 0.001)
        predicted: dict[int, list] = {}

        def targets_of(j, action=None):
            if j in cores:
                t = cores[j].targets or control.initial_targets(int(world.lane[j]),
                                                                float(world.speed[j]))
                a = actions.get(j, control.IDLE) if action is None else action
                return control.apply_meta_action(t, a, world.x[j], world.y[j], world.speed[j])
            return world.hdv_targets.get(j) or control.initial_targets(int(world.lane[j]),
                                                                     float(world.speed[j]))

        def predict(j, action=None):
            return prediction(world, j, targets_of(j, action))

        for i in sorted(world.cav_ids, key=lambda k: prio[k]):
            neigh = [j for j in neighbours(world, i) if j != i]
            for j in neigh + [i]:
                if j not in predicted:
                    predicted[j] = predict(j)
            if not self._crashes(predicted[i], [predicted[j] for j in neigh]):
                continue
            best, best_room = None, -math.inf
            t_now = cores[i].targets or control.initial_targets(int(world.lane[i]),
                                                                float(world.speed[i]))
            for a in _available(t_now, world.x[i], world.y[i], world.speed[i]):
                traj = predict(i, a)
                room = self._room(world, i, a, traj, [predicted[j] for j in neigh])
                if room > best_room:
                    best, best_room = a, room
            if best is not None and best != actions.get(i):
                actions[i] = best
                predicted[i] = predict(i, best)
        return actions

    @staticmethod
    def _crashes(traj, others) -> bool:
        for k, (x, y, h, _) in enumerate(traj):
            me = (x, y, h, LENGTH_M, WIDTH_M)
            ob_x = roadmap.zone_offset_m(roadmap.zone_at(x)) + roadmap.OBSTACLE_X_M
            if abs(x - ob_x) < 4 and abs(y - roadmap.OBSTACLE_Y_M) < 3 and \
                    rectangles_overlap(me, (ob_x, roadmap.OBSTACLE_Y_M, 0.0, 2.0, 2.0)):
                return True
            for o in others:
                ox, oy, oh, _ = o[k]
                if abs(ox - x) < 6 and abs(oy - y) < 3 and \
                        rectangles_overlap(me, (ox, oy, oh, LENGTH_M, WIDTH_M)):
                    return True
        return False

    @staticmethod
    def _room(world, i, action, traj, others) -> float:
        lane = int(world.lane[i])
        room = ((roadmap.MERGE_END_M - roadmap.local_x(lane, world.x[i]))
                if roadmap.is_ramp(lane) else 100.0)
        lc = action in (control.LANE_LEFT, control.LANE_RIGHT)
        for k, (x, y, _, _) in enumerate(traj):
            for o in others:
                ox, oy = o[k][0], o[k][1]
                if lc:
                    room = min(room, abs(ox - x))
                elif ox > x and abs(oy - y) < 2.0:
                    room = min(room, ox - x)
        return room
