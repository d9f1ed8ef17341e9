"""The compiled periods' heap allocations per call, counted by numba's runtime (NRT statistics),
over every period of a paper run (what the period's time is measured on, benchmarks/bench_period.py).

Run by hand (not a test; the count is exact, not a timing)::

    .venv/bin/python benchmarks/bench_period_allocations.py [--duration 0.3] [--before PACKAGE]

What is counted: ``NRT_MemInfo_alloc`` calls (each a ``malloc`` and, later, a ``free``, with the
array's reference counts around it) made by one call of the robust law's compiled period and of
the adaptive law's (its estimator and hold compensation, its memory carried period to period),
each called from Python as in bench_period.py, averaged over the run's periods. The counters
are switched on (``NUMBA_NRT_STATS=1``) before numba is imported, which makes every allocation
slower: this script counts, it does not time. ``--before PACKAGE`` counts the same for another
copy of the package (bench_period.py's ``--before``).
"""

from __future__ import annotations

import argparse
import os

os.environ["NUMBA_NRT_STATS"] = "1"  # before numba is imported

import numpy as np  # noqa: E402
from bench_controller import _velocities  # noqa: E402
from bench_period import _controllers, _kernel_case  # noqa: E402
from numba.core.runtime import rtsys  # noqa: E402

from mami_drake.simulation import Scenario, simulate  # noqa: E402


def per_period(controller, states, desired, ahead, times) -> float:
    call = _kernel_case(controller, states, desired, ahead, times)
    call(1)
    before = rtsys.get_allocation_stats().alloc
    for k in range(1, times.size):
        call(k)
    return (rtsys.get_allocation_stats().alloc - before) / (times.size - 1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=0.3)
    ap.add_argument("--before", default=None, help="another copy of the package, by its import name")
    args = ap.parse_args()
    paper = Scenario(motion={"duration": args.duration})
    log = simulate(paper).log
    nominal = paper.models()[0]
    traj = paper.trajectory
    states = np.ascontiguousarray(np.column_stack([log["q"], _velocities(nominal, log)]))
    times = np.asarray(log["t"], dtype=float)
    desired = np.ascontiguousarray([traj.evaluate(t, nominal.home_pose) for t in times])
    hold = paper.control.period
    ahead = np.ascontiguousarray([traj.evaluate(t + 0.5 * hold, nominal.home_pose) for t in times])
    for pkg in ["mami_drake"] + ([args.before] if args.before else []):
        robust, adapt = _controllers(pkg, args.duration)
        print(f"{pkg}: robust period {per_period(robust, states, desired, desired, times):.1f} allocations per "
              f"call, adaptive period (estimator, hold comp.) {per_period(adapt, states, desired, ahead, times):.1f}")


if __name__ == "__main__":
    main()
