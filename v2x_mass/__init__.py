"""v2x-mass runtime: messages, topology, shields and the sans-IO vehicle core.

This package knows nothing of highway-env's world objects (DESIGN §1); the simulator depends on
it, never the other way round.
"""

__version__ = "0.1.0"

from v2x_mass.simd import keep_libm_rounding as _keep_libm_rounding

_keep_libm_rounding()   # before any module imports numpy (v2x_mass/simd.py)
