"""MARL-CS's supervisor predicts what the world then does (simulator/supervisor.py)."""

import numpy as np
import pytest

from v2x_mass import control
from v2x_mass.config import EpisodeConfig
from v2x_mass.dynamics import TICKS_PER_DECISION

from simulator import supervisor
from simulator.runner import Episode


@pytest.mark.parametrize("profile", ["provable", "paper:steering=paper-time"])
def test_the_prediction_is_the_worlds_motion(profile):
    """Every CAV left at IDLE (and not overruled) drives exactly the supervisor's 24-tick
    prediction, in either steering form of the world (the paper-time one once diverged by
    0.5 m on the ramp: the prediction used the default form)."""
    ep = Episode(3, EpisodeConfig(shield="cs", profile=profile))
    ep.observations()
    w = ep.world
    predicted = {}
    for i in w.cav_ids:
        targets = ep.cores[i].targets or control.initial_targets(int(w.lane[i]),
                                                                 float(w.speed[i]))
        predicted[i] = np.array(supervisor.prediction(w, i, targets))[:, :2]
    idle = {i: control.IDLE for i in w.cav_ids}
    driven = {i: [] for i in w.cav_ids}
    for _ in range(supervisor.HORIZON_TICKS // TICKS_PER_DECISION):
        ep.observations()
        assert ep.supervisor.filter(w, ep.cores, idle) == idle   # no CAV overruled here
        ep.step_decision(idle, lambda e: [driven[i].append((w.x[i], w.y[i])) for i in w.cav_ids])
        assert not ep.done
    assert len(w.cav_ids) >= 7
    for i in w.cav_ids:
        assert np.abs(np.array(driven[i]) - predicted[i]).max() < 1e-9, i
