"""`python -m tools.cli ...`: the `v2x-mass` command."""

import sys

from v2x_mass.tools.cli import main

if __name__ == "__main__":
    sys.exit(main())
