import numpy as np


class Space:
    def __init__(self, *a, **k):
        self.shape = k.get("shape")


class Box(Space):
    def __init__(self, low=None, high=None, shape=None, dtype=np.float32):
        self.low, self.high, self.shape, self.dtype = low, high, shape, dtype


class Discrete(Space):
    def __init__(self, n):
        self.n = n


class Tuple(Space):
    def __init__(self, spaces):
        self.spaces = tuple(spaces)


class Dict(Space):
    def __init__(self, spaces=None, **kw):
        self.spaces = spaces or kw
