"""The world (our reimplementation of highway-env's on-ramp merge), physics, collisions,
metrics, rewards, rendering (highway-env's viewer), the in-process runner and the PettingZoo
environment."""


def make_env(*args, **kwargs):
    """The PettingZoo ParallelEnv of the on-ramp merge (see `simulator.env.MergeParallelEnv`)."""
    from .env import make_env as _make_env
    return _make_env(*args, **kwargs)
