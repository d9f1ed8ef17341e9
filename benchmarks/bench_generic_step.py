"""Timing of ``DrakeMechanism.step`` (Drake's own kinematics) beside the closed-form one.

Run by hand (not part of the test suite)::

    .venv/bin/python benchmarks/bench_generic_step.py [--steps N] [--repeats R] [--seed S]

The states are those of ``bench_model_step.py``: a smooth random trajectory sampled at the
control rate (1 kHz), each actuated joint a sum of two sines about phi0 (large joints
within about +-0.25 rad, small joints within about +-0.4 rad, speeds up to about 1-3
rad/s). Each call is warm-started from the previous step's plant configuration q, as a
controller whose hint is the plant's measured q would be. The trajectory is computed once;
each repeat walks it again from the start (the first step of each walk starts from home).

Reported, per call: median, p90 and min wall time [us] of

- the closed-form parallel implementation (``MamiModel.step``);
- ``DrakeMechanism.step`` on the same SDF (``models/mami_parallel.mechanism.yaml``), and
  its ``payload_sensitivity`` (one more Drake evaluation, in the unit-payload context);
- ``DrakeMechanism.step`` on the serial model (``models/serial/mechanism.yaml``), when
  that description exists (a tree: no closure to solve).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from bench_model_step import (  # benchmarks/ is on sys.path
    CONTROL_DT,
    _stats,
    machine_info,
    make_trajectory,
    time_step,
)

from mami_drake import MamiModel
from mami_drake.mechanisms.generic import DrakeMechanism

MODELS = Path(__file__).resolve().parents[1] / "models"
PARALLEL_YAML = MODELS / "mami_parallel.mechanism.yaml"
SERIAL_YAML = MODELS / "serial" / "mechanism.yaml"


def time_sensitivity(mech: DrakeMechanism, phi: np.ndarray, phidot: np.ndarray, repeats: int) -> list[int]:
    """Wall time [ns] of ``payload_sensitivity`` at each step of the trajectory."""
    steps = []
    hint = None
    for i in range(len(phi)):
        out = mech.step(phi[i], phidot[i], hint)
        steps.append(out)
        hint = out.actual.solution.q
    samples = []
    clock = time.perf_counter_ns
    for _ in range(repeats):
        for out in steps:
            t0 = clock()
            mech.payload_sensitivity(out)
            samples.append(clock() - t0)
    return samples


def _report(label: str, samples: list[int]) -> tuple[float, float]:
    med, p90 = _stats(samples)
    print(f"  {label:44s} median {med:8.1f} us   p90 {p90:8.1f} us   min {min(samples) * 1e-3:8.1f} us")
    return med, p90


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="trajectory length (1 ms apart)")
    parser.add_argument("--repeats", type=int, default=3, help="walks over the trajectory")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)

    print("command: " + " ".join([os.path.relpath(sys.executable)] + sys.argv))
    print(machine_info())
    phi, phidot = make_trajectory(args.steps, args.seed, CONTROL_DT)
    n = args.steps * args.repeats
    print(f"\nper call, {n} calls ({args.steps} states x {args.repeats} walks, warm-started):")
    result: dict[str, float] = {}

    closed = MamiModel()
    generic = DrakeMechanism.from_yaml(PARALLEL_YAML)
    for label, model in (
        ("parallel, closed form (MamiModel.step)", closed),
        ("parallel, DrakeMechanism.step", generic),
    ):
        time_step(model, phi[:200], phidot[:200], 1)  # warm-up
        med, p90 = _report(label, time_step(model, phi, phidot, args.repeats))
        result[f"{label} median_us"], result[f"{label} p90_us"] = med, p90
    label = "parallel, DrakeMechanism.payload_sensitivity"
    med, p90 = _report(label, time_sensitivity(generic, phi, phidot, args.repeats))
    result[f"{label} median_us"], result[f"{label} p90_us"] = med, p90
    ratio = (
        result["parallel, DrakeMechanism.step median_us"]
        / result["parallel, closed form (MamiModel.step) median_us"]
    )
    print(f"  generic / closed form (medians): {ratio:.2f}")

    if SERIAL_YAML.is_file():
        serial = DrakeMechanism.from_yaml(SERIAL_YAML)
        phi_s = phi + serial.phi0  # the same excursions about the serial model's phi0
        time_step(serial, phi_s[:200], phidot[:200], 1)
        label = f"serial ({SERIAL_YAML.relative_to(MODELS.parent)}), DrakeMechanism.step"
        med, p90 = _report(label, time_step(serial, phi_s, phidot, args.repeats))
        result["serial median_us"], result["serial p90_us"] = med, p90
    else:
        print(f"  (no {SERIAL_YAML}: serial model not timed)")
    return result


if __name__ == "__main__":
    main()
