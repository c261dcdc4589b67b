"""Vehicle constants and the kinematic bicycle model (spec §2.1, §2.2), in SI units.

The world integrates every vehicle with `bicycle_step`; the shield predicts with the same
explicit-Euler discretisation, so what it proves is about the integrator the world really runs:
position advances with the speed at the start of the tick, then speed += a * dt (clamped at 0).
"""

from __future__ import annotations

import math

import numpy as np

DT_S = 1.0 / 15.0                 # one tick
TICKS_PER_DECISION = 3            # policy at 5 Hz
DECISIONS_PER_EPISODE = 100       # 20 s
TICKS_PER_EPISODE = TICKS_PER_DECISION * DECISIONS_PER_EPISODE

LENGTH_M = 5.0
WIDTH_M = 2.0
A_MIN_MPS2 = -12.5                # strongest braking of a CAV
A_MAX_MPS2 = 6.0                  # strongest acceleration of a CAV
MAX_SPEED_MPS = 40.0
MAX_STEERING_RAD = math.pi / 3.0


def slip_angle(steering: float) -> float:
    """beta = atan(tan(delta) / 2) for l_f = l_r = L / 2."""
    return math.atan(0.5 * math.tan(steering))


def course_cos(heading: float, steering: float) -> float:
    """g = cos(psi + beta): the share of speed that moves the vehicle along x this tick."""
    return math.cos(heading + slip_angle(steering))


def bicycle_step(x, y, heading, speed, accel, steering, dt=DT_S):
    """One explicit-Euler tick of the kinematic bicycle model; works on scalars or arrays.

    Returns (x, y, heading, speed) after the tick. Speeds never go negative.
    """
    beta = np.arctan(0.5 * np.tan(steering))
    x_n = x + speed * np.cos(heading + beta) * dt
    y_n = y + speed * np.sin(heading + beta) * dt
    h_n = heading + speed * np.sin(beta) / (LENGTH_M / 2.0) * dt
    v_n = np.maximum(speed + accel * dt, 0.0)
    return x_n, y_n, h_n, v_n
