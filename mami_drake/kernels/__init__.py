"""Compiled kernels: the per-period computation as one numba call (see :mod:`.compiled`).

The kernels are compiled on first use and cached on disk by numba (``njit(cache=True)``,
next to the sources, or in ``NUMBA_CACHE_DIR``): the first process on a fresh checkout
compiles them once (about 35 s on this project's 2-core CI machine), every later process
loads them (well under a second). :func:`warm_up` does it up front; the study runner calls it
in the parent before it starts worker processes, so a process tree compiles at most once.
"""

from __future__ import annotations

import time

__all__ = ["cache_is_warm", "warm_up"]


def cache_is_warm() -> bool | None:
    """Whether numba's cache holds the kernels for the current sources (None: cannot tell)."""
    try:
        from mami_drake.kernels import compiled as K

        return bool(K.control_period_into._cache._cache_file._load_index())  # numba internals
    except Exception:  # noqa: BLE001 - an unknown numba layout: no answer, not an error
        return None


def warm_up(*, announce=None) -> float:
    """Compiles (or loads from numba's cache) every kernel entry point; returns the seconds taken.

    Args:
        announce: a file (e.g. ``sys.stderr``) to which one line is written before compiling
            when the cache is cold; None: silent.
    """
    import numpy as np

    if announce is not None and cache_is_warm() is False:
        print("compiling the controller kernels (first run only; about a minute on 2 cores)...", file=announce)

    from mami_drake.control.laws import Adaptive
    from mami_drake.control.sampled import SampledMamiController
    from mami_drake.kernels import compiled as K
    from mami_drake.mechanisms import load_mechanism

    start = time.perf_counter()
    model = load_mechanism("parallel")
    kernel = model.compiled_kernel()
    c = SampledMamiController(settings=Adaptive(), model=model, period=1e-3, hold=1e-3)
    MF, MI, LF, LI = c.kernel
    n = model.n_phi
    xs = np.concatenate([model.solve_closure(model.phi0).q, np.zeros(model.num_velocities)])
    desired = np.concatenate([model.home_pose, np.zeros(6)])
    memory = np.zeros(c.memory_size)
    K.control_period_into(MF, MI, LF, LI, 0.0, xs, desired, desired, np.zeros(n), np.zeros(n), np.zeros(
        sum(s for _, s in c.diagnostics_layout)), memory)
    q0 = xs[: model.num_positions]
    K.plant_derivative(MF, MI, np.concatenate([model.phi0, np.zeros(n)]), np.zeros(n), q0, 0.0)
    K.reduced_state_warm(MF, MI, model.phi0, np.zeros(n), q0, 0.0)
    kernel.step(model.phi0, np.zeros(n), kernel.y_home())
    return time.perf_counter() - start
