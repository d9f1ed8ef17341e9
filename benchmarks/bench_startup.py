"""The compiled kernels' start-up: the first call's compile time, and the cached start-up.

Run by hand::

    .venv/bin/python benchmarks/bench_startup.py

Each measurement is a fresh interpreter running ``mami_drake.warmup.warm_up()`` (every kernel
entry point compiled, or loaded from numba's cache), with ``NUMBA_CACHE_DIR`` pointed at an
empty temporary folder for the first ("cold": compiles and writes the cache) and kept for the
next two ("cached": load). Reported: warm_up's own time and the interpreter's total.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import time

from bench_model_step import machine_info  # benchmarks/ is on sys.path when run as a script

CODE = "from mami_drake.warmup import warm_up; print(warm_up())"


def run(cache: str) -> tuple[float, float]:
    env = dict(os.environ, NUMBA_CACHE_DIR=cache)
    start = time.perf_counter()
    out = subprocess.run([sys.executable, "-c", CODE], env=env, check=True, capture_output=True, text=True)
    return float(out.stdout.strip().splitlines()[-1]), time.perf_counter() - start


def main() -> None:
    print(machine_info())
    print("command: python benchmarks/bench_startup.py")
    with tempfile.TemporaryDirectory() as cache:
        for label in ("cold (compiles)", "cached", "cached"):
            warm, total = run(cache)
            print(f"{label:16s} warm_up {warm:6.2f} s, interpreter total {total:6.2f} s")


if __name__ == "__main__":
    main()
