"""The world (our reimplementation of highway-env's on-ramp merge), physics, collisions,
metrics, rewards, rendering (highway-env's viewer), the in-process runner and the PettingZoo
environment."""


def make_env(*args, **kwargs):
    """The PettingZoo ParallelEnv of the on-ramp merge (see `simulator.env.MergeParallelEnv`)."""
    from .env import make_env as _make_env
    return _make_env(*args, **kwargs)


def make_vector_env(*args, **kwargs):
    """`num_envs` merges as one batch, Gymnasium vector style (see
    `simulator.batch.vector_env.MergeVectorEnv`)."""
    from .batch.vector_env import make_vector_env as _make
    return _make(*args, **kwargs)
