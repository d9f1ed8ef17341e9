"""Timing of ``MamiModel.step``, the per-control-step model work.

Run by hand (not part of the test suite)::

    .venv/bin/python benchmarks/bench_model_step.py [--steps N] [--repeats R] [--seed S]

The states follow a smooth random trajectory sampled at the control rate (1 kHz): each
actuated joint is a sum of two sines (large joints within about +-0.25 rad, small
joints within about +-0.4 rad of nominal, speeds up to about 1-3 rad/s). Each call is
warm-started from the previous step's plant configuration q, as a controller whose guess
is the plant's measured q would be. The trajectory is computed once; each repeat walks it
again from the start (the first step of each walk starts from the home pose).

Reported: median and p90 of the wall time per call [us], and a breakdown of the same
work into its stages (closure solve, virtual closure, Jacobians/bias terms, Drake
dynamics), each stage timed on its own over the same states. The stages are timed with
the implementation's internal helpers, so their sum is close to, not exactly, the total.
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np

from mami_drake import MamiModel

CONTROL_DT = 1e-3
"""Sampling period of the trajectory [s] (a 1 kHz controller)."""


def make_trajectory(num_steps: int, seed: int = 0, dt: float = CONTROL_DT) -> tuple[np.ndarray, np.ndarray]:
    """phi(t_i), phidot(t_i) (num_steps x 6) along a smooth random reachable trajectory.

    phi_j(t) = sum_m A_jm sin(2 pi f_jm t + p_jm), two terms per joint, amplitudes such
    that |phi_l| <= 0.25 rad and |phi_s| <= 0.4 rad (inside the 0.5 rad micro range).
    """
    rng = np.random.default_rng(seed)
    t = np.arange(num_steps) * dt
    amp_max = np.array([0.25] * 3 + [0.4] * 3)
    A = rng.uniform(0.2, 0.5, size=(6, 2)) * amp_max[:, None]
    f = rng.uniform(0.2, 1.0, size=(6, 2))  # [Hz]
    p = rng.uniform(0.0, 2 * np.pi, size=(6, 2))
    arg = 2 * np.pi * f[None] * t[:, None, None] + p[None]
    phi = (A[None] * np.sin(arg)).sum(axis=2)
    phidot = (A[None] * 2 * np.pi * f[None] * np.cos(arg)).sum(axis=2)
    return phi, phidot


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> str:
    return (
        f"platform: {platform.platform()}\n"
        f"python:   {sys.version.split()[0]} ({sys.executable})\n"
        f"cpu:      {_cpu_model()}\n"
        f"nproc:    {os.cpu_count()}"
    )


def _stats(samples_ns: list[int]) -> tuple[float, float]:
    a = np.asarray(samples_ns, dtype=float) * 1e-3
    return float(np.median(a)), float(np.percentile(a, 90))


def time_step(model: MamiModel, phi: np.ndarray, phidot: np.ndarray, repeats: int) -> list[int]:
    """Wall time [ns] of each ``model.step`` call, warm-started from the previous q."""
    samples = []
    clock = time.perf_counter_ns
    for _ in range(repeats):
        guess = None
        for i in range(len(phi)):
            p, pd = phi[i], phidot[i]
            t0 = clock()
            out = model.step(p, pd, guess)
            t1 = clock()
            samples.append(t1 - t0)
            guess = out.actual.solution.q
    return samples


def time_breakdown(
    model: MamiModel, phi: np.ndarray, phidot: np.ndarray, repeats: int
) -> dict[str, list[int]]:
    """Wall time [ns] of each stage of ``step``, each timed on its own at the same states.

    Uses the internal helpers of :class:`MamiKinematics` and :class:`ReducedDynamics`
    (``_solve``, ``_task_from_solution``) and ``ReducedDynamics.evaluate``, with the same warm starts as
    :func:`time_step`.
    """
    kin, dyn = model.kinematics, model.dynamics
    clock = time.perf_counter_ns
    # One pass with step() fixes the warm starts and the inputs of each stage.
    guesses, actuals, virtuals = [], [], []
    guess = None
    for i in range(len(phi)):
        out = model.step(phi[i], phidot[i], guess)
        guesses.append(kin._guess(guess))
        actuals.append(out.actual)
        virtuals.append(out.virtual)
        guess = out.actual.solution.q
    phi_v = [kin.virtual_phi(p) for p in phi]
    phidot_v = phidot.copy()
    phidot_v[:, 3:] = 0.0
    stages = {k: [] for k in ("closure solve", "virtual closure", "Jacobians/bias", "Drake dynamics")}
    for _ in range(repeats):
        for i in range(len(phi)):
            p, pd, y0 = phi[i], phidot[i], guesses[i]
            t0 = clock()
            kin._solve(p, y0)
            t1 = clock()
            kin._solve(phi_v[i], actuals[i].solution.y)
            t2 = clock()
            stages["closure solve"].append(t1 - t0)
            stages["virtual closure"].append(t2 - t1)
            ya = kin._solve(p, y0)
            yv = kin._solve(phi_v[i], actuals[i].solution.y)
            t0 = clock()
            kin._task_from_solution(p, pd, ya)
            kin._task_from_solution(phi_v[i], phidot_v[i], yv)
            t1 = clock()
            dyn.evaluate(actuals[i], pd)
            t2 = clock()
            stages["Jacobians/bias"].append(t1 - t0)
            stages["Drake dynamics"].append(t2 - t1)
    return stages


def main(argv: list[str] | None = None) -> dict[str, float]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=2000, help="trajectory length (1 ms apart)")
    parser.add_argument("--repeats", type=int, default=3, help="walks over the trajectory")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-breakdown", action="store_true")
    args = parser.parse_args(argv)

    print("command: " + " ".join([os.path.relpath(sys.executable)] + sys.argv))
    print(machine_info())
    model = MamiModel()
    phi, phidot = make_trajectory(args.steps, args.seed)
    time_step(model, phi[:200], phidot[:200], 1)  # warm-up
    samples = time_step(model, phi, phidot, args.repeats)
    med, p90 = _stats(samples)
    n = len(samples)
    print(f"\nMamiModel.step, {n} calls ({args.steps} states x {args.repeats} walks, warm-started):")
    print(f"  median {med:8.1f} us    p90 {p90:8.1f} us    min {min(samples) * 1e-3:8.1f} us")
    result = {"median_us": med, "p90_us": p90}
    if not args.no_breakdown:
        stages = time_breakdown(model, phi, phidot, args.repeats)
        print("\nbreakdown (each stage timed on its own; median / p90 per call, us):")
        total = 0.0
        for name, s in stages.items():
            m, p = _stats(s)
            total += m
            result[f"{name} median_us"] = m
            print(f"  {name:18s} {m:8.1f} {p:8.1f}")
        print(f"  {'sum of medians':18s} {total:8.1f}")
    return result


if __name__ == "__main__":
    main()
