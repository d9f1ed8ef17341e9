"""The kernels' hand-written small solves (kernels/linalg.py) against numba's ``numpy.linalg``
at the kernels' sizes: is numba's LAPACK binding as fast?

Run by hand (numba's ``numpy.linalg`` needs SciPy, which the project does not depend on)::

    .venv/bin/pip install scipy
    .venv/bin/python benchmarks/bench_linalg.py [--calls 20000]

Reported: for each operation and size (6: the parallel mechanism's I*, G~ is 6 x 6; 13: the
observer's covariance for n = 6), the median over 7 blocks of the time per compiled call [us],
each call made inside one compiled loop (so no Python dispatch is timed), and the largest
difference of the results relative to their size.
"""

from __future__ import annotations

import argparse
import statistics
import time

import numpy as np

from mami_drake.kernels.jit import njit
from mami_drake.kernels.linalg import cholesky, lower_solve_vec, mm, solve_mat, solve_vec


# Each operation once, as a compiled function of (A, B) returning its result; one timing loop
# for all of them (numba compiles it once per operation it is given).
@njit
def _hand_solve_vec(A, b):
    return solve_vec(A, b)[0]


@njit
def _np_solve(A, B):
    return np.linalg.solve(A, B)


@njit
def _hand_solve_mat(A, B):
    return solve_mat(A, B)[0]


@njit
def _hand_chol_solve(A, b):
    return lower_solve_vec(cholesky(A)[0], b)


@njit
def _np_chol_solve(A, b):
    return np.linalg.solve(np.linalg.cholesky(A), b)


@njit
def _hand_mm(A, B):
    return mm(A, B)


@njit
def _np_mm(A, B):
    return A @ B


@njit
def _loop(op, A, B, calls):
    s = 0.0
    for _ in range(calls):
        s += op(A, B).flat[0]
    return s


def _time(op, args, calls) -> float:
    _loop(op, *args, 10)
    out = []
    for _ in range(7):
        t0 = time.perf_counter()
        _loop(op, *args, calls)
        out.append((time.perf_counter() - t0) / calls)
    return 1e6 * statistics.median(out)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--calls", type=int, default=20000)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    print("| operation | n | hand-written [us] | numba numpy.linalg [us] | ratio | max rel. difference |")
    print("| --- | --- | --- | --- | --- | --- |")
    for n in (6, 13):
        A = rng.normal(size=(n, n)) + n * np.eye(n)
        S = A @ A.T
        b = rng.normal(size=n)
        B = rng.normal(size=(n, n))
        rows = [
            ("LU solve, vector", _hand_solve_vec, _np_solve, (A, b)),
            ("LU solve, matrix", _hand_solve_mat, _np_solve, (A, B)),
            ("Cholesky + triangular solve", _hand_chol_solve, _np_chol_solve, (S, b)),
            ("matrix product", _hand_mm, _np_mm, (A, B)),
        ]
        for name, ours, theirs, data in rows:
            x_ours, x_theirs = ours(*data), theirs(*data)
            t_ours = _time(ours, data, args.calls)
            t_theirs = _time(theirs, data, args.calls)
            diff = float(np.max(np.abs(x_ours - x_theirs)) / np.max(np.abs(x_theirs)))
            print(f"| {name} | {n} | {t_ours:.3f} | {t_theirs:.3f} | {t_theirs / t_ours:.2f} | {diff:.1e} |")


if __name__ == "__main__":
    main()
