"""What the macro robot as it is built costs on the exact plant: a run against the idealized one.

Run by hand, in one process (ratios, not absolute times, are what carry across machines)::

    .venv/bin/python benchmarks/bench_actuated_plant.py [--repeats 3] [--duration 2] [--accuracy]

For the adaptive law on the parallel mechanism at +20 % payload, the paper's run on the exact
plant with the ideal actuators and with the datasheet actuation
(models/macro_strain_wave_32.actuation.yaml: rotor, three-slope gear, friction, transmission
error, current loop), then with each part alone; and, as a second table, the micro-stage study's
(b) case (macro-micro, +20 %: studies/microstage.py) against its idealized twin
(``study_cases(rigid=True)``: the same controller and loops on ideal actuators). Reported per
case: the process CPU time per simulated second (the machine is shared: CPU time, not wall
time), the integrator's steps, and the ratio to the idealized run (interleaved, median of the
pairwise ratios). The issue's target: <= 3x. A run that fails (the paper's laws drive a micro
joint out of its range with the datasheet friction, docs/macro_actuation.md) is timed up to its
failure; its ratio is per simulated second.

``--accuracy``: each realistic case is also run on the reference formulation (the drives'
transient integrated, every state unweighted, RK3: ``drive_transient="integrated"``,
``error_weights=None``, no scheme promotion) at accuracy 1e-11, and the default run's plate
error u(phi) - u_d is compared with it (max |d e_xy| over the run [nm]), beside the previous
release's default (the reference formulation at the scenario's RK3 1e-8).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import statistics
import sys
import tempfile
import time
from pathlib import Path
from unittest import mock

import numpy as np

from mami_drake.simulation import Scenario, build_diagram, collect_log, make_simulator, set_initial_state
from mami_drake.studies.macro import MacroCase, true_task_error, write_actuation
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
    MacroCase("+ transmission error + current loop", ("motor", "compliance", "transmission_error", "current_loop")),
)


@contextlib.contextmanager
def reference_formulation():
    """Runs built inside use the actuated plant's reference formulation: the drives' transient
    integrated, every state unweighted, the scenario's integrator as it is (the previous
    release's plant and integrator)."""
    import mami_drake.plants.actuated as actuated
    import mami_drake.run as run_module

    defaults = actuated.ActuatedPlant.__init__.__kwdefaults__
    with (
        mock.patch.dict(defaults, {"drive_transient": "integrated"}),
        mock.patch.object(actuated, "error_weights_for", lambda *args, **kwargs: None),
        mock.patch.object(run_module, "REALISTIC_SCHEME", None),
    ):
        yield


def _timed(built, scenario, duration):
    sim = make_simulator(built, scenario)
    ctx = sim.get_mutable_context()
    if scenario.sensors.noise > 0:  # as simulate() does
        from pydrake.common import RandomGenerator

        built.diagram.SetRandomContext(ctx, RandomGenerator(scenario.seed))
    set_initial_state(built, ctx, scenario)
    sim.Initialize()
    start = time.process_time()
    try:
        sim.AdvanceTo(duration)
    except RuntimeError:  # JointLimitExceeded and the like: timed up to the failure
        pass
    cpu = time.process_time() - start
    return cpu, sim.get_integrator().get_num_steps_taken(), ctx.get_time(), ctx


def run(actuation: str, duration: float, accuracy: float | None = None):
    """(CPU seconds per simulated second, integrator steps, simulated time reached, plate error
    e_xy per sample [m]) of the paper's adaptive run on the exact plant."""
    s = Scenario(plant={"kind": "exact", "actuation": actuation}, control={"law": "adaptive"},
                 motion={"duration": duration})
    if accuracy is not None:
        config = copy.deepcopy(s.simulator)
        config.accuracy = accuracy
        s = Scenario(plant={"kind": "exact", "actuation": actuation}, control={"law": "adaptive"},
                     motion={"duration": duration}, simulator=config)
    built = build_diagram(s)
    cpu, steps, reached, ctx = _timed(built, s, duration)
    log = collect_log(built, ctx)
    return cpu / reached, steps, reached, true_task_error(log, s.models()[0])[:, :2]


def run_microstage(rigid: bool, duration: float):
    """(CPU seconds per simulated second, steps, reached) of the micro-stage study's (b) case at
    +20 % (its idealized twin: ``rigid``), as the study's pipeline builds it."""
    from mami_drake.studies.microstage import case_stage, study_cases

    case = next(c for c in study_cases(duration=duration, payload_errors=(0.2,), rigid=rigid, paper_laws=False)
                if c.name.startswith("macro_micro"))
    s, stage = case_stage(case)
    cpu, steps, reached, _ = _timed(build_diagram(s, endpoint=stage), s, duration)
    return cpu / reached, steps, reached


