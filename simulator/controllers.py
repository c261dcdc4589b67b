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


CONTROLLERS = {c.name: c for c in (
    Controller("marl-mass", "mass", "custom", "MARL-MASS",
               {"min_headway_s": 0.59, "mean_speed_mps": 24.71, "merge_percent": 83.36}),
    Controller("marl-mass-wdr", "mass", "default", "MARL-MASS-wDR",
               {"min_headway_s": 0.59, "mean_speed_mps": 23.23, "merge_percent": 69.26}),
    Controller("marl-hss-wcr", "hss", "custom", "MARL-HSS-wCR",
               {"min_headway_s": 0.64, "mean_speed_mps": 23.87, "merge_percent": 69.95}),
    Controller("marl-hss", "hss", "default", "MARL-HSS",
               {"min_headway_s": 0.72, "mean_speed_mps": 21.95, "merge_percent": 52.75}),
    Controller("marl-cs", "cs", "default", "MARL-CS",
               {"min_headway_s": 0.00, "mean_speed_mps": 25.83, "merge_percent": 89.08}),
    Controller("unsafe", "none", "default", "Unsafe MARL",
               {"min_headway_s": 0.00, "mean_speed_mps": 26.26, "merge_percent": 76.91}),
)}


def get(name: str) -> Controller:
    if name not in CONTROLLERS:
        raise ValueError(f"unknown controller {name!r}; choose one of {', '.join(CONTROLLERS)}")
    return CONTROLLERS[name]
