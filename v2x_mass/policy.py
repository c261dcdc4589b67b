"""Lane-change policies that a vehicle can run: idle, random, and trained actors.

A trained actor is an `.npz` file holding a small MLP (the MAPPO actor's weights, exported from
torch): `w0, b0, w1, b1, ..., wK, bK` with ReLU between layers and argmax (greedy) or a sample
over the output logits. Inference is numpy, one observation row at a time, so an agent process
never imports torch and gives the same action as the in-process runner whatever the batch.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from .control import FASTER, IDLE, LANE_LEFT, N_ACTIONS
from .observation import OBS_SIZE, ego_position_m
from .paper_shield import PROFILES
from .roadmap import LANE_WIDTH_M, MERGE_END_M, MERGE_START_M
from .errors import UserError

FORMAT = "v2x-mass-actor-1"


class PolicyError(UserError, ValueError):
    """A policy that cannot be loaded: unknown name, missing, corrupt or incompatible file."""


def _stream(episode_seed: int, vehicle_id: int) -> np.random.Generator:
    return np.random.default_rng([episode_seed, vehicle_id, 0x5EED])


class IdlePolicy:
    name = "idle"

    def reset(self, episode_seed: int, vehicle_id: int) -> None:
        pass

    def act(self, obs: np.ndarray) -> int:
        return IDLE


class RandomPolicy:
    """Uniform meta-actions from a Generator keyed by (episode seed, vehicle id)."""

    name = "random"

    def reset(self, episode_seed: int, vehicle_id: int) -> None:
        self.rng = _stream(episode_seed, vehicle_id)

    def act(self, obs: np.ndarray) -> int:
        return int(self.rng.integers(N_ACTIONS))


class RulePolicy:
    """A simple rule: on the merge lane, ask for LANE_LEFT; elsewhere FASTER. The shield
    decides whether a lane change or an acceleration is safe."""

    name = "rule"

    def reset(self, episode_seed: int, vehicle_id: int) -> None:
        pass

    def act(self, obs: np.ndarray) -> int:
        x_m, y_m = ego_position_m(obs)
        if MERGE_START_M <= x_m < MERGE_END_M and y_m > LANE_WIDTH_M / 2:
            return LANE_LEFT
        return FASTER


class ActorPolicy:
    """A trained MLP actor; greedy by default, or sampled from a per-vehicle Generator."""

    def __init__(self, layers: list[tuple[np.ndarray, np.ndarray]], name: str, greedy: bool = True):
        self.layers = layers
        self.name = name
        self.greedy = greedy

    def reset(self, episode_seed: int, vehicle_id: int) -> None:
        self.rng = _stream(episode_seed, vehicle_id)

    def logits(self, obs: np.ndarray) -> np.ndarray:
        h = np.asarray(obs, dtype=np.float64).reshape(-1)
        for k, (w, b) in enumerate(self.layers):
            h = h @ w + b
            if k < len(self.layers) - 1:
                h = np.maximum(h, 0.0)
        return h

    def act(self, obs: np.ndarray) -> int:
        z = self.logits(obs)
        if self.greedy:
            return int(np.argmax(z))
        p = np.exp(z - z.max())
        p /= p.sum()
        return int(self.rng.choice(N_ACTIONS, p=p))


def save_actor(path: str | Path, layers: list[tuple[np.ndarray, np.ndarray]]) -> None:
    arrays = {"format": np.array(FORMAT)}
    for k, (w, b) in enumerate(layers):
        arrays[f"w{k}"], arrays[f"b{k}"] = w, b
    tmp = Path(path).with_suffix(".tmp")
    with tmp.open("wb") as f:
        np.savez(f, **arrays)
    tmp.replace(path)               # atomic: a kill never leaves half a policy file


def load_actor(path: str | Path, greedy: bool = True) -> ActorPolicy:
    p = Path(path)
    if not p.is_file():
        raise PolicyError(f"policy file {p} not found")
    try:
        with np.load(p, allow_pickle=False) as z:
            if "format" not in z.files or str(z["format"]) != FORMAT:
                raise PolicyError(f"{p}: not a {FORMAT} file")
            layers = []
            k = 0
            while f"w{k}" in z.files:
                layers.append((z[f"w{k}"].astype(np.float64), z[f"b{k}"].astype(np.float64)))
                k += 1
    except PolicyError:
        raise
    except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as e:
        raise PolicyError(f"{p}: corrupt policy file ({e.__class__.__name__})") from None
    if not layers:
        raise PolicyError(f"{p}: no layers")
    dim = OBS_SIZE
    for k, (w, b) in enumerate(layers):
        if w.ndim != 2 or w.shape[0] != dim or b.shape != (w.shape[1],):
            raise PolicyError(f"{p}: layer {k} has shape {w.shape}, expected ({dim}, ...)")
        if not (np.isfinite(w).all() and np.isfinite(b).all()):
            raise PolicyError(f"{p}: layer {k} holds non-finite weights")
        dim = w.shape[1]
    if dim != N_ACTIONS:
        raise PolicyError(f"{p}: output size {dim}, expected {N_ACTIONS}")
    return ActorPolicy(layers, name=p.stem, greedy=greedy)


BUILTIN = {"idle": IdlePolicy, "random": RandomPolicy, "rule": RulePolicy}
BUNDLED_DIR = Path(__file__).parent / "policies"
CONTROLLER_NAMES = ("marl-mass", "marl-mass-wdr", "marl-hss-wcr", "marl-hss", "marl-cs", "unsafe")
# the paper's budget: the best seed's actor of a 20,000-episode run, one per controller and
# shield profile (`v2x-mass table --runs ... --bundle DIR` chooses and writes them)
BUDGET_EPISODES = 20_000
BUDGET_DIR = BUNDLED_DIR / f"{BUDGET_EPISODES}"
BUDGET_PROFILES = PROFILES            # one bundle folder per shield profile


def bundled_path(controller: str, seed: int = 0) -> Path:
    """The bundled 1,000-episode actor of a controller (seed 0 by default): the Table's set."""
    return BUNDLED_DIR / f"{controller}-s{seed}.npz"


