import os

import pytest

import v2x_mass  # noqa: F401  first, before numpy: it keeps numpy's AVX-512 loops off (simd.py)

from hypothesis import settings

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

# Property tests are derandomised (the same examples every run, so CI cannot fail on a new one);
# `HYPOTHESIS_PROFILE=search python -m pytest tests/test_shield.py tests/test_invariants.py` is
# the longer random search, run as a benchmark.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("search", derandomize=False, deadline=None, max_examples=5000,
                          print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


@pytest.fixture(scope="session")
def episodes():
    """`episodes(seeds, config, policy)`: in-process episodes' metrics, on every core (the
    CPU-bound tests of the full tier take half the time on 2 cores; the same episodes)."""
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    from v2x_mass.simulator.runner import run_episode

    with ProcessPoolExecutor(os.cpu_count() or 1, mp.get_context("spawn")) as pool:
        def run(seeds, config, policy):
            seeds = list(seeds)
            return list(pool.map(run_episode, seeds, [config] * len(seeds),
                                 [policy] * len(seeds), chunksize=4))
        yield run
