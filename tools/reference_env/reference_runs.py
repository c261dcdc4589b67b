"""Run the authors' paper-time env (hkbharath/MARL-MASS at 77c365c) for comparison with the
paper profile (`v2x_mass.paper_shield`). Not part of the package; see README.md here.

    python reference_runs.py compare POLICY SHIELD FIRST_SEED EPISODES > episodes.jsonl
    python reference_runs.py dump POLICY SHIELD FIRST_SEED EPISODES EVERY > calls.jsonl
    python reference_runs.py trace POLICY SHIELD SEED > trace.jsonl

POLICY: rule (LANE_LEFT on the merge lane, else FASTER: `v2x_mass.policy.RulePolicy`) or
random (uniform over the 5 meta-actions, numpy Generator seeded with FIRST_SEED). SHIELD:
cbf-cav (paper-time MASS) or cbf-avs_cint (paper-time HSS). `compare` prints one line per
episode (mean speed m/s, merge %, min time headway s, crash, and the initial scene: each
vehicle's lane, x, y [m], speed [m/s] and whether it is controlled, for `on_their_scenes.py`);
`dump` prints the inputs and outputs of shield calls (every EVERY-th call, plus every call
with the adjacent row on or with the lane change refused), in `v2x_mass.paper_shield.Scene`
terms. `trace` prints one episode's scene (as `compare`), then its state after every decision
step (every vehicle, in the initial scene's order: x, y [m], heading [rad], speed [m/s]), for
`on_their_scenes.py --trace`.
"""

import json
import sys
import warnings

warnings.filterwarnings("ignore")

import numpy as np  # noqa: E402
import gym  # noqa: E402  (the stand-in in ./stub)
import highway_env  # noqa: E402,F401  (registers the envs)
from highway_env.vehicle.safe_controller import MDPLCVehicle  # noqa: E402
from highway_env.vehicle.safety import cbf as cbf_module  # noqa: E402
from highway_env.vehicle.safety import decentral_layer as layer  # noqa: E402

ETA = 0.0325            # paper-time cbf_eta
TAU_S = 0.5             # HEADWAY_TIME of every shielded config
MERGE_LANE = (320.0, 420.0)   # x range of the merge lane [m]; its centre is at y = 4 m
LANE_LEFT, FASTER = 0, 3

CONFIG = {"seed": 0, "simulation_frequency": 15, "duration": 20, "policy_frequency": 5,
          "COLLISION_REWARD": 200, "HIGH_SPEED_REWARD": 1, "HEADWAY_COST": 4,
          "HEADWAY_TIME": TAU_S, "MERGING_LANE_COST": 4, "traffic_density": 3,
          "action_masking": False, "lateral_control": "steer", "mixed_traffic": None,
          "traffic_type": "cav", "agent_reward": "default"}


def make_env(shield: str):
    cbf_module.CBFType.GAMMA_B = ETA
    cbf_module.CBFType.TAU = TAU_S
    env = gym.make("merge-multi-agent-v1")
    env.config.update(CONFIG, safety_guarantee=shield)
    return env


def actions(env, policy: str, rng) -> tuple:
    out = []
    for v in env.controlled_vehicles:
        if policy == "rule":
            on_merge = MERGE_LANE[0] <= v.position[0] < MERGE_LANE[1] and v.position[1] > 2.0
            out.append(LANE_LEFT if on_merge else FASTER)
        else:
            out.append(int(rng.integers(5)))
    return tuple(out)


def scene_of(env) -> list:
    """The episode's initial scene: each vehicle's lane, x, y [m], speed [m/s], controlled."""
    controlled = {id(v) for v in env.controlled_vehicles}
    return [["-".join(map(str, v.lane_index)), float(v.position[0]), float(v.position[1]),
             float(v.speed), id(v) in controlled] for v in env.road.vehicles]


def compare(policy: str, shield: str, first: int, n: int) -> None:
    env, rng = make_env(shield), np.random.default_rng(first)
    for seed in range(first, first + n):
        env.reset(is_training=False, testing_seeds=seed)
        scene = scene_of(env)
        done, steps, speed, min_headway = False, 0, 0.0, float("inf")
        while not done:
            _, _, done, info = env.step(actions(env, policy, rng))
            steps += 1
            speed += info["average_speed"]
            min_headway = min(min_headway, info["min_headway"])
        print(json.dumps({"seed": seed, "shield": shield, "policy": policy,
                          "speed": speed / steps, "merge": info.get("merge_percent"),
                          "min_headway": min_headway, "crashed": bool(env.is_crashed()),
                          "cavs": len(env.controlled_vehicles), "scene": scene}), flush=True)


