"""Minimal stand-in for the old gym API the reference env imports (comparison runs only)."""
import logging as _logging
from . import spaces
from .envs import registration as _reg


class Env:
    metadata = {}
    def close(self):
        pass


class Wrapper(Env):
    def __init__(self, env):
        self.env = env
    def __getattr__(self, name):
        return getattr(self.env, name)
    def step(self, action):
        return self.env.step(action)
    def reset(self, **kw):
        return self.env.reset(**kw)


class _Logger:
    def set_level(self, level):
        pass
logger = _Logger()


def make(env_id, **kw):
    return _reg.make(env_id, **kw)
