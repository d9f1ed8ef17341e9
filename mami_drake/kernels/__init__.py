"""Compiled kernels: the mechanism's numerics (:mod:`.compiled`), the small linear algebra
(:mod:`.linalg`) and how the project compiles (:mod:`.jit`).

The kernels are compiled on first use and cached on disk by numba (``njit(cache=True)``) in a
directory of their own, keyed on the package's sources (:func:`.jit.cache_directory`): the
first process after an install or an edit compiles them once (the period once per law:
several minutes of CPU on a 2-core machine, docs/compiled_kernels.md), every later process
loads them (a few seconds). :func:`mami_drake.warmup.warm_up` (a layer above: it builds a
controller of every law) does it up front; :func:`cache_is_warm` tells whether it will compile.
This package imports nothing of the layers above it (tests/test_layers.py).
"""

from __future__ import annotations

__all__ = ["cache_is_warm"]


def cache_is_warm() -> bool | None:
    """Whether numba's cache holds the kernels for the current sources (None: cannot tell)."""
    try:
        from mami_drake.kernels import jit

        directory = jit.CACHE_DIRECTORY
        return directory.is_dir() and any(directory.rglob("*.nbi"))
    except Exception:  # noqa: BLE001 - an unknown layout: no answer, not an error
        return None