def dump(policy: str, shield: str, first: int, n: int, every: int) -> None:
    last, calls = {}, []
    slots_of = layer.muliti_agent_state
    permission_of = cbf_module.CBF_AV.is_lc_allowed
    get_safe_action = MDPLCVehicle.get_safe_action

    def slots(cbf, vehicle, road, perception_dist, is_ma_dynamics=False):
        out = slots_of(cbf, vehicle, road, perception_dist, is_ma_dynamics)
        last["slots"], last["constrain_adj"] = out, bool(cbf.constrain_adj)
        return out

    def permission(self, f, g, x, u):
        last["lc"] = bool(permission_of(self, f, g, x, u))
        return last["lc"]

    def safe_action(self, dt):
        self.speed_before = self.speed
        return get_safe_action(self, dt)

    def other(s, a=None, gp=None):
        if s is None:
            return None
        d = {"x": float(s["x"]), "vx": float(s["vx"])}
        if a is not None:
            d.update(accel=float(a["acceleration"]), g=float(gp["vx"]))
        return d

    def recorded(fn, mode):
        def call(cbf, action, vehicle, road, dt, safe_dist, perception_dist=None):
            ego, g_prev = vehicle.to_dict(), float(vehicle.fg_params["g"]["vx"])
            nominal = float(action["acceleration"])
            out = fn(cbf, action, vehicle, road, dt, safe_dist, perception_dist)
            if mode == "mass":
                s_ol, s_oa, s_oar, a_ol, a_oa, gp = last["slots"]
                sl = [other(s_ol, a_ol, gp["ol"]), other(s_oa, a_oa, gp["oa"]), other(s_oar)]
            else:
                sl = [other(s) for s in last["slots"]]
            calls.append({"mode": mode, "x": float(ego["x"]), "speed": float(vehicle.speed_before),
                          "vx": float(ego["vx"]), "g": g_prev, "nominal_accel": nominal,
                          "leader": sl[0], "adjacent": sl[1], "adjacent_rear": sl[2],
                          "constrain_adj": mode == "mass" and last["constrain_adj"],
                          "out_accel": float(out[0]["acceleration"]),
                          "lane_change_ok": last["lc"],
                          "collaborate_adj": mode == "mass" and bool(vehicle.collaborate_adj)})
            return out
        return call

    layer.muliti_agent_state = slots
    cbf_module.CBF_AV.is_lc_allowed = permission
    MDPLCVehicle.get_safe_action = safe_action
    layer.safe_action_cav = recorded(layer.safe_action_cav, "mass")
    layer.safe_action_av_state = recorded(layer.safe_action_av_state, "hss")
    env, rng, k = make_env(shield), np.random.default_rng(first), 0
    for seed in range(first, first + n):
        env.reset(is_training=False, testing_seeds=seed)
        done = False
        while not done:
            _, _, done, _ = env.step(actions(env, policy, rng))
            for c in calls:
                if k % every == 0 or c["constrain_adj"] or not c["lane_change_ok"]:
                    print(json.dumps(dict(c, seed=seed)), flush=True)
                k += 1
            calls.clear()


def trace(policy: str, shield: str, seed: int) -> None:
    env, rng = make_env(shield), np.random.default_rng(seed)
    env.reset(is_training=False, testing_seeds=seed)
    order = list(env.road.vehicles)
    print(json.dumps({"seed": seed, "shield": shield, "policy": policy,
                      "scene": scene_of(env)}), flush=True)

    def state(step):
        return {"step": step, "vehicles": [[float(v.position[0]), float(v.position[1]),
                                            float(v.heading), float(v.speed)] for v in order]}
    print(json.dumps(state(0)), flush=True)
    done, step = False, 0
    while not done:
        _, _, done, _ = env.step(actions(env, policy, rng))
        step += 1
        print(json.dumps(state(step)), flush=True)


if __name__ == "__main__":
    cmd, policy, shield, first = sys.argv[1:5]
    n = sys.argv[5] if len(sys.argv) > 5 else "1"
    if cmd == "compare":
        compare(policy, shield, int(first), int(n))
    elif cmd == "trace":
        trace(policy, shield, int(first))
    else:
        dump(policy, shield, int(first), int(n), int(sys.argv[6]))
