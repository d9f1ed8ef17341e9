"""Byte identity of a refactor: run a fixed set of short commands on a source tree, then compare
two such runs array by array and line by line.

    python tools/byte_identity.py run SRC OUT        # SRC: a checkout (e.g. a clone of main)
    python tools/byte_identity.py compare OUT_A OUT_B

``run`` puts SRC first on the path (``PYTHONPATH``), so one environment serves both trees; the
first run of a tree compiles its kernels (numba caches by source path). ``compare`` checks every
array of every ``log.npz`` with ``np.array_equal`` and every text file (metrics, tables, the
command's output) exactly, except the compile and progress lines, which hold wall-clock times.
It exits 1 when anything differs.

The cases: the paper's run (robust law, SAP), the adaptive law on the exact plant, the serial
mechanism, the observer, each task-space law, the Python backend, both macro-micro (b)
scenarios, a seeded Monte Carlo and the fault catalogue.
"""

from __future__ import annotations

import difflib
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

CASES = {
    "sim_robust": ["simulate", "--duration", "0.3"],
    "sim_adaptive_exact": ["simulate", "--controller", "adaptive", "--plant", "exact", "--duration", "0.3"],
    "sim_serial": ["simulate", "--mechanism", "serial", "--duration", "0.3"],
    "sim_observer": ["simulate", "--controller", "adaptive", "--velocity-estimate", "observer", "--encoder-counts",
                     "4096", "--duration", "0.3"],
    **{f"sim_{law}": ["simulate", "--controller", law, "--duration", "0.2"]
       for law in ("minimum_torque", "mami_decomposition", "stabilizing", "resolved_acceleration")},
    "sim_python": ["simulate", "--controller-backend", "python", "--duration", "0.1"],
    "sim_parallel_b": ["simulate", "--scenario", "models/scenarios/parallel_macro_micro.yaml", "--duration", "0.3"],
    "sim_industrial_b": ["simulate", "--scenario", "models/scenarios/industrial_macro_micro.yaml", "--duration",
                         "0.3"],
    "montecarlo": ["montecarlo", "--runs", "4", "--seed", "3", "--duration", "0.3", "--processes", "1"],
    "faults": ["faults", "--duration", "1.1", "--processes", "1"],
}
"""name -> the ``mami-drake`` arguments (``--out`` is added)."""

VOLATILE = ("compil", "monte carlo:", "faults:")
"""Output lines that hold wall-clock times (compile and progress lines), left out of the text check."""
SOURCE = "source_tree.txt"
"""The file of OUT naming the tree that ran (its paths appear in the metrics; compare ignores them)."""
WALL_CLOCK_KEYS = ("wall_time_s",)
"""Keys of the JSON files that hold wall-clock times, left out of their check."""


def run(src: Path, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / SOURCE).write_text(str(src))
    env = dict(os.environ, PYTHONPATH=str(src))
    for name, args in CASES.items():
        start = time.perf_counter()
        with open(out / f"{name}.txt", "w") as log:
            rc = subprocess.run([sys.executable, "-m", "mami_drake.cli", *args, "--out", str(out / name)], cwd=src,
                                env=env, stdout=log, stderr=subprocess.STDOUT).returncode
            log.write(f"exit {rc}\n")
        print(f"{name}: exit {rc}, {time.perf_counter() - start:.1f} s", flush=True)


def _without_wall_clock(value):
    if isinstance(value, dict):
        return {k: _without_wall_clock(v) for k, v in value.items() if k not in WALL_CLOCK_KEYS}
    if isinstance(value, list):
        return [_without_wall_clock(v) for v in value]
    return value


def _text(path: Path, root: Path) -> list[str]:
    text = path.read_text(errors="replace").replace(str(root), "OUT")
    source = root / SOURCE
    if source.exists():
        text = text.replace(source.read_text(), "SRC")
    if path.suffix == ".json":
        text = json.dumps(_without_wall_clock(json.loads(text)), indent=1, sort_keys=True)
    return [line for line in text.splitlines() if not line.startswith(VOLATILE)]


def compare(a: Path, b: Path) -> int:
    differences = 0
    for f in sorted(p for p in a.rglob("*") if p.is_file() and p.suffix not in (".png", ".html", ".svg")
                    and p.name != SOURCE):
        rel = f.relative_to(a)
        g = b / rel
        if not g.exists():
            print(f"missing in {b}: {rel}")
            differences += 1
        elif f.suffix == ".npz":
            A, B = np.load(f, allow_pickle=True), np.load(g, allow_pickle=True)
            bad = sorted(set(A.files) ^ set(B.files))
            bad += [k for k in A.files if k in B.files and not (
                A[k].shape == B[k].shape and np.array_equal(A[k], B[k], equal_nan=A[k].dtype.kind == "f"))]
            if bad:
                print(f"arrays differ in {rel}: {', '.join(bad[:8])}")
                differences += 1
        else:
            ta, tb = _text(f, a), _text(g, b)
            if ta != tb:
                print(f"text differs in {rel}:")
                print("\n".join(list(difflib.unified_diff(ta, tb, lineterm="", n=0))[2:14]))
                differences += 1
    print("identical" if not differences else f"{differences} files differ")
    return 1 if differences else 0


def main(argv: list[str]) -> int:
    if len(argv) != 3 or argv[0] not in ("run", "compare"):
        print("usage: byte_identity.py run SRC OUT | compare OUT_A OUT_B", file=sys.stderr)
        return 2
    if argv[0] == "run":
        run(Path(argv[1]).resolve(), Path(argv[2]).resolve())
        return 0
    return compare(Path(argv[1]), Path(argv[2]))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
