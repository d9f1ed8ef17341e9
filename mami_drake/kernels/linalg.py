"""Small dense linear algebra for the compiled kernels (numba ``njit``), callable from Python too.

Hand-written for the sizes here (6 x 6 to 13 x 13): LU with partial pivoting, Cholesky,
triangular solves, a Jacobi eigenvalue, the checked solve of
:func:`mami_drake.control.common.solve_checked` (Hadamard's ratio against
:data:`SINGULARITY_RATIO`). benchmarks/bench_linalg.py measures them against numba's
``numpy.linalg`` (LAPACK through SciPy) at these sizes.
"""

from __future__ import annotations

import math

import numpy as np

from mami_drake.kernels.jit import njit

__all__ = [
    "SINGULARITY_RATIO", "all_finite", "cholesky", "dot", "gerschgorin_lower", "lower_solve_mat", "lower_solve_vec",
    "lu_det", "lu_factor", "lu_solve_mat", "lu_solve_vec", "mm", "mv", "norm2", "solve_checked_mat",
    "solve_checked_vec", "solve_mat", "solve_vec", "sym_max_eigenvalue", "upper_solve_mat",
    "upper_solve_vec",
]

SINGULARITY_RATIO = 1e-12  # = mami_drake.control.common.SINGULARITY_RATIO (tested)



@njit(cache=True, inline="always")
def mm(A, B):
    """A B (no BLAS: numba's matmul needs SciPy, and at these sizes loops are as fast)."""
    n, k = A.shape
    m = B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for p in range(k):
            a = A[i, p]
            if a == 0.0:
                # An exact zero adds +-0 to each sum, which leaves it as it is (a sum that
                # starts at +0 is never -0): skipped, with the same result for finite B.
                continue
            for j in range(m):
                C[i, j] += a * B[p, j]
    return C


@njit(cache=True, inline="always")
def mv(A, x):
    n, k = A.shape
    y = np.zeros(n)
    for i in range(n):
        s = 0.0
        for p in range(k):
            a = A[i, p]
            if a != 0.0:  # an exact zero term leaves the sum as it is (see mm)
                s += a * x[p]
        y[i] = s
    return y


@njit(cache=True, inline="always")
def dot(x, y):
    s = 0.0
    for i in range(x.size):
        s += x[i] * y[i]
    return s


@njit(cache=True, inline="always")
def lu_factor(A):
    """LU with partial pivoting of a copy of A: (LU, perm, ok)."""
    n = A.shape[0]
    LU = A.copy()
    perm = np.arange(n)
    ok = True
    for k in range(n):
        p = k
        best = abs(LU[k, k])
        for i in range(k + 1, n):
            a = abs(LU[i, k])
            if a > best:
                best = a
                p = i
        if best == 0.0 or best != best:
            ok = False
            continue
        if p != k:
            for j in range(n):
                tmp = LU[k, j]
                LU[k, j] = LU[p, j]
                LU[p, j] = tmp
            tmp2 = perm[k]
            perm[k] = perm[p]
            perm[p] = tmp2
        piv = LU[k, k]
        for i in range(k + 1, n):
            f = LU[i, k] / piv
            LU[i, k] = f
            if f != 0.0:
                for j in range(k + 1, n):
                    LU[i, j] -= f * LU[k, j]
    return LU, perm, ok


@njit(cache=True, inline="always")
def lu_solve_vec(LU, perm, b):
    n = LU.shape[0]
    x = np.empty(n)
    for i in range(n):
        x[i] = b[perm[i]]
    for i in range(n):
        s = x[i]
        for j in range(i):
            s -= LU[i, j] * x[j]
        x[i] = s
    for i in range(n - 1, -1, -1):
        s = x[i]
        for j in range(i + 1, n):
            s -= LU[i, j] * x[j]
        x[i] = s / LU[i, i]
    return x


@njit(cache=True, inline="always")
def lu_solve_mat(LU, perm, B):
    n, m = B.shape
    X = np.empty((n, m))
    for c in range(m):
        for i in range(n):
            X[i, c] = B[perm[i], c]
        for i in range(n):
            s = X[i, c]
            for j in range(i):
                s -= LU[i, j] * X[j, c]
            X[i, c] = s
        for i in range(n - 1, -1, -1):
            s = X[i, c]
            for j in range(i + 1, n):
                s -= LU[i, j] * X[j, c]
            X[i, c] = s / LU[i, i]
    return X


@njit(cache=True, inline="always")
def lu_det(LU, perm):
    n = LU.shape[0]
    d = 1.0
    for i in range(n):
        d *= LU[i, i]
    # sign of the permutation
    seen = np.zeros(n, dtype=np.bool_)
    sign = 1.0
    for i in range(n):
        if not seen[i]:
            j = i
            length = 0
            while not seen[j]:
                seen[j] = True
                j = perm[j]
                length += 1
            if length % 2 == 0:
                sign = -sign
    return sign * d


@njit(cache=True, inline="always")
def solve_vec(A, b):
    """(x, ok): A^-1 b by LU with partial pivoting."""
    LU, perm, ok = lu_factor(A)
    if not ok:
        return np.zeros(A.shape[0]), False
    return lu_solve_vec(LU, perm, b), True


