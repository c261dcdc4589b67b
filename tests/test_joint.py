"""Leader-to-follower resolution against the joint QP of the same tick."""

from v2x_mass.simulator.runner import Episode, EpisodeConfig
from v2x_mass.joint import tick_gap
from v2x_mass.policy import RandomPolicy


def test_decentralised_solution_is_feasible_for_the_joint_problem():
    results = []
    for seed in (1, 2):
        ep = Episode(seed, EpisodeConfig(shield="mass"))
        pols = {i: RandomPolicy() for i in ep.world.cav_ids}
        for i, p in pols.items():
            p.reset(seed, i)

        def hook(e):
            if e.tick % 4 == 0:
                r = tick_gap({i: c.last_call for i, c in e.cores.items() if c.last_call})
                if r is not None:
                    results.append(r)
        while not ep.done:
            ep.step_decision({i: pols[i].act(None) for i in ep.world.cav_ids}, hook)
    assert len(results) > 50
    assert max(v for _, v in results) <= 1e-7          # decentralised u meets every joint row
    # the joint optimum is never worse (up to the interior-point tolerance of Clarabel)
    assert min(g for g, _ in results) >= -1e-4
