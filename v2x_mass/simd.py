"""One float64 result on every x86 machine: numpy's AVX-512 loops are kept out.

numpy dispatches its float64 transcendental loops (exp, log, sin, cos, arctan, ...) to SVML-based
AVX-512 code where the CPU has it (dispatch target `X86_V4`); those round differently from libm
in the last bit, while the AVX2 and baseline loops call libm, as Python's `math` does. The
scalar runner mixes `math` and numpy, the batched simulator is numpy, and both must give the same
digest, on every machine of a cluster too (DESIGN: determinism). So before numpy is first
imported, the AVX-512 dispatch targets are switched off (`NPY_DISABLE_CPU_FEATURES`); a user's
own setting of that variable is kept. Measured on an AMD EPYC with AVX-512 (2026-12-24):
`np.exp`/`np.log`/`np.sin` differ from `math` on 100,001 points with `X86_V4` on, equal with it
off.
"""

from __future__ import annotations

import os
import sys
import warnings

# numpy >= 2.4 names (X86_V4 and above); older numpy names the same loops AVX512F/AVX512_SKX
AVX512_TARGETS = ("X86_V4", "AVX512_ICL", "AVX512_SPR", "AVX512F", "AVX512_SKX")


def keep_libm_rounding() -> None:
    """Switch numpy's AVX-512 float64 loops off if numpy is not imported yet, then import it
    (numpy warns about the names its version does not dispatch; that warning is expected)."""
    imported_before = "numpy" in sys.modules
    if not imported_before:
        os.environ.setdefault("NPY_DISABLE_CPU_FEATURES", " ".join(AVX512_TARGETS))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ImportWarning)
        warnings.filterwarnings("ignore", message=".*cannot disable CPU features.*")
        import numpy  # noqa: F401
    on = avx512_dispatched()
    if on:
        why = ("numpy was imported before v2x_mass" if imported_before
               else "NPY_DISABLE_CPU_FEATURES leaves them on")
        warnings.warn(f"numpy uses its AVX-512 loops ({' '.join(on)}; {why}): float64 results, "
                      "and so digests, can differ in the last bit from the batched simulator's "
                      "and from other machines'; import v2x_mass first", RuntimeWarning,
                      stacklevel=3)


def avx512_dispatched() -> list[str]:
    """The AVX-512 dispatch targets numpy uses in this process (empty: libm rounding, as every
    other machine); non-empty where numpy was imported before v2x_mass or the user enabled them."""
    try:
        from numpy._core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    except ImportError:          # numpy < 2: numpy.core
        from numpy.core._multiarray_umath import __cpu_dispatch__, __cpu_features__
    return [t for t in __cpu_dispatch__ if t in AVX512_TARGETS and __cpu_features__.get(t)]
