"""What the macro robot as it is built costs on the exact plant: a run against the idealized one.

Run by hand, in one process (ratios, not absolute times, are what carry across machines)::

    .venv/bin/python benchmarks/bench_actuated_plant.py [--repeats 3] [--duration 2]

For the adaptive law on the parallel mechanism at +20 % payload, the paper's run on the exact
plant with the ideal actuators and with the datasheet actuation
(models/macro_strain_wave_32.actuation.yaml: rotor, three-slope gear, friction, transmission
error, current loop), then with each part alone. Reported per case: the process CPU time of
``simulate`` (the machine is shared: CPU time, not wall time), the integrator's steps, and the
ratio to the ideal run (interleaved, median of the pairwise ratios). The issue's target: <= 3x.
A run that fails (the paper's laws drive a micro joint out of its range with the datasheet
friction, docs/macro_actuation.md) is timed up to its failure; its ratio is per simulated second.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from mami_drake.simulation import Scenario, build_diagram, make_simulator, set_initial_state
from mami_drake.studies.macro import MacroCase, write_actuation
from mami_drake.warmup import warm_up

PARTS = ("motor", "compliance", "friction", "transmission_error", "current_loop")
CASES = (
    MacroCase("ideal", ()),
    MacroCase("datasheet (all parts)", PARTS),
    MacroCase("rotor inertia", ("motor",)),
    MacroCase("+ compliance", ("motor", "compliance")),
    MacroCase("+ friction", ("motor", "compliance", "friction")),
    MacroCase("+ transmission error", ("motor", "compliance", "transmission_error")),
    MacroCase("+ current loop", ("motor", "compliance", "current_loop")),
)


def run(actuation: str, duration: float) -> tuple[float, int, float]:
    """(CPU seconds per simulated second, integrator steps, simulated time reached)."""
    s = Scenario(plant={"kind": "exact", "actuation": actuation}, control={"law": "adaptive"},
                 motion={"duration": duration})
    built = build_diagram(s)
    sim = make_simulator(built, s)
    ctx = sim.get_mutable_context()
    set_initial_state(built, ctx, s)
    sim.Initialize()
    start = time.process_time()
    try:
        sim.AdvanceTo(duration)
    except RuntimeError:  # JointLimitExceeded and the like: timed up to the failure
        pass
    reached = ctx.get_time()
    return (time.process_time() - start) / reached, sim.get_integrator().get_num_steps_taken(), reached


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--duration", type=float, default=2.0)
    args = p.parse_args(argv)
    warm_up()
    folder = Path(tempfile.mkdtemp(prefix="bench_actuated_"))
    files = {c.name: write_actuation(c, folder) for c in CASES}
    run(files[CASES[1].name], 0.01)  # compiles the actuated kernel once
    ratios = {c.name: [] for c in CASES}
    cpu = {c.name: [] for c in CASES}
    steps, reached = {}, {}
    for _ in range(args.repeats):
        ideal, steps["ideal"], reached["ideal"] = run(files["ideal"], args.duration)
        cpu["ideal"].append(ideal)
        for c in CASES[1:]:
            t, steps[c.name], reached[c.name] = run(files[c.name], args.duration)
            cpu[c.name].append(t)
            ratios[c.name].append(t / ideal)
    print(f"python {sys.version.split()[0]}; {args.repeats} repeats of a {args.duration:g} s run")
    print(f"{'case':28s} {'CPU [s] per s':>13s} {'steps':>7s} {'reached [s]':>11s} {'ratio':>6s}")
    for c in CASES:
        r = statistics.median(ratios[c.name]) if ratios[c.name] else 1.0
        print(
            f"{c.name:28s} {statistics.median(cpu[c.name]):13.2f} {steps[c.name]:7d} {reached[c.name]:11.3f} {r:6.2f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
