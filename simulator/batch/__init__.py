"""Batched (vectorised numpy) kernels of the simulator: B episodes stepped at once."""
