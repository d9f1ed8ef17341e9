"""Wall time of the paper run against the SDF plant alone, measured in one process.

Run by hand: ``.venv/bin/python benchmarks/bench_paper_run.py [--repeats N]``.

The paper run: 2 s, SAP at 1e-3, the weighted robust controller (oracle bounds,
s = 2e4), +20 % payload, with every logger of ``mami_drake.simulation``. The reference:
the same SDF plant (SAP, 1e-3, +20 % payload) driven by constant torques for 2 s, no
controller, no loggers. Each is timed ``--repeats`` times (``Simulator.AdvanceTo`` only,
diagram construction excluded) and the medians are compared. Target: ratio <= 3.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np
from bench_model_step import machine_info  # benchmarks/ is on sys.path when run as a script
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from mami_drake.mechanisms.parallel.geometry import ModelParameters
from mami_drake.mechanisms.parallel.sdf import AddMamiPlant
from mami_drake.simulation import Scenario, simulate


def plant_alone(duration: float) -> float:
    builder = DiagramBuilder()
    mami = AddMamiPlant(builder, ModelParameters(time_step=1e-3, payload_error=0.2))
    # Paper-scale torques (~100 N m large, ~1 N m small), constant.
    src = builder.AddSystem(ConstantVectorSource(np.array([60.0, 0.5, -40.0, -0.5, 30.0, 0.3])))
    builder.Connect(src.get_output_port(), mami.plant.get_actuation_input_port())
    sim = Simulator(builder.Build())
    sim.Initialize()
    start = time.perf_counter()
    sim.AdvanceTo(duration)
    return time.perf_counter() - start


def paper_run(duration: float, **changes) -> float:
    return simulate(Scenario(controller="robust", duration=duration).replace(**changes)).wall_time


NEW_PARTS = {
    # The same run with each new part switched on, one at a time (SAP at 1e-3, 1 kHz).
    "robust + hold compensation": dict(time_step=5e-4, control_period=1e-3, hold_compensation=True),
    "robust, hold, no compensation": dict(time_step=5e-4, control_period=1e-3, hold_compensation=False),
    "adaptive (estimator + law, compensated)": dict(controller="adaptive", time_step=5e-4, control_period=1e-3),
}
"""The new parts need a hold, so these run SAP at 0.5 ms under a 1 kHz controller: compare
them with each other (the plant's cost is the same in all three), not with the paper run."""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--duration", type=float, default=2.0)
    args = ap.parse_args()
    paper_run(0.05)  # warm up imports and caches
    plant_alone(0.05)
    alone = [plant_alone(args.duration) for _ in range(args.repeats)]
    run = [paper_run(args.duration) for _ in range(args.repeats)]
    a, r = statistics.median(alone), statistics.median(run)
    steps = args.duration / 1e-3
    print(machine_info())
    print(f"command: python benchmarks/bench_paper_run.py --repeats {args.repeats} "
          f"--duration {args.duration}")
    print(f"SDF plant alone, constant torques: median {a:.3f} s ({1e6 * a / steps:.0f} us/step)")
    print(f"paper run, weighted robust:        median {r:.3f} s ({1e6 * r / steps:.0f} us/step)")
    print(f"ratio (paper run / plant alone): {r / a:.2f}  (target <= 3)")
    print("new parts (SAP 0.5 ms, 1 kHz controller; per control period):")
    base = None
    for label, changes in NEW_PARTS.items():
        w = statistics.median(paper_run(args.duration, **changes) for _ in range(args.repeats))
        base = base if base is not None else w
        print(f"  {label:42s} median {w:.3f} s ({1e6 * w / steps:.0f} us/period)")


if __name__ == "__main__":
    main()
