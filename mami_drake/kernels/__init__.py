"""Compiled kernels: the per-period computation as one numba call (see :mod:`.compiled`)."""
