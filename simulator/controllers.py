"""The six controllers of the paper's Table as named configurations (DESIGN §9).

| name          | shield | reward  | paper row      |
|---------------|--------|---------|----------------|
| marl-mass     | mass   | custom  | MARL-MASS      |
| marl-mass-wdr | mass   | default | MARL-MASS-wDR  |
| marl-hss-wcr  | hss    | custom  | MARL-HSS-wCR   |
| marl-hss      | hss    | default | MARL-HSS       |
| marl-cs       | cs     | default | MARL-CS        |
| unsafe        | none   | default | Unsafe MARL    |
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Controller:
    name: str
    shield: str
    reward: str
    paper_row: str
    paper: dict          # the paper's Table: min headway s, speed m/s, merge %


_PAPER_KEYS = ("min_headway_s", "mean_speed_mps", "merge_percent")
#  name, shield, reward, paper row, the paper's Table: min headway [s], speed [m/s], merging [%]
_TABLE = (
    ("marl-mass", "mass", "custom", "MARL-MASS", (0.59, 24.71, 83.36)),
    ("marl-mass-wdr", "mass", "default", "MARL-MASS-wDR", (0.59, 23.23, 69.26)),
    ("marl-hss-wcr", "hss", "custom", "MARL-HSS-wCR", (0.64, 23.87, 69.95)),
    ("marl-hss", "hss", "default", "MARL-HSS", (0.72, 21.95, 52.75)),
    ("marl-cs", "cs", "default", "MARL-CS", (0.00, 25.83, 89.08)),
    ("unsafe", "none", "default", "Unsafe MARL", (0.00, 26.26, 76.91)),
)
CONTROLLERS = {name: Controller(name, shield, reward, row, dict(zip(_PAPER_KEYS, paper)))
               for name, shield, reward, row, paper in _TABLE}


def evaluation_score(speed_mps: float, merge_percent: float, collisions: int) -> float:
    """The score that ranks evaluations (the `best` actor of a run, the bundled seed of a
    controller): mean speed / 30 m/s + merging / 100 % - 10 per collision."""
    return speed_mps / 30.0 + merge_percent / 100.0 - 10.0 * collisions


# the actor files of a trained run folder, by the rule that chose them (simulator.mappo.train)
CHECKPOINTS = {"best": "actor-best.npz",                # the best evaluation score
               "best-reward": "actor-best-reward.npz",  # the best mean evaluation reward
               "last": "actor-last.npz"}                # the latest evaluated


def get(name: str) -> Controller:
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name]