@njit(cache=True, inline="always")
def solve_mat(A, B):
    LU, perm, ok = lu_factor(A)
    if not ok:
        return np.zeros(B.shape), False
    return lu_solve_mat(LU, perm, B), True


@njit(cache=True, inline="always")
def solve_checked_vec(A, b):
    """As control.common.solve_checked: (x, ok) with Hadamard's ratio test."""
    n = A.shape[0]
    LU, perm, ok = lu_factor(A)
    if not ok:
        return np.zeros(n), False
    prod = 1.0
    for i in range(n):
        s = 0.0
        for j in range(A.shape[1]):
            s += A[i, j] * A[i, j]
        prod *= math.sqrt(s)
    ratio = abs(lu_det(LU, perm)) / prod
    if not ratio >= SINGULARITY_RATIO:
        return np.zeros(n), False
    return lu_solve_vec(LU, perm, b), True


@njit(cache=True)
def solve_checked_mat(A, B):
    X = np.empty(B.shape)
    ok = True
    for c in range(B.shape[1]):
        x, okc = solve_checked_vec(A, np.ascontiguousarray(B[:, c]))
        ok = ok and okc
        X[:, c] = x
    return X, ok


@njit(cache=True, inline="always")
def cholesky(A):
    """(L, ok): lower-triangular L with L L^T = A."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for j in range(n):
        s = A[j, j]
        for k in range(j):
            s -= L[j, k] * L[j, k]
        if not s > 0.0:
            return L, False
        d = math.sqrt(s)
        L[j, j] = d
        for i in range(j + 1, n):
            t = A[i, j]
            for k in range(j):
                t -= L[i, k] * L[j, k]
            L[i, j] = t / d
    return L, True


@njit(cache=True, inline="always")
def lower_solve_vec(L, b):
    n = L.shape[0]
    x = np.empty(n)
    for i in range(n):
        s = b[i]
        for j in range(i):
            s -= L[i, j] * x[j]
        x[i] = s / L[i, i]
    return x


@njit(cache=True, inline="always")
def lower_solve_mat(L, B):
    n, m = B.shape
    X = np.empty((n, m))
    for c in range(m):
        for i in range(n):
            s = B[i, c]
            for j in range(i):
                s -= L[i, j] * X[j, c]
            X[i, c] = s / L[i, i]
    return X


@njit(cache=True, inline="always")
def upper_solve_vec(L, b):
    """x with L^T x = b (L lower-triangular): the back substitution after :func:`lower_solve_vec`."""
    n = L.shape[0]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        s = b[i]
        for j in range(i + 1, n):
            s -= L[j, i] * x[j]
        x[i] = s / L[i, i]
    return x


@njit(cache=True, inline="always")
def upper_solve_mat(L, B):
    """X with L^T X = B (L lower-triangular)."""
    n, m = B.shape
    X = np.empty((n, m))
    for c in range(m):
        for i in range(n - 1, -1, -1):
            s = B[i, c]
            for j in range(i + 1, n):
                s -= L[j, i] * X[j, c]
            X[i, c] = s / L[i, i]
    return X


@njit(cache=True, inline="always")
def norm2(x):
    s = 0.0
    for v in x.ravel():
        s += v * v
    return math.sqrt(s)


@njit(cache=True)
def sym_max_eigenvalue(A):
    """Largest eigenvalue of a symmetric matrix (cyclic Jacobi)."""
    n = A.shape[0]
    a = A.copy()
    for _sweep in range(100):
        off = 0.0
        for i in range(n):
            for j in range(i + 1, n):
                off += a[i, j] * a[i, j]
        if off < 1e-300:
            break
        for p in range(n):
            for q in range(p + 1, n):
                if a[p, q] == 0.0:
                    continue
                theta = (a[q, q] - a[p, p]) / (2.0 * a[p, q])
                t = (1.0 if theta >= 0 else -1.0) / (abs(theta) + math.sqrt(theta * theta + 1.0))
                c = 1.0 / math.sqrt(t * t + 1.0)
                s = t * c
                for k in range(n):
                    akp, akq = a[k, p], a[k, q]
                    a[k, p] = c * akp - s * akq
                    a[k, q] = s * akp + c * akq
                for k in range(n):
                    apk, aqk = a[p, k], a[q, k]
                    a[p, k] = c * apk - s * aqk
                    a[q, k] = s * apk + c * aqk
    m = a[0, 0]
    for i in range(1, n):
        if a[i, i] > m:
            m = a[i, i]
    return m


@njit(cache=True, inline="always")
def gerschgorin_lower(A):
    n = A.shape[0]
    m = np.inf
    for i in range(n):
        r = 0.0
        for j in range(n):
            r += abs(A[i, j])
        r -= abs(A[i, i])
        v = A[i, i] - r
        if v < m:
            m = v
    return m


@njit(cache=True, inline="always")
def all_finite(x):
    for v in x.ravel():
        if not math.isfinite(v):
            return False
    return True
