import os

from hypothesis import settings

os.environ.setdefault("SDL_VIDEODRIVER", "offscreen")

# Property tests are derandomised (the same examples every run, so CI cannot fail on a new one);
# `HYPOTHESIS_PROFILE=search python -m pytest tests/test_shield.py tests/test_invariants.py` is
# the longer random search, run as a benchmark.
settings.register_profile("ci", derandomize=True, deadline=None, print_blob=True)
settings.register_profile("search", derandomize=False, deadline=None, max_examples=5000,
                          print_blob=True)
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
