"""The world: highway-env on-ramp merging, physics, collisions, metrics, rewards, rendering,
the in-process runner and the PettingZoo environment."""


def make_env(*args, **kwargs):
    """The PettingZoo ParallelEnv of the on-ramp merge (see `simulator.env.MergeParallelEnv`)."""
    from .env import make_env as _make_env
    return _make_env(*args, **kwargs)
