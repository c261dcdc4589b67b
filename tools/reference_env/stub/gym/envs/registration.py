import importlib

_REG = {}


def register(id, entry_point, **kw):
    _REG[id] = entry_point


def make(id, **kw):
    mod, _, cls = _REG[id].partition(":")
    return getattr(importlib.import_module(mod), cls)(**kw)
