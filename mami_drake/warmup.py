"""Compiles (or loads from numba's on-disk cache) every compiled kernel, up front.

:func:`warm_up` builds the paper's mechanism and a sampled controller of every registered law
with a kernel (or of the laws asked for), and calls each compiled entry point once. The CLI
calls it before a simulation command (with a line on stderr when the cache is cold); the study
runner in the parent before it starts worker processes, so a process tree compiles at most
once (docs/compiled_kernels.md).

It lives above the control layer, whose laws it compiles: the kernels (the lowest layer)
import nothing above them.

A cold cache is not silent: :func:`compile_progress` writes a line when numba starts compiling
a kernel (with the time it took on the project's 2-core machine, :data:`ESTIMATES_S`) and one
when it has finished, whether the stream is a terminal or a pipe. The CLI keeps it on for the
whole command, so a kernel that compiles on its first use (after the warm-up) says so too.
"""

from __future__ import annotations

import contextlib
import time

import numpy as np

from mami_drake import kernels
from mami_drake.control.laws import LAWS
from mami_drake.control.period import compiled_period
from mami_drake.control.sampled import SampledMamiController
from mami_drake.kernels import compiled as K
from mami_drake.kernels.jit import is_cached
from mami_drake.mechanisms import load_mechanism

__all__ = ["ESTIMATES_S", "compile_progress", "warm_up", "warmed_laws"]


ESTIMATES_S = {
    "control_period_into (first)": 250.0,
    "control_period_into": 80.0,
    "plant_derivative": 40.0,
    "actuated_plant_derivative": 20.0,
    "model_step": 10.0,
    "tree_dynamics": 5.0,
}
"""Roughly how long numba takes to compile each kernel [s of wall time], by its function's name,
measured cold on the project's 2-core VM at a load average of 4-6 (other jobs running). A law's
control period is ``control_period_into__<law>``; the first one a process compiles also compiles
what every period shares (the mechanism's step, the estimator, the observer), hence its own
entry. A kernel not listed gets no estimate."""


def _kernel_name(dispatcher) -> str:
    py = getattr(dispatcher, "py_func", None)
    return getattr(py, "__name__", None) or getattr(dispatcher, "__name__", "a kernel")


def _estimate(name: str, first_period: bool = False) -> float | None:
    base = name.split("__")[0]
    if first_period and base == "control_period_into":
        return ESTIMATES_S["control_period_into (first)"]
    return ESTIMATES_S.get(name, ESTIMATES_S.get(base))


def _describe(name: str) -> str:
    """A kernel's name as a user reads it: a law's period by its law."""
    base, _, law = name.partition("__")
    return f"the {law} law's control period ({name})" if base == "control_period_into" and law else name


class _CompileLines:
    """numba's "numba:compile" listener: a line when an outermost compile starts and when it ends
    (a kernel's callees compile inside it, and are not lines of their own)."""

    def __init__(self, stream):
        self.stream = stream
        self.depth = 0
        self.started = 0.0
        self.name = ""
        self.count = 0
        self.periods = 0

    def on_start(self, event):
        if self.depth == 0:
            self.name = _kernel_name(event.data["dispatcher"])
            self.started = time.perf_counter()
            self.count += 1
            estimate = _estimate(self.name, first_period=self.periods == 0)
            self.periods += self.name.startswith("control_period_into")
            about = f"about {estimate:.0f} s on 2 shared cores" if estimate is not None else "no estimate"
            print(f"compiling {_describe(self.name)} ({about}; once, then cached)...", file=self.stream,
                  flush=True)
        self.depth += 1

    def on_end(self, event):
        self.depth -= 1
        if self.depth == 0:
            print(f"compiled {self.name} in {time.perf_counter() - self.started:.0f} s", file=self.stream,
                  flush=True)


_ACTIVE: list[_CompileLines] = []


@contextlib.contextmanager
def compile_progress(stream):
    """Within it, every kernel numba compiles (not one it loads from its cache) is announced on
    ``stream`` with its estimate, and its time once compiled; nested uses share the outer lines."""
    if _ACTIVE or stream is None:
        yield
        return
    from numba.core import event

    class Listener(event.Listener):
        def on_start(self, ev):
            lines.on_start(ev)

        def on_end(self, ev):
            lines.on_end(ev)

    lines = _CompileLines(stream)
    listener = Listener()
    _ACTIVE.append(lines)
    event.register("numba:compile", listener)
    try:
        yield
    finally:
        event.unregister("numba:compile", listener)
        _ACTIVE.remove(lines)


_WARMED: set[str] | None = None
"""The laws whose periods :func:`warm_up` has compiled or loaded in this process (None: none yet)."""


def warmed_laws() -> tuple[str, ...] | None:
    """The laws :func:`warm_up` has prepared in this process, sorted; None if it has not run. The
    study runner warms these (or every law, None) before it starts workers: a command that
    warmed the laws its runs use does not compile the others."""
    return None if _WARMED is None else tuple(sorted(_WARMED))


def warm_up(*, announce=None, laws=None) -> float:
    """Compiles (or loads from numba's cache) the kernel entry points; returns the seconds taken.

    Args:
        announce: a file (e.g. ``sys.stderr``) to which a line is written before compiling
            when the cache is cold (naming what will compile), then a line as each kernel starts
            compiling (with its estimate) and one as it ends (:func:`compile_progress`); None:
            silent.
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
    global _WARMED
    _WARMED = (_WARMED or set()) | {c.name for c in chosen}
    cold = [c.name for c in chosen if is_cached(compiled_period(c)) is False]
    if announce is not None and (kernels.cache_is_warm() is False or cold):
        todo = ["the mechanism's kernels"] if kernels.cache_is_warm() is False else []
        todo += [f"the {name} law's period" for name in cold]
        print(f"compiling the controller kernels (first run after an install or an edit): {', '.join(todo)}; "
              "a line per kernel follows", file=announce, flush=True)
    with compile_progress(announce):
        return _warm_up(chosen)


def _warm_up(chosen) -> float:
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