def budget_path(controller: str, profile: str) -> Path:
    """The bundled best 20,000-episode actor of a controller under a shield profile
    (`profile` is the profile's name: provable or paper)."""
    return BUDGET_DIR / profile / f"{controller}.npz"


def best_bundled(profile: str = "provable") -> str:
    """The default policy of a profile (its name): MARL-MASS at the paper's budget for that
    profile where shipped, else the 1,000-episode MARL-MASS actor, else the rule."""
    if budget_path("marl-mass", profile).is_file():
        return f"marl-mass@{profile}"
    return "marl-mass" if bundled_path("marl-mass").is_file() else "rule"


def resolve(spec: str, profile: str = "provable") -> str:
    """`spec` with "best" made concrete for the shield profile named `profile`: what a run
    records and hands to its agents, so that every process runs the same actor."""
    return best_bundled(profile) if spec == "best" else spec


def make_policy(spec: str, profile: str = "provable"):
    """A policy by name (idle, random, rule, best, a controller, CONTROLLER@PROFILE) or by actor
    file path; "best" is the best bundled policy of the shield profile named `profile`."""
    spec = resolve(spec, profile)
    if spec in BUILTIN:
        return BUILTIN[spec]()
    if spec in CONTROLLER_NAMES:
        path = bundled_path(spec)
        if not path.is_file():
            raise PolicyError(f"no bundled policy for {spec!r} yet ({path.name} is not shipped)")
        return load_actor(path)
    controller, at, budget_profile = spec.partition("@")
    if at and controller in CONTROLLER_NAMES and budget_profile in BUDGET_PROFILES:
        path = budget_path(controller, budget_profile)
        if not path.is_file():
            raise PolicyError(f"no bundled {BUDGET_EPISODES:,}-episode policy for {spec!r} yet "
                              f"({path.relative_to(BUNDLED_DIR)} is not shipped)")
        return load_actor(path)
    if spec.endswith(".npz") or Path(spec).exists():
        return load_actor(spec)
    raise PolicyError(f"unknown policy {spec!r}; use idle, random, rule, best, a controller name "
                      f"({', '.join(CONTROLLER_NAMES)}), CONTROLLER@PROFILE (its best "
                      f"{BUDGET_EPISODES:,}-episode actor; PROFILE: "
                      f"{' or '.join(BUDGET_PROFILES)}) or a path to an actor .npz")
