"""Compiles (or loads from numba's on-disk cache) every compiled kernel, up front.

:func:`warm_up` builds the paper's mechanism and a sampled controller of every registered law
with a kernel (or of the laws asked for), and calls each compiled entry point once. The CLI
calls it before a simulation command (with a line on stderr when the cache is cold); the study
runner in the parent before it starts worker processes, so a process tree compiles at most
once (docs/compiled_kernels.md).

It lives above the control layer, whose laws it compiles: the kernels (the lowest layer)
import nothing above them.
"""

from __future__ import annotations

import time

import numpy as np

from mami_drake import kernels
from mami_drake.control.laws import LAWS
from mami_drake.control.period import compiled_period
from mami_drake.control.sampled import SampledMamiController
from mami_drake.kernels import compiled as K
from mami_drake.kernels.jit import is_cached
from mami_drake.mechanisms import load_mechanism

__all__ = ["warm_up"]


def warm_up(*, announce=None, laws=None) -> float:
    """Compiles (or loads from numba's cache) the kernel entry points; returns the seconds taken.

    Args:
        announce: a file (e.g. ``sys.stderr``) to which one line is written before compiling
            when the cache is cold; None: silent.
        laws: the names of the laws whose control period to compile (each is its own entry
            point, about a minute of CPU each when cold); None: every registered law with a
            kernel. The mechanism's kernels are compiled in any case; a law left out compiles
            on its first use (numba), and is cached then.

    Raises:
        ValueError: ``laws`` names a law that is not registered.
    """
    unknown = [] if laws is None else sorted(set(laws) - set(LAWS))
    if unknown:
        raise ValueError(f"warm_up: no registered law named {', '.join(map(repr, unknown))} (registered: "
                         f"{', '.join(sorted(LAWS))})")
    chosen = [c for c in LAWS.values() if c.kernel is not None and (laws is None or c.name in laws)]
    if announce is not None and (kernels.cache_is_warm() is False
                                 or any(is_cached(compiled_period(c)) is False for c in chosen)):
        print("compiling the controller kernels (first run after an install or an edit; a few minutes "
              "on 2 cores)...", file=announce, flush=True)

    start = time.perf_counter()
    model = load_mechanism("parallel")
    kernel = model.compiled_kernel()
    MF, MI = kernel.MF, kernel.MI
    n = model.n_phi
    xs = np.concatenate([model.solve_closure(model.phi0).q, np.zeros(model.num_velocities)])
    desired = np.concatenate([model.home_pose, np.zeros(6)])
    for settings_class in chosen:
        settings = settings_class()
        true_model = model if settings.bounds == "oracle" else None
        c = SampledMamiController(settings=settings, model=model, true_model=true_model, period=1e-3, hold=1e-3)
        MF, MI, LF, LI = c.kernel
        period_into = compiled_period(settings_class)
        period_into(MF, MI, LF, LI, 0.0, xs, desired, desired, np.zeros(n), np.zeros(n), np.zeros(
            sum(s for _, s in c.diagnostics_layout)), np.zeros(c.memory_size))
    q0 = xs[: model.num_positions]
    K.plant_derivative(MF, MI, np.concatenate([model.phi0, np.zeros(n)]), np.zeros(n), q0, 0.0)
    K.reduced_state_warm(MF, MI, model.phi0, np.zeros(n), q0, 0.0)
    kernel.step(model.phi0, np.zeros(n), kernel.home_hint())
    return time.perf_counter() - start