def microstage_error(duration: float, accuracy: float | None = None) -> np.ndarray:
    """The micro-stage study's (b) case at +20 %: its true plate error e_xy per sensor sample [m]."""
    import dataclasses

    from mami_drake.studies.microstage import run_case, study_cases

    case = next(c for c in study_cases(duration=duration, payload_errors=(0.2,), paper_laws=False)
                if c.name.startswith("macro_micro"))
    if accuracy is not None:
        config = copy.deepcopy(case.scenario.simulator)
        config.accuracy = accuracy
        case = dataclasses.replace(case, scenario=case.scenario.replace(simulator=config))
    return run_case(case).log["e_true"][:, :2]


def _accuracy_row(name: str, new, old, ref, ref_steps) -> None:
    k = min(len(new), len(old), len(ref))
    d_new = np.abs(new[:k] - ref[:k]).max() * 1e9
    d_old = np.abs(old[:k] - ref[:k]).max() * 1e9
    peak = np.linalg.norm(ref[:k], axis=1).max() * 1e6
    print(f"{name:36s} {d_new:12.3f} {d_old:10.3f} {ref_steps:>9} {peak:12.4f}")


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--microstage-duration", type=float, default=0.5)
    p.add_argument("--accuracy", action="store_true", help="also compare each case's plate error with a reference")
    p.add_argument("--accuracy-duration", type=float, default=0.5)
    p.add_argument("--no-microstage", action="store_true")
    args = p.parse_args(argv)
    warm_up()
    folder = Path(tempfile.mkdtemp(prefix="bench_actuated_"))
    files = {c.name: write_actuation(c, folder) for c in CASES}
    run(files[CASES[1].name], 0.01)  # compiles the actuated kernel once
    ratios = {c.name: [] for c in CASES}
    cpu = {c.name: [] for c in CASES}
    steps, reached = {}, {}
    micro = {"rigid": [], "realistic": [], "ratio": []}
    micro_steps = {}
    for _ in range(args.repeats):
        ideal, steps["ideal"], reached["ideal"], _ = run(files["ideal"], args.duration)
        cpu["ideal"].append(ideal)
        for c in CASES[1:]:
            t, steps[c.name], reached[c.name], _ = run(files[c.name], args.duration)
            cpu[c.name].append(t)
            ratios[c.name].append(t / ideal)
        if not args.no_microstage:
            rigid, micro_steps["rigid"], _ = run_microstage(True, args.microstage_duration)
            real, micro_steps["realistic"], micro_steps["reached"] = run_microstage(False, args.microstage_duration)
            micro["rigid"].append(rigid)
            micro["realistic"].append(real)
            micro["ratio"].append(real / rigid)
    print(f"python {sys.version.split()[0]}; {args.repeats} repeats of a {args.duration:g} s run")
    print(f"{'case':36s} {'CPU [s] per s':>13s} {'steps':>7s} {'reached [s]':>11s} {'ratio':>6s}")
    for c in CASES:
        r = statistics.median(ratios[c.name]) if ratios[c.name] else 1.0
        print(
            f"{c.name:36s} {statistics.median(cpu[c.name]):13.2f} {steps[c.name]:7d} {reached[c.name]:11.3f} {r:6.2f}"
        )
    if not args.no_microstage:
        print(f"\nmicro-stage study, (b) macro-micro at +20 %, {args.microstage_duration:g} s:")
        print(f"  idealized twin (rigid=True) {statistics.median(micro['rigid']):.2f} s CPU per s, "
              f"{micro_steps['rigid']} steps; realistic {statistics.median(micro['realistic']):.2f}, "
              f"{micro_steps['realistic']} steps (reached {micro_steps['reached']:.3f} s); "
              f"ratio {statistics.median(micro['ratio']):.2f}")
    if args.accuracy:
        print(f"\naccuracy, {args.accuracy_duration:g} s: max |d e_xy| [nm] against the reference formulation at 1e-11")
        print(f"{'case':36s} {'this release':>12s} {'previous':>10s} {'ref steps':>9s} {'peak [um]':>12s}")
        for c in CASES[1:]:
            _, _, _, e_new = run(files[c.name], args.accuracy_duration)
            with reference_formulation():
                _, _, _, e_old = run(files[c.name], args.accuracy_duration)
                _, n_ref, _, e_ref = run(files[c.name], args.accuracy_duration, accuracy=1e-11)
            _accuracy_row(c.name, e_new, e_old, e_ref, n_ref)
        if not args.no_microstage:
            d = max(args.accuracy_duration, 0.25)
            e_new = microstage_error(d)
            with reference_formulation():
                e_old = microstage_error(d)
                e_ref = microstage_error(d, accuracy=1e-11)
            _accuracy_row("micro-stage (b) +20 %", e_new, e_old, e_ref, "")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
