"""The one study runner: many runs, in order, in worker processes, with progress.

Every study (the comparison, the Monte Carlo, the trade-off) maps a picklable function
over its tasks with :func:`map_runs`. A run that fails with one of the project's own
errors (:data:`RUN_ERRORS`: a loop that cannot close, a refused assumption, a singular
Jacobian, an impossible model or scenario) is a data point, recorded with its one-line
reason by :func:`failure_text`; any other exception is a bug and propagates.
"""

from __future__ import annotations

import multiprocessing
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed

from mami_drake.control.common import AssumptionViolation, SingularJacobianError
from mami_drake.mechanisms.base import ClosureError, MechanismError
from mami_drake.plants.exact import JointLimitExceeded
from mami_drake.simulation import SimulationDiverged

__all__ = ["RUN_ERRORS", "failure_text", "map_runs"]

RUN_ERRORS = (
    ClosureError,
    AssumptionViolation,
    SingularJacobianError,
    MechanismError,
    SimulationDiverged,
    JointLimitExceeded,
)
"""The errors a run may legitimately end with: the project's own, each with a message."""


def failure_text(exc: BaseException) -> str:
    """The first line of an error's message (its type's name when it has none)."""
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


class Progress:
    """tqdm on stderr when enabled (a counter if tqdm is missing)."""

    def __init__(self, total: int, *, enabled: bool, desc: str, unit: str = "run"):
        self._bar = None
        self._n = 0
        self._total = total
        self._enabled = enabled
        self._desc = desc
        self._unit = unit
        if enabled:
            try:
                from tqdm import tqdm

                self._bar = tqdm(total=total, desc=desc, unit=unit, file=sys.stderr)
            except ImportError:
                self._bar = None

    def update(self, n: int = 1) -> None:
        self._n += n
        if self._bar is not None:
            self._bar.update(n)
        elif self._enabled:
            print(f"\r{self._desc}: {self._n}/{self._total} {self._unit}s", end="", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
        elif self._enabled:
            print(file=sys.stderr)


def map_runs(
    fn: Callable,
    tasks: Sequence,
    *,
    processes: int = 1,
    progress: bool = False,
    desc: str = "runs",
    unit: str = "run",
    weight: Callable | None = None,
) -> list:
    """``[fn(task) for task in tasks]``, in worker processes (spawn) when processes > 1.

    The results are in the tasks' order whatever the number of processes. ``weight``
    (task -> number) orders the submissions, heaviest first, so the workers finish together.
    ``fn`` must catch the run errors it wants as data (see :data:`RUN_ERRORS`).
    """
    if isinstance(processes, bool) or not (isinstance(processes, int) and processes >= 1):
        raise ValueError(f"processes must be a positive integer, got {processes!r}")
    order = list(range(len(tasks)))
    if weight is not None:
        order.sort(key=lambda i: -weight(tasks[i]))
    results: dict[int, object] = {}
    bar = Progress(len(tasks), enabled=progress, desc=desc, unit=unit)
    try:
        if processes == 1 or len(tasks) <= 1:
            for i in order:
                results[i] = fn(tasks[i])
                bar.update()
        else:
            # Compile (or load) the kernels here, so the workers load them from numba's
            # cache instead of each compiling them.
            from mami_drake.kernels import warm_up

            warm_up()
            ctx = multiprocessing.get_context("spawn")
            with ProcessPoolExecutor(max_workers=processes, mp_context=ctx) as pool:
                futures = {pool.submit(fn, tasks[i]): i for i in order}
                for fut in as_completed(futures):
                    results[futures[fut]] = fut.result()
                    bar.update()
    finally:
        bar.close()
    return [results[i] for i in range(len(tasks))]
