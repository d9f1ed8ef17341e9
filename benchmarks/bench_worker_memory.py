"""Resident memory of the study runner's Dask workers over many runs, with and without recycling.

    .venv/bin/python benchmarks/bench_worker_memory.py [--runs 200] [--limit-mib 700]

drake 1.51.1 never frees a Diagram that holds a Python LeafSystem (~2 MB per diagram built;
drake issues #22515, #23161, #23930). Each task here builds and runs one 0.3 s exact-plant
simulation (``simulate``) on a two-worker embedded cluster (``runner.engine``) and returns its
worker's pid and RSS after the run. First with the recycling limit out of reach, then with
``--limit-mib``: the worker plugin (``studies.workers.RecycleWorker``) restarts a worker past
it, so the RSS stays bounded and new pids appear.
"""

from __future__ import annotations

import argparse
import os


def one_run(i: int) -> tuple[int, int, int]:
    from mami_drake.simulation import Scenario, simulate
    from mami_drake.studies.workers import worker_rss

    simulate(Scenario(plant={"kind": "exact"}, motion={"duration": 0.3}, payload={"error": 0.2 * ((i % 5) - 2) / 2}))
    return i, os.getpid(), worker_rss()


def study(runs: int, limit: int) -> list[tuple[int, int, int]]:
    from mami_drake.studies.runner import engine

    with engine(processes=2, rss_limit=limit) as eng:
        return eng.map(one_run, list(range(runs)))


def report(label: str, rows) -> None:
    mib = 2**20
    pids = list(dict.fromkeys(pid for _, pid, _ in rows))
    print(f"{label}: {len(rows)} runs on {len(pids)} worker processes (2 at a time)")
    for pid in pids:
        rss = [r for _, p, r in rows if p == pid]
        print(f"  pid {pid}: {len(rss)} runs, RSS after its first {rss[0] / mib:.0f} MiB, "
              f"after its last {rss[-1] / mib:.0f} MiB, max {max(rss) / mib:.0f} MiB")
    print(f"  max RSS over all workers: {max(r for *_, r in rows) / mib:.0f} MiB")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=200)
    ap.add_argument("--limit-mib", dest="limit_mib", type=int, default=700)
    args = ap.parse_args()
    print(f"command: python benchmarks/bench_worker_memory.py --runs {args.runs} --limit-mib {args.limit_mib}")
    report("without recycling", study(args.runs, 1 << 50))
    report(f"recycled past {args.limit_mib} MiB", study(args.runs, args.limit_mib * 2**20))


if __name__ == "__main__":
    main()
