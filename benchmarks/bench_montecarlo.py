"""Monte Carlo throughput: paper runs per minute on this machine, for three plants.

Run by hand::

    .venv/bin/python benchmarks/bench_montecarlo.py [--processes 2] [--runs-sap 300]
        [--runs-exact 120] [--runs-fine 60]

Each study is ``run_montecarlo`` (the weighted robust controller, oracle bounds, +-20 %
payload and initial offsets drawn per run, every run checked against Theorem 1's bound and
Corollary 1's envelope) timed end to end from the call (worker start-up included), on:

- SAP at 1 ms (the paper run's plant; the controller samples every plant step);
- the exact plant (reduced dynamics, RK3 with error control at 1e-8), 1 kHz controller;
- SAP at 1e-4 s under a 1 kHz controller.

Targets (issue "A controller fast enough for a real 1 kHz loop"): >= 300 runs/min on SAP
1 ms, >= 60 runs/min on each precision plant.
"""

from __future__ import annotations

import argparse
import statistics
import time

from bench_controller import replay_time
from bench_model_step import machine_info  # benchmarks/ is on sys.path when run as a script

from mami_drake.simulation import Scenario, simulate
from mami_drake.studies.montecarlo import run_montecarlo

STUDIES = {
    "SAP 1 ms": dict(),
    "exact plant, 1 kHz": dict(plant={"kind": "exact"}),
    "SAP 0.1 ms, 1 kHz": dict(plant={"time_step": 1e-4}),
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--processes", type=int, default=2)
    ap.add_argument("--runs-sap", type=int, default=300)
    ap.add_argument("--runs-exact", type=int, default=120)
    ap.add_argument("--runs-fine", type=int, default=60)
    ap.add_argument("--backend", default="compiled", choices=("compiled", "python", "reference"))
    args = ap.parse_args()
    runs = dict(zip(STUDIES, (args.runs_sap, args.runs_exact, args.runs_fine), strict=True))
    print(machine_info())
    print(f"command: python benchmarks/bench_montecarlo.py --processes {args.processes} --runs-sap "
          f"{args.runs_sap} --runs-exact {args.runs_exact} --runs-fine {args.runs_fine} --backend {args.backend}")
    for label, changes in STUDIES.items():
        base = Scenario(control={"backend": args.backend}).replace(**changes)
        start = time.perf_counter()
        result = run_montecarlo(base, runs=runs[label], processes=args.processes, progress=False)
        wall = time.perf_counter() - start
        failed = sum(1 for r in result.runs if r.get("failed"))
        print(f"{label:20s} {runs[label]:4d} runs in {wall:6.1f} s: {60 * runs[label] / wall:6.0f} runs/min "
              f"(inside the envelope: {result.fraction_inside:.3f}, failed: {failed})")
        if base.plant.kind == "sap":
            # The plant alone bounds the rate: one run's SAP plant driven by its own torques.
            log = simulate(base).log
            replay = statistics.median(replay_time(base, log) for _ in range(3))
            print(f"{'':20s} the SAP plant alone, replaying a run: {replay:.2f} s, so at most "
                  f"{args.processes * 60 / replay:.0f} runs/min on {args.processes} processes")


if __name__ == "__main__":
    main()
