"""What the velocity and payload observer costs: the compiled control period and a whole run.

Run by hand, in one process (ratios, not absolute times, are what carry across machines)::

    .venv/bin/python benchmarks/bench_observer.py [--repeats 7] [--calls 2000]

Reported, for the adaptive law on the parallel mechanism, per sensor mode (the plant's state,
2^20 encoders with the plant's rates, with the first difference, with the observer):

1. The compiled control period, one call at the states of a logged run (median over the
   states of the per-call time of blocks of ``--calls`` calls, then the median of
   ``--repeats`` such medians), and its ratio to the perfect-sensor period.
2. A 2 s paper run on the exact plant: its wall time and its ratio to the perfect-sensor run
   (interleaved, median of the pairwise ratios).
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from bench_model_step import machine_info  # benchmarks/ is on sys.path when run as a script

from mami_drake.control.laws import Adaptive
from mami_drake.control.sensors import Sensors
from mami_drake.simulation import Scenario, build_diagram, simulate
from mami_drake.warmup import warm_up

MODES = {
    "plant state": Sensors(),
    "encoders, plant rates": Sensors(counts_per_revolution=2**20),
    "encoders, first difference": Sensors(counts_per_revolution=2**20, velocity="difference"),
    "encoders, observer": Sensors(counts_per_revolution=2**20, velocity="observer"),
}


def period_cost(sensors: Sensors, states, desired, calls: int) -> float:
    """Median per-call time [s] of the compiled period at the logged states (memory carried)."""
    from mami_drake.control.period import control_period
    from mami_drake.kernels.jit import OK

    s = Scenario(plant={"kind": "exact"}, control={"law": Adaptive()}, motion={"duration": 0.1}, sensors=sensors)
    controller = build_diagram(s).sampled_controller
    MF, MI, LF, LI = controller.kernel
    memory = np.zeros(controller.memory_size)
    noise = np.zeros(controller._n)
    per_call = []
    for x, d in zip(states, desired, strict=True):
        t0 = time.perf_counter()
        for _ in range(calls):
            status, _, _, new = control_period(controller._control_period_into, MF, MI, LF, LI, 0.0, x, d, d, memory,
                                               noise)
        per_call.append((time.perf_counter() - t0) / calls)
        assert status == OK
        memory = new
    return statistics.median(per_call)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--calls", type=int, default=2000)
    args = ap.parse_args()
    print(machine_info())
    warm_up()
    log = simulate(Scenario(plant={"kind": "exact"}, control={"law": Adaptive()}, motion={"duration": 0.5})).log
    rows = np.arange(100, 500, 40)
    states = [np.concatenate([q, v]) for q, v in zip(log["q"][rows], _velocities(log, rows), strict=True)]
    desired = [np.asarray(d, dtype=float) for d in _desired(log, rows)]
    print("\n1. The compiled control period (adaptive law), median per call")
    base = None
    for name, sensors in MODES.items():
        cost = statistics.median(period_cost(sensors, states, desired, args.calls) for _ in range(args.repeats))
        base = cost if base is None else base
        print(f"   {name:28s} {cost * 1e6:7.2f} us   x{cost / base:.2f}")
    print("\n2. A 2 s paper run on the exact plant, interleaved with the perfect-sensor run")
    for name, sensors in list(MODES.items())[1:]:
        ratios, walls = [], []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            simulate(Scenario(plant={"kind": "exact"}, control={"law": Adaptive()}))
            t1 = time.perf_counter()
            simulate(Scenario(plant={"kind": "exact"}, control={"law": Adaptive()}, sensors=sensors))
            t2 = time.perf_counter()
            ratios.append((t2 - t1) / (t1 - t0))
            walls.append(t2 - t1)
        print(f"   {name:28s} {statistics.median(walls):6.3f} s   x{statistics.median(ratios):.2f}")


def _velocities(log, rows):
    """The plant's generalized velocity at the logged rows (the state's v part)."""
    model = Scenario(plant={"kind": "exact"}).models()[0]
    return [model.reduced_state(log["phi"][k], log["phidot"][k]).v for k in rows]


def _desired(log, rows):
    """(u_d, u_d', u_d'') at the logged rows, from the paper trajectory."""
    s = Scenario(plant={"kind": "exact"})
    origin = s.models()[0].home_pose
    return [s.trajectory.evaluate(float(log["t"][k]), origin) for k in rows]


if __name__ == "__main__":
    main()
