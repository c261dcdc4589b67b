"""Operator commands behind the `v2x-mass` console script."""
