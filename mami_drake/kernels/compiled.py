"""The compiled per-period computation (numba ``njit(cache=True)``), in one module.

Everything a control period needs is here: the closure of the parallel mechanism (Newton,
Eqs. 2-3, 13-14), the reduced dynamics of a planar tree of revolute joints (Eq. 1), every
registered law (Eqs. 4-12, 74, 86-91, the adaptive law), the payload estimator, the hold
compensation, and the exact plant's derivative. The Python implementations
(:mod:`mami_drake.mechanisms`, :mod:`mami_drake.control`) stay the reference: each function
here mirrors one of them in the same order of operations, and the tests compare them at
1e-12 over random states.

Why one module: numba's on-disk cache tracks the source file of the function it caches,
not the files of the functions that one calls, so a kernel split over files could load a
stale compiled callee after an edit. Kept in one file, an edit invalidates them all.

Conventions: no Python objects cross the boundary. A mechanism is two packed arrays
(``MF`` floats, ``MI`` integers, laid out by :mod:`mami_drake.kernels.packing`); a law is
two more (``LF``, ``LI``). Failures are not raised inside compiled code: a function returns
a status (``OK`` or one of the codes below) and the Python caller re-runs the reference,
which raises the error with its full message.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit as _njit


def njit(*args, **kwargs):
    """numba's njit with numpy's error model: a division by zero gives inf or NaN (caught by
    the status checks) instead of raising inside compiled code, and loops need no checks."""
    kwargs.setdefault("error_model", "numpy")
    return _njit(*args, **kwargs)

# Status codes (0: success).
OK = 0
CLOSURE_NO_CONVERGENCE = 1
CLOSURE_SINGULAR = 2
CLOSURE_STALLED = 3
NON_FINITE = 4
SINGULAR_JACOBIAN = 5
ASSUMPTION_VIOLATION = 6
NOT_POSITIVE_DEFINITE = 7
BAD_ESTIMATE = 8

SINGULARITY_RATIO = 1e-12  # = mami_drake.control.common.SINGULARITY_RATIO (tested)

# Layout of the integer header MI[0:HEADER] (offsets into MF / MI), see packing.py.
H_KIND, H_NQ, H_NV, H_NPHI, H_NMACRO, H_TASK, H_MAXIT, H_NB = 0, 1, 2, 3, 4, 5, 6, 7
H_F_GEOM, H_F_YHOME, H_F_W, H_F_TOL, H_F_MASS, H_F_IZZ, H_F_CSIGN, H_F_CD = 8, 9, 10, 11, 12, 13, 14, 15
H_I_QSLOT, H_I_VSLOT, H_I_PHIX, H_I_PHIDOTX, H_I_CSTART, H_I_CJOINT, H_I_ACT = 16, 17, 18, 19, 20, 21, 22
H_F_PHI0 = 23
# The planar kind (any planar tree with point-to-point loop closures, e.g. a generic
# mechanism description): unit-payload masses, reflected rotor inertias, the points
# (end-effector origin, then P_k, Q_k of each loop) with their chains, the passive
# coordinates, the home closure, the home yaw.
H_F_MASSU, H_F_IZZU, H_F_ROTOR = 24, 25, 26
H_NPOINTS, H_NLOOPS, H_NPAS = 27, 28, 29
H_I_PSTART, H_I_PJOINT, H_F_PSIGN, H_F_PD, H_F_PBASE = 30, 31, 32, 33, 34
H_I_PASQ, H_I_PASV, H_F_QHOME, H_F_THETA0 = 35, 36, 37, 38
HEADER = 39

KIND_PARALLEL = 0
KIND_PLANAR = 1

# Law ids and the law header LI[0:LAW_HEADER].
LAW_STABILIZING, LAW_ROBUST, LAW_ADAPTIVE, LAW_RESOLVED, LAW_MINTORQUE, LAW_DECOMPOSITION = 0, 1, 2, 3, 4, 5
L_ID, L_FORM, L_BOUNDS, L_HOLD, L_ESTIMATOR, L_NDIAG = 0, 1, 2, 3, 4, 5
# The sensors: L_SENSOR 0 (the plant's state), 1 (encoders, true velocity), 2 (encoders,
# velocity by finite difference), 3 (filtered difference), 4 (second-order difference), 5 (the
# observer); their memory [seen, phi_prev (n), phi_prev2 (n), velocity (n)] (the observer's:
# control.observer.observer_memory_size) starts at LI[L_SENSOR_AT].
L_SENSOR, L_SENSOR_AT = 6, 7
SENSOR_TRUE_VELOCITY, SENSOR_DIFFERENCE, SENSOR_FILTERED, SENSOR_DIFFERENCE2, SENSOR_OBSERVER = 1, 2, 3, 4, 5
LAW_HEADER = 8
# LF layout: [lambdas (2m), P (4m x 4m), r, m_nom, oracle_dm, lambda_e, lambda_virtual, tau,
#             est: forgetting, min_excitation, confidence, radius_floor*m_nom, m_low, m_high,
#             declared_radius, period, change coefficient, change threshold,
#             torque limits (n, phi's order; inf: none),
#             sensors: quantum [rad] (0: none), filter coefficient, control period,
#             observer: R_enc, q, initial rate variance, payload prior variance, payload bound
#             |dm|, payload drift variance rate]
N_LAW_SCALARS = 16
N_SENSOR = 9


# ----------------------------------------------------------------------- small linear algebra

@njit(cache=True, no_cpython_wrapper=True)
def mm(A, B):
    """A B (no BLAS: numba's matmul needs SciPy, and at these sizes loops are as fast)."""
    n, k = A.shape
    m = B.shape[1]
    C = np.zeros((n, m))
    for i in range(n):
        for p in range(k):
            a = A[i, p]
            for j in range(m):
                C[i, j] += a * B[p, j]
    return C


@njit(cache=True, no_cpython_wrapper=True)
def mv(A, x):
    n, k = A.shape
    y = np.zeros(n)
    for i in range(n):
        s = 0.0
        for p in range(k):
            s += A[i, p] * x[p]
        y[i] = s
    return y


@njit(cache=True, no_cpython_wrapper=True)
def dot(x, y):
    s = 0.0
    for i in range(x.size):
        s += x[i] * y[i]
    return s


@njit(cache=True, no_cpython_wrapper=True)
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


@njit(cache=True, no_cpython_wrapper=True)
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


@njit(cache=True, no_cpython_wrapper=True)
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


@njit(cache=True, no_cpython_wrapper=True)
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


@njit(cache=True, no_cpython_wrapper=True)
def solve_vec(A, b):
    """(x, ok): A^-1 b by LU with partial pivoting."""
    LU, perm, ok = lu_factor(A)
    if not ok:
        return np.zeros(A.shape[0]), False
    return lu_solve_vec(LU, perm, b), True


@njit(cache=True, no_cpython_wrapper=True)
def solve_mat(A, B):
    LU, perm, ok = lu_factor(A)
    if not ok:
        return np.zeros(B.shape), False
    return lu_solve_mat(LU, perm, B), True


@njit(cache=True, no_cpython_wrapper=True)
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


@njit(cache=True, no_cpython_wrapper=True)
def solve_checked_mat(A, B):
    X = np.empty(B.shape)
    ok = True
    for c in range(B.shape[1]):
        x, okc = solve_checked_vec(A, np.ascontiguousarray(B[:, c]))
        ok = ok and okc
        X[:, c] = x
    return X, ok


@njit(cache=True, no_cpython_wrapper=True)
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


@njit(cache=True, no_cpython_wrapper=True)
def lower_solve_vec(L, b):
    n = L.shape[0]
    x = np.empty(n)
    for i in range(n):
        s = b[i]
        for j in range(i):
            s -= L[i, j] * x[j]
        x[i] = s / L[i, i]
    return x


@njit(cache=True, no_cpython_wrapper=True)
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


@njit(cache=True, no_cpython_wrapper=True)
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


@njit(cache=True, no_cpython_wrapper=True)
def norm2(x):
    s = 0.0
    for v in x.ravel():
        s += v * v
    return math.sqrt(s)


@njit(cache=True, no_cpython_wrapper=True)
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


@njit(cache=True, no_cpython_wrapper=True)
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


@njit(cache=True)
def all_finite(x):
    for v in x.ravel():
        if not math.isfinite(v):
            return False
    return True


# ------------------------------------------------------------------------ parallel closure
@njit(cache=True, no_cpython_wrapper=True)
def _terms(geom, phi, y):
    """kinematics._terms: the residual r (6) and the per-leg parts (3 x 8)."""
    r = np.empty(6)
    parts = np.empty((3, 8))
    ct, st = math.cos(y[5]), math.sin(y[5])
    cx, cy = y[3], y[4]
    for k in range(3):
        bx, by, L1, L2, L3 = geom[k, 0], geom[k, 1], geom[k, 2], geom[k, 3], geom[k, 4]
        h1, h2, h3, vx, vy = geom[k, 5], geom[k, 6], geom[k, 7], geom[k, 8], geom[k, 9]
        ql, qe, qs = phi[k], y[k], phi[3 + k]
        a1 = h1 + ql
        a2 = h2 + ql + qe
        a3 = h3 + ql + qe + qs
        c1, s1 = L1 * math.cos(a1), L1 * math.sin(a1)
        c2, s2 = L2 * math.cos(a2), L2 * math.sin(a2)
        c3, s3 = L3 * math.cos(a3), L3 * math.sin(a3)
        Rvx = ct * vx - st * vy
        Rvy = st * vx + ct * vy
        r[2 * k] = bx + (c1 + c2 + c3) - cx - Rvx
        r[2 * k + 1] = by + (s1 + s2 + s3) - cy - Rvy
        parts[k, 0], parts[k, 1], parts[k, 2], parts[k, 3] = c1, s1, c2, s2
        parts[k, 4], parts[k, 5], parts[k, 6], parts[k, 7] = c3, s3, Rvx, Rvy
    return r, parts


@njit(cache=True, no_cpython_wrapper=True)
def _max_abs(r):
    m = 0.0
    for v in r:
        if v != v:
            return np.nan
        a = abs(v)
        if a > m:
            m = a
    return m


@njit(cache=True, no_cpython_wrapper=True)
def _jacobian(parts):
    J = np.zeros((6, 12))
    for k in range(3):
        c1, s1, c2, s2, c3, s3, Rvx, Rvy = (
            parts[k, 0], parts[k, 1], parts[k, 2], parts[k, 3], parts[k, 4], parts[k, 5], parts[k, 6], parts[k, 7]
        )
        ds_x, ds_y = -s3, c3
        de_x, de_y = ds_x + -s2, ds_y + c2
        dl_x, dl_y = de_x + -s1, de_y + c1
        J[2 * k, 3] = -1.0
        J[2 * k, 5] = Rvy
        J[2 * k + 1, 4] = -1.0
        J[2 * k + 1, 5] = -Rvx
        J[2 * k, k], J[2 * k + 1, k] = de_x, de_y
        J[2 * k, 6 + k], J[2 * k + 1, 6 + k] = dl_x, dl_y
        J[2 * k, 9 + k], J[2 * k + 1, 9 + k] = ds_x, ds_y
    return J


@njit(cache=True, no_cpython_wrapper=True)
def _newton_step(parts, r):
    """kinematics._newton_step: (step, ok)."""
    A = np.empty((3, 3))
    g = np.empty(3)
    legs = np.empty((3, 6))
    for k in range(3):
        c2, s2, c3, s3, Rvx, Rvy = parts[k, 2], parts[k, 3], parts[k, 4], parts[k, 5], parts[k, 6], parts[k, 7]
        ex, ey = -s3 + -s2, c3 + c2
        rx, ry = r[2 * k], r[2 * k + 1]
        A[k, 0], A[k, 1], A[k, 2] = ey, -ex, -(ey * Rvy + ex * Rvx)
        g[k] = ex * ry - ey * rx
        legs[k, 0], legs[k, 1], legs[k, 2], legs[k, 3], legs[k, 4], legs[k, 5] = ex, ey, rx, ry, Rvx, Rvy
    a, b, c = A[0, 0], A[0, 1], A[0, 2]
    d, e, f = A[1, 0], A[1, 1], A[1, 2]
    p, q, s = A[2, 0], A[2, 1], A[2, 2]
    C11, C12, C13 = e * s - f * q, f * p - d * s, d * q - e * p
    det = a * C11 + b * C12 + c * C13
    step = np.zeros(6)
    if det == 0.0 or det != det:
        return step, False
    g1, g2, g3 = g[0], g[1], g[2]
    dx = (C11 * g1 + (c * q - b * s) * g2 + (b * f - c * e) * g3) / det
    dy = (C12 * g1 + (a * s - c * p) * g2 + (c * d - a * f) * g3) / det
    dth = (C13 * g1 + (b * p - a * q) * g2 + (a * e - b * d) * g3) / det
    step[3], step[4], step[5] = dx, dy, dth
    for k in range(3):
        ex, ey, rx, ry, Rvx, Rvy = legs[k, 0], legs[k, 1], legs[k, 2], legs[k, 3], legs[k, 4], legs[k, 5]
        step[k] = (ex * (rx + dx - Rvy * dth) + ey * (ry + dy + Rvx * dth)) / (ex * ex + ey * ey)
    return step, True


@njit(cache=True, no_cpython_wrapper=True)
def parallel_solve(geom, phi, y0, tol, max_iterations):
    """kinematics._solve: (status, y, r, parts, iterations)."""
    y = y0.copy()
    r, parts = _terms(geom, phi, y)
    err = _max_abs(r)
    if err != err:
        return NON_FINITE, y, r, parts, 0
    it = 0
    while err > tol:
        if it >= max_iterations:
            return CLOSURE_NO_CONVERGENCE, y, r, parts, it
        step, ok = _newton_step(parts, r)
        if not ok:
            return CLOSURE_SINGULAR, y, r, parts, it
        t = 1.0
        while True:
            y_new = y - t * step
            r_new, parts_new = _terms(geom, phi, y_new)
            err_new = _max_abs(r_new)
            if err_new < err or t < 1e-4:
                break
            t *= 0.5
        it += 1
        if not err_new < err:
            if err_new <= 10 * tol:
                y, r, parts, err = y_new, r_new, parts_new, err_new
                break
            return CLOSURE_STALLED, y, r, parts, it
        y, r, parts, err = y_new, r_new, parts_new, err_new
    return OK, y, r, parts, it


@njit(cache=True, no_cpython_wrapper=True)
def _bias_c(parts, phidot, ydot):
    """r's acceleration at zero angular accelerations (kinematics._task_from_solution)."""
    c = np.empty(6)
    thetadot2 = ydot[5] * ydot[5]
    for k in range(3):
        c1, s1, c2, s2, c3, s3, Rvx, Rvy = (
            parts[k, 0], parts[k, 1], parts[k, 2], parts[k, 3], parts[k, 4], parts[k, 5], parts[k, 6], parts[k, 7]
        )
        w1 = phidot[k]
        w2 = w1 + ydot[k]
        w3 = w2 + phidot[3 + k]
        w1, w2, w3 = w1 * w1, w2 * w2, w3 * w3
        c[2 * k] = -(w1 * c1 + w2 * c2 + w3 * c3) + thetadot2 * Rvx
        c[2 * k + 1] = -(w1 * s1 + w2 * s2 + w3 * s3) + thetadot2 * Rvy
    return c


@njit(cache=True, no_cpython_wrapper=True)
def parallel_task(parts, phidot):
    """(ok, D (6x6), ydot (6), b (6), LU, perm) at a solved closure (Eqs. 2-3), with
    D = -(dr/dy)^-1 dr/dphi and b = -(dr/dy)^-1 c; (LU, perm) factor dr/dy for more biases."""
    J = _jacobian(parts)
    LU, perm, ok = lu_factor(J[:, :6])
    if not ok:
        z = np.zeros((6, 6))
        return False, z, np.zeros(6), np.zeros(6), LU, perm
    D = -lu_solve_mat(LU, perm, J[:, 6:])
    ydot = mv(D, phidot)
    c = _bias_c(parts, phidot, ydot)
    b = -lu_solve_vec(LU, perm, c)
    return True, D, ydot, b, LU, perm


@njit(cache=True, no_cpython_wrapper=True)
def parallel_q(MI, phi, y):
    """kinematics._q_from."""
    nq = MI[H_NQ]
    o = MI[H_I_QSLOT]
    q = np.zeros(nq)
    for k in range(3):
        q[MI[o + k]] = phi[k]
        q[MI[o + 3 + k]] = phi[3 + k]
        q[MI[o + 6 + k]] = y[k]
    q[MI[o + 9]] = y[5] - (phi[0] + y[0] + phi[3])
    return q


@njit(cache=True)
def parallel_y_from_q(MF, MI, q):
    """kinematics._y_list_from_positions."""
    o = MI[H_I_QSLOT]
    geom = MF[MI[H_F_GEOM] : MI[H_F_GEOM] + 30].reshape(3, 10)
    bx, by, L1, L2, L3 = geom[0, 0], geom[0, 1], geom[0, 2], geom[0, 3], geom[0, 4]
    h1, h2, h3, vx, vy = geom[0, 5], geom[0, 6], geom[0, 7], geom[0, 8], geom[0, 9]
    ql, qe, qs = q[MI[o]], q[MI[o + 6]], q[MI[o + 3]]
    a1 = h1 + ql
    a2 = h2 + (ql + qe)
    a3 = h3 + (ql + qe + qs)
    tip_x = bx + (L1 * math.cos(a1) + L2 * math.cos(a2) + L3 * math.cos(a3))
    tip_y = by + (L1 * math.sin(a1) + L2 * math.sin(a2) + L3 * math.sin(a3))
    theta = ql + qe + qs + q[MI[o + 9]]
    ct, st = math.cos(theta), math.sin(theta)
    y = np.empty(6)
    y[0], y[1], y[2] = qe, q[MI[o + 7]], q[MI[o + 8]]
    y[3] = tip_x - (ct * vx - st * vy)
    y[4] = tip_y - (st * vx + ct * vy)
    y[5] = theta
    return y


@njit(cache=True, no_cpython_wrapper=True)
def parallel_velocity_map(MI, D, b):
    """S (nv x 6), s (nv): kinematics.generalized_velocity_map."""
    nv = MI[H_NV]
    o = MI[H_I_VSLOT]
    S = np.zeros((nv, 6))
    s = np.zeros(nv)
    for k in range(3):
        S[MI[o + k], k] = 1.0
        S[MI[o + 3 + k], 3 + k] = 1.0
        ie = MI[o + 6 + k]
        for j in range(6):
            S[ie, j] = D[k, j]
        s[ie] = b[k]
    iv = MI[o + 9]
    for j in range(6):
        S[iv, j] = -D[0, j] + D[5, j]
    S[iv, 0] += -1.0
    S[iv, 3] += -1.0
    s[iv] = -b[0] + b[5]
    return S, s


# ------------------------------------------------------------------- planar tree dynamics
@njit(cache=True, no_cpython_wrapper=True)
def tree_dynamics_of(MF, MI, mass, izz, q, v):
    """(M, C v) of a planar tree of revolute joints about the vertical, gravity-free.

    Body b's centre of mass is reached from the world by the chain of joints c_1..c_k
    (root to leaf) with angles theta_i = sign_i q_ci; with d_i the home (q = 0) vectors
    from pivot i to pivot i+1 (the last to the centre of mass) and Theta_i = theta_1 + .. +
    theta_i, p_b = P_1 + sum_i R(Theta_i) d_i, so J_v's column of c_l is
    sign_l sum_{i >= l} R(Theta_i) d_i^perp, omega_b = sum_l sign_l v_cl, and the bias
    acceleration is -sum_i Thetadot_i^2 R(Theta_i) d_i. M = sum_b m_b J_v^T J_v +
    I_b w_b w_b^T, C v = sum_b m_b J_v^T a_bias (a body turning about a principal axis has no
    gyroscopic term).
    """
    nv = MI[H_NV]
    nb = MI[H_NB]
    o_start = MI[H_I_CSTART]
    o_joint = MI[H_I_CJOINT]
    o_sign = MI[H_F_CSIGN]
    o_d = MI[H_F_CD]
    M = np.zeros((nv, nv))
    Cv = np.zeros(nv)
    segx = np.empty(nv + 1)
    segy = np.empty(nv + 1)
    jx = np.zeros(nv)
    jy = np.zeros(nv)
    w = np.zeros(nv)
    for bdy in range(nb):
        k0, k1 = MI[o_start + bdy], MI[o_start + bdy + 1]
        theta = 0.0
        thetadot = 0.0
        ax = 0.0
        ay = 0.0
        for i in range(k0, k1):
            j = MI[o_joint + i]
            sg = MF[o_sign + i]
            theta += sg * q[j]
            thetadot += sg * v[j]
            c, s = math.cos(theta), math.sin(theta)
            dx, dy = MF[o_d + 2 * i], MF[o_d + 2 * i + 1]
            sx = c * dx - s * dy
            sy = s * dx + c * dy
            segx[i - k0] = sx
            segy[i - k0] = sy
            w2 = thetadot * thetadot
            ax -= w2 * sx
            ay -= w2 * sy
        px = 0.0
        py = 0.0
        for i in range(k1 - 1, k0 - 1, -1):
            px += -segy[i - k0]
            py += segx[i - k0]
            j = MI[o_joint + i]
            sg = MF[o_sign + i]
            jx[j] = sg * px
            jy[j] = sg * py
            w[j] = sg
        m = mass[bdy]
        I = izz[bdy]
        for i in range(k0, k1):
            a = MI[o_joint + i]
            Cv[a] += m * (jx[a] * ax + jy[a] * ay)
            for l in range(k0, k1):
                bb = MI[o_joint + l]
                M[a, bb] += m * (jx[a] * jx[bb] + jy[a] * jy[bb]) + I * w[a] * w[bb]
        for i in range(k0, k1):
            j = MI[o_joint + i]
            jx[j] = 0.0
            jy[j] = 0.0
            w[j] = 0.0
    return M, Cv


@njit(cache=True)
def tree_dynamics(MF, MI, q, v):
    """(M, C v) of the mechanism's tree (the reflected rotor inertias on M's diagonal)."""
    nb = MI[H_NB]
    M, Cv = tree_dynamics_of(
        MF, MI, MF[MI[H_F_MASS] : MI[H_F_MASS] + nb], MF[MI[H_F_IZZ] : MI[H_F_IZZ] + nb], q, v
    )
    if MI[H_KIND] == KIND_PLANAR:
        rotor = MF[MI[H_F_ROTOR] : MI[H_F_ROTOR] + MI[H_NV]]
        for j in range(MI[H_NV]):
            M[j, j] += rotor[j]
    return M, Cv


@njit(cache=True, no_cpython_wrapper=True)
def payload_tree_dynamics(MF, MI, q, v):
    """d(M, C v)/dm: the tree with the payload at unit mass and every other body massless."""
    nb = MI[H_NB]
    return tree_dynamics_of(
        MF, MI, MF[MI[H_F_MASSU] : MI[H_F_MASSU] + nb], MF[MI[H_F_IZZU] : MI[H_F_IZZU] + nb], q, v
    )


@njit(cache=True, no_cpython_wrapper=True)
def reduced_dynamics(MF, MI, q, S, s, phidot):
    """(I*, N, v): I* = S^T M S (symmetrized), N = S^T (C v + M s), v = S phidot (Eq. 1)."""
    v = mv(S, phidot)
    M, Cv = tree_dynamics(MF, MI, q, v)
    inertia = mm(S.T, mm(M, S))
    inertia = 0.5 * (inertia + inertia.T)
    bias = mv(S.T, Cv + mv(M, s))
    return inertia, bias, v


# ------------------------------------------------------------------------- the model step
@njit(cache=True, no_cpython_wrapper=True)
def _failed_step(MI, status, y):
    """model_step's return on a failure (zeros; the caller reads only the status)."""
    n, m = MI[H_NPHI], MI[H_TASK]
    z, zn = np.zeros((n, n)), np.zeros(n)
    return (status, y, np.zeros(MI[H_NQ]), np.zeros(MI[H_NV]), np.zeros(2 * m), np.zeros((2 * m, n)),
            np.zeros(2 * m), np.zeros(2 * m), z, zn, z.copy(), zn.copy(), np.zeros(m))


@njit(cache=True, no_cpython_wrapper=True)
def parallel_model_step(MF, MI, phi, phidot, y0):
    """All of one step's model work (mechanism.step): returns (status, y, q, v, A, I*, N, I_m,
    N_m, h_ll) with A = (u, G, u_dot, Gdot phidot, u_hat, G_hat, u_hat_dot, G_hat_dot phidot)
    packed as the augmented rows: U (2m), Gt (2m x n) = G~, Ud (2m), H (2m) = H~ phidot.

    h_ll: Gdot phidot of the actual closure at phidot with its micro rates zeroed
    (mechanism.task_bias, Eqs. 8-9).
    """
    n = MI[H_NPHI]
    m = MI[H_TASK]
    nm = MI[H_NMACRO]
    geom = MF[MI[H_F_GEOM] : MI[H_F_GEOM] + 30].reshape(3, 10)
    tol = MF[MI[H_F_TOL]]
    maxit = MI[H_MAXIT]
    U = np.zeros(2 * m)
    Gt = np.zeros((2 * m, n))
    Ud = np.zeros(2 * m)
    H = np.zeros(2 * m)
    status, y, r, parts, it = parallel_solve(geom, phi, y0, tol, maxit)
    if status != OK:
        return _failed_step(MI, status, y)
    ok, D, ydot, b, LU, perm = parallel_task(parts, phidot)
    if not ok:
        return _failed_step(MI, CLOSURE_SINGULAR, y)
    q = parallel_q(MI, phi, y)
    for i in range(m):
        U[i] = y[3 + i]
        Ud[i] = ydot[3 + i]
        H[i] = b[3 + i]
        for j in range(n):
            Gt[i, j] = D[3 + i, j]
    # h_ll: the same bias at phidot with the micro rates zeroed.
    pl = phidot.copy()
    pl[nm:] = 0.0
    ydot_l = mv(D, pl)
    b_l = -lu_solve_vec(LU, perm, _bias_c(parts, pl, ydot_l))
    h_ll = b_l[3 : 3 + m].copy()
    # The virtual closure at (phi_l, phi_s0), phidot_s = 0, from the actual solution.
    phi0 = MF[MI[H_F_PHI0] : MI[H_F_PHI0] + n]
    phi_v = phi.copy()
    phi_v[nm:] = phi0[nm:]
    phidot_v = phidot.copy()
    phidot_v[nm:] = 0.0
    status, yv, rv, parts_v, itv = parallel_solve(geom, phi_v, y, tol, maxit)
    if status != OK:
        return _failed_step(MI, status, y)
    ok, Dv, ydotv, bv, _, _ = parallel_task(parts_v, phidot_v)
    if not ok:
        return _failed_step(MI, CLOSURE_SINGULAR, y)
    for i in range(m):
        U[m + i] = yv[3 + i]
        Ud[m + i] = ydotv[3 + i]
        H[m + i] = bv[3 + i]
        for j in range(nm):
            Gt[m + i, j] = Dv[3 + i, j]
    S, s = parallel_velocity_map(MI, D, b)
    inertia, bias, v = reduced_dynamics(MF, MI, q, S, s, phidot)
    # Payload sensitivity: I_m = G^T W G, N_m = G^T W Gdot phidot (mechanism.mass_derivative).
    Wd = MF[MI[H_F_W] : MI[H_F_W] + m]
    G = Gt[:m]
    WG = np.empty((m, n))
    for i in range(m):
        for j in range(n):
            WG[i, j] = Wd[i] * G[i, j]
    I_m = mm(G.T, WG)
    N_m = mv(WG.T, H[:m])
    return OK, y, q, v, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll


@njit(cache=True, no_cpython_wrapper=True)
def parallel_reduced_state(MF, MI, phi, phidot, y0, dm):
    """What the exact plant needs (mechanism.reduced_state): (status, y, q, v, I*, N), with the
    payload dm [kg] heavier than the model's: I* + dm I_m, N + dm N_m (I_m = G^T W G, N_m =
    G^T W Gdot phidot, mechanism.mass_derivative)."""
    geom = MF[MI[H_F_GEOM] : MI[H_F_GEOM] + 30].reshape(3, 10)
    n = MI[H_NPHI]
    m = MI[H_TASK]
    status, y, r, parts, it = parallel_solve(geom, phi, y0, MF[MI[H_F_TOL]], MI[H_MAXIT])
    z = np.zeros((n, n))
    if status != OK:
        return status, y, np.zeros(MI[H_NQ]), np.zeros(MI[H_NV]), z, np.zeros(n)
    ok, D, ydot, b, _, _ = parallel_task(parts, phidot)
    if not ok:
        return CLOSURE_SINGULAR, y, np.zeros(MI[H_NQ]), np.zeros(MI[H_NV]), z, np.zeros(n)
    q = parallel_q(MI, phi, y)
    S, s = parallel_velocity_map(MI, D, b)
    inertia, bias, v = reduced_dynamics(MF, MI, q, S, s, phidot)
    if dm != 0.0:
        Wd = MF[MI[H_F_W] : MI[H_F_W] + m]
        G = np.ascontiguousarray(D[3 : 3 + m])
        WG = np.empty((m, n))
        for i in range(m):
            for j in range(n):
                WG[i, j] = Wd[i] * G[i, j]
        inertia = inertia + dm * mm(G.T, WG)
        bias = bias + dm * mv(WG.T, b[3 : 3 + m].copy())
    return OK, y, q, v, inertia, bias


@njit(cache=True, no_cpython_wrapper=True)
def point_kinematics(MF, MI, k, q, v):
    """Point k's world position p (2), Jacobian J (2 x nv), bias acceleration a (2) and its
    body's yaw Theta and angular-velocity row w (nv), on the chain machinery of tree_dynamics."""
    nv = MI[H_NV]
    k0, k1 = MI[MI[H_I_PSTART] + k], MI[MI[H_I_PSTART] + k + 1]
    o_joint, o_sign, o_d = MI[H_I_PJOINT], MI[H_F_PSIGN], MI[H_F_PD]
    px, py = MF[MI[H_F_PBASE] + 2 * k], MF[MI[H_F_PBASE] + 2 * k + 1]
    J = np.zeros((2, nv))
    w = np.zeros(nv)
    theta = 0.0
    thetadot = 0.0
    ax = 0.0
    ay = 0.0
    segx = np.empty(k1 - k0)
    segy = np.empty(k1 - k0)
    for i in range(k0, k1):
        j = MI[o_joint + i]
        sg = MF[o_sign + i]
        theta += sg * q[j]
        thetadot += sg * v[j]
        c, sn = math.cos(theta), math.sin(theta)
        dx, dy = MF[o_d + 2 * i], MF[o_d + 2 * i + 1]
        sx = c * dx - sn * dy
        sy = sn * dx + c * dy
        segx[i - k0] = sx
        segy[i - k0] = sy
        px += sx
        py += sy
        w2 = thetadot * thetadot
        ax -= w2 * sx
        ay -= w2 * sy
    cx = 0.0
    cy = 0.0
    for i in range(k1 - 1, k0 - 1, -1):
        cx += -segy[i - k0]
        cy += segx[i - k0]
        j = MI[o_joint + i]
        sg = MF[o_sign + i]
        J[0, j] += sg * cx
        J[1, j] += sg * cy
        w[j] += sg
    p = np.empty(2)
    p[0], p[1] = px, py
    a = np.empty(2)
    a[0], a[1] = ax, ay
    return p, J, a, theta, w


@njit(cache=True, no_cpython_wrapper=True)
def planar_residual(MF, MI, q):
    """r (2K): p_W(P_k) - p_W(Q_k), loop by loop, and max_k |r_k| (NaN-safe)."""
    K = MI[H_NLOOPS]
    nv = MI[H_NV]
    r = np.empty(2 * K)
    zero = np.zeros(nv)
    err = 0.0
    for k in range(K):
        pP, _, _, _, _ = point_kinematics(MF, MI, 1 + 2 * k, q, zero)
        pQ, _, _, _, _ = point_kinematics(MF, MI, 2 + 2 * k, q, zero)
        r[2 * k] = pP[0] - pQ[0]
        r[2 * k + 1] = pP[1] - pQ[1]
        e = math.sqrt(r[2 * k] * r[2 * k] + r[2 * k + 1] * r[2 * k + 1])
        if e != e:
            err = np.nan
        elif e > err:
            err = e
    return r, err


@njit(cache=True, no_cpython_wrapper=True)
def planar_constraint(MF, MI, q, v):
    """J = dr/dv (2K x nv) and its bias Jdot v (2K) at (q, v)."""
    K = MI[H_NLOOPS]
    nv = MI[H_NV]
    J = np.empty((2 * K, nv))
    bias = np.empty(2 * K)
    for k in range(K):
        _, JP, aP, _, _ = point_kinematics(MF, MI, 1 + 2 * k, q, v)
        _, JQ, aQ, _, _ = point_kinematics(MF, MI, 2 + 2 * k, q, v)
        for j in range(nv):
            J[2 * k, j] = JP[0, j] - JQ[0, j]
            J[2 * k + 1, j] = JP[1, j] - JQ[1, j]
        bias[2 * k] = aP[0] - aQ[0]
        bias[2 * k + 1] = aP[1] - aQ[1]
    return J, bias


@njit(cache=True, no_cpython_wrapper=True)
def planar_solve(MF, MI, phi, q_start):
    """generic._closure: Newton on r(q) = 0 over the passive coordinates. (status, q, iterations)."""
    n = MI[H_NPHI]
    npas = MI[H_NPAS]
    q = q_start.copy()
    phi_q = MI[MI[H_I_PHIX] : MI[H_I_PHIX] + n]
    pas_q = MI[MI[H_I_PASQ] : MI[H_I_PASQ] + npas]
    pas_v = MI[MI[H_I_PASV] : MI[H_I_PASV] + npas]
    for i in range(n):
        q[phi_q[i]] = phi[i]
    if MI[H_NLOOPS] == 0:
        return OK, q, 0
    tol = MF[MI[H_F_TOL]]
    r, err = planar_residual(MF, MI, q)
    it = 0
    zero = np.zeros(MI[H_NV])
    while not err <= tol:
        if it >= MI[H_MAXIT]:
            return CLOSURE_NO_CONVERGENCE, q, it
        J, _ = planar_constraint(MF, MI, q, zero)
        Jp = np.empty((2 * MI[H_NLOOPS], npas))
        for a in range(Jp.shape[0]):
            for b in range(npas):
                Jp[a, b] = J[a, pas_v[b]]
        step, ok = solve_vec(Jp, r)
        if not ok:
            return CLOSURE_SINGULAR, q, it
        t = 1.0
        while True:
            q_new = q.copy()
            for b in range(npas):
                q_new[pas_q[b]] -= t * step[b]
            r_new, err_new = planar_residual(MF, MI, q_new)
            if err_new < err or t < 1e-4:
                break
            t *= 0.5
        it += 1
        if not err_new < err:
            if err_new <= 10 * tol:
                q, r, err = q_new, r_new, err_new
                break
            return CLOSURE_STALLED, q, it
        q, r, err = q_new, r_new, err_new
    return OK, q, it


@njit(cache=True, no_cpython_wrapper=True)
def planar_velocity_map(MF, MI, q):
    """(ok, S (nv x n), LU, perm of J_p): v = S phidot on the closure (generic._velocity_map)."""
    n = MI[H_NPHI]
    nv = MI[H_NV]
    npas = MI[H_NPAS]
    phi_v = MI[MI[H_I_PHIDOTX] : MI[H_I_PHIDOTX] + n]
    pas_v = MI[MI[H_I_PASV] : MI[H_I_PASV] + npas]
    nq = MI[H_NQ]
    S = np.zeros((nv, n))
    for i in range(n):
        S[phi_v[i] - nq, i] = 1.0
    Jp = np.zeros((2 * MI[H_NLOOPS], npas))
    if npas == 0:  # a tree: S is the identity's columns, and there is no J_p to factor
        return True, S, np.zeros((0, 0)), np.arange(0)
    J, _ = planar_constraint(MF, MI, q, np.zeros(nv))
    Ja = np.empty((2 * MI[H_NLOOPS], n))
    for a in range(Jp.shape[0]):
        for b in range(npas):
            Jp[a, b] = J[a, pas_v[b]]
        for b in range(n):
            Ja[a, b] = J[a, phi_v[b] - nq]
    LU, perm, ok = lu_factor(Jp)
    if not ok:
        return False, S, LU, perm
    X = lu_solve_mat(LU, perm, Ja)
    for b in range(npas):
        for i in range(n):
            S[pas_v[b], i] = -X[b, i]
    return True, S, LU, perm


@njit(cache=True, no_cpython_wrapper=True)
def planar_acceleration(MF, MI, q, S, LU, perm, phidot):
    """(v, s, Gdot phidot): v = S phidot, s_p = -J_p^-1 (Jdot v), Gdot phidot = J_E s + a_E."""
    nv = MI[H_NV]
    npas = MI[H_NPAS]
    m = MI[H_TASK]
    pas_v = MI[MI[H_I_PASV] : MI[H_I_PASV] + npas]
    v = mv(S, phidot)
    s = np.zeros(nv)
    if npas > 0:
        _, bias = planar_constraint(MF, MI, q, v)
        sp = lu_solve_vec(LU, perm, bias)
        for b in range(npas):
            s[pas_v[b]] = -sp[b]
    _, JE, aE, _, wE = point_kinematics(MF, MI, 0, q, v)
    gdp = np.zeros(m)
    for j in range(nv):
        gdp[0] += JE[0, j] * s[j]
        gdp[1] += JE[1, j] * s[j]
        gdp[2] += wE[j] * s[j]
    gdp[0] += aE[0]
    gdp[1] += aE[1]
    return v, s, gdp


@njit(cache=True, no_cpython_wrapper=True)
def planar_task(MF, MI, q, S):
    """(u, G) of the end-effector frame: its origin and yaw from home (Eq. 2)."""
    n = MI[H_NPHI]
    nv = MI[H_NV]
    pE, JE, _, thE, wE = point_kinematics(MF, MI, 0, q, np.zeros(nv))
    u = np.empty(3)
    u[0], u[1] = pE[0], pE[1]
    d = thE - MF[MI[H_F_THETA0]]
    u[2] = d - 2.0 * math.pi * np.round(d / (2.0 * math.pi))  # math.remainder(d, 2 pi)
    G = np.zeros((3, n))
    for i in range(n):
        for j in range(nv):
            G[0, i] += JE[0, j] * S[j, i]
            G[1, i] += JE[1, j] * S[j, i]
            G[2, i] += wE[j] * S[j, i]
    return u, G


@njit(cache=True, no_cpython_wrapper=True)
def planar_dynamics(MF, MI, q, S, s, v):
    """(I*, N, I_m, N_m) (Eq. 1 and the payload sensitivity), S^T M S symmetrized."""
    M, Cv = tree_dynamics(MF, MI, q, v)
    inertia = mm(S.T, mm(M, S))
    inertia = 0.5 * (inertia + inertia.T)
    bias = mv(S.T, Cv + mv(M, s))
    Mm, Cm = payload_tree_dynamics(MF, MI, q, v)
    I_m = mm(S.T, mm(Mm, S))
    I_m = 0.5 * (I_m + I_m.T)
    N_m = mv(S.T, Cm + mv(Mm, s))
    return inertia, bias, I_m, N_m


@njit(cache=True, no_cpython_wrapper=True)
def planar_model_step(MF, MI, phi, phidot, q_start):
    """generic.DrakeMechanism.step compiled; returns as parallel_model_step (y = q)."""
    n = MI[H_NPHI]
    m = MI[H_TASK]
    nm = MI[H_NMACRO]
    status, q, it = planar_solve(MF, MI, phi, q_start)
    if status != OK:
        return _failed_step(MI, status, q)
    ok, S, LU, perm = planar_velocity_map(MF, MI, q)
    if not ok:
        return _failed_step(MI, CLOSURE_SINGULAR, q)
    v, s, gdp = planar_acceleration(MF, MI, q, S, LU, perm, phidot)
    u, G = planar_task(MF, MI, q, S)
    inertia, bias, I_m, N_m = planar_dynamics(MF, MI, q, S, s, v)
    pl = phidot.copy()
    pl[nm:] = 0.0
    _, _, h_ll = planar_acceleration(MF, MI, q, S, LU, perm, pl)
    # The virtual closure from the actual one moved to second order along phi_v - phi.
    phi0 = MF[MI[H_F_PHI0] : MI[H_F_PHI0] + n]
    phi_v = phi.copy()
    phi_v[nm:] = phi0[nm:]
    phidot_v = phidot.copy()
    phidot_v[nm:] = 0.0
    dphi = phi_v - phi
    _, s_dphi, _ = planar_acceleration(MF, MI, q, S, LU, perm, dphi)
    q_v = q + mv(S, dphi) + 0.5 * s_dphi
    status, qv, itv = planar_solve(MF, MI, phi_v, q_v)
    if status != OK:
        return _failed_step(MI, status, q)
    ok, Sv, LUv, permv = planar_velocity_map(MF, MI, qv)
    if not ok:
        return _failed_step(MI, CLOSURE_SINGULAR, q)
    _, _, gdpv = planar_acceleration(MF, MI, qv, Sv, LUv, permv, phidot_v)
    uv, Gv = planar_task(MF, MI, qv, Sv)
    U = np.empty(2 * m)
    Ud = np.empty(2 * m)
    H = np.empty(2 * m)
    Gt = np.zeros((2 * m, n))
    udot = mv(G, phidot)
    for i in range(nm, n):
        for r in range(m):
            Gv[r, i] = 0.0
    udotv = mv(Gv, phidot)
    for i in range(m):
        U[i], U[m + i] = u[i], uv[i]
        Ud[i], Ud[m + i] = udot[i], udotv[i]
        H[i], H[m + i] = gdp[i], gdpv[i]
        for j in range(n):
            Gt[i, j] = G[i, j]
            Gt[m + i, j] = Gv[i, j]
    return OK, q, q, v, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll


@njit(cache=True, no_cpython_wrapper=True)
def planar_reduced_state(MF, MI, phi, phidot, q_start, dm):
    """generic.DrakeMechanism.reduced_state compiled: (status, q, q, v, I*, N), the payload dm
    [kg] heavier than the model's (I* + dm I_m, N + dm N_m)."""
    n = MI[H_NPHI]
    status, q, it = planar_solve(MF, MI, phi, q_start)
    z = np.zeros((n, n))
    if status != OK:
        return status, q, q, np.zeros(MI[H_NV]), z, np.zeros(n)
    ok, S, LU, perm = planar_velocity_map(MF, MI, q)
    if not ok:
        return CLOSURE_SINGULAR, q, q, np.zeros(MI[H_NV]), z, np.zeros(n)
    v, s, _ = planar_acceleration(MF, MI, q, S, LU, perm, phidot)
    M, Cv = tree_dynamics(MF, MI, q, v)
    inertia = mm(S.T, mm(M, S))
    inertia = 0.5 * (inertia + inertia.T)
    bias = mv(S.T, Cv + mv(M, s))
    if dm != 0.0:
        Mm, Cm = payload_tree_dynamics(MF, MI, q, v)
        I_m = mm(S.T, mm(Mm, S))
        inertia = inertia + dm * (0.5 * (I_m + I_m.T))
        bias = bias + dm * mv(S.T, Cm + mv(Mm, s))
    return OK, q, q, v, inertia, bias


# ------------------------------------------------------------------- the kind dispatchers
@njit(cache=True)
def hint_from_q(MF, MI, q):
    """The closure's warm start from a measured plant q (y for the parallel kind, q itself)."""
    if MI[H_KIND] == KIND_PARALLEL:
        return parallel_y_from_q(MF, MI, q)
    return q.copy()


@njit(cache=True)
def home_hint(MF, MI):
    if MI[H_KIND] == KIND_PARALLEL:
        o = MI[H_F_YHOME]
        return MF[o : o + 6].copy()
    o = MI[H_F_QHOME]
    return MF[o : o + MI[H_NQ]].copy()


@njit(cache=True)
def model_step(MF, MI, phi, phidot, hint):
    """All of one step's model work (mechanism.step), for either kind."""
    if MI[H_KIND] == KIND_PARALLEL:
        return parallel_model_step(MF, MI, phi, phidot, hint)
    return planar_model_step(MF, MI, phi, phidot, hint)


@njit(cache=True)
def reduced_state(MF, MI, phi, phidot, hint, dm=0.0):
    """What the exact plant needs (mechanism.reduced_state): (status, hint', q, v, I*, N), with
    the payload dm [kg] heavier than the model's."""
    if MI[H_KIND] == KIND_PARALLEL:
        return parallel_reduced_state(MF, MI, phi, phidot, hint, dm)
    return planar_reduced_state(MF, MI, phi, phidot, hint, dm)


@njit(cache=True)
def reduced_state_warm(MF, MI, phi, phidot, q_warm, dm):
    """:func:`reduced_state` from the plant configuration ``q_warm`` (the exact plant's warm
    start), retried from the home closure when Newton fails from it (as ReducedPlant does)."""
    status, y, q, v, inertia, bias = reduced_state(MF, MI, phi, phidot, hint_from_q(MF, MI, q_warm), dm)
    if status != OK:
        status, y, q, v, inertia, bias = reduced_state(MF, MI, phi, phidot, home_hint(MF, MI), dm)
    return status, q, v, inertia, bias


@njit(cache=True)
def plant_derivative(MF, MI, x, actuation, q_warm, dm):
    """The exact plant's xdot = (phidot, I*^-1 (T - N)) at x = (phi, phidot) (Eq. 1), in one
    call; ``actuation`` in the plant's actuator order. Returns (status, xdot)."""
    n = MI[H_NPHI]
    xdot = np.zeros(2 * n)
    if not all_finite(actuation):
        return NON_FINITE, xdot
    phi = x[:n].copy()
    phidot = x[n:].copy()
    status, q, v, inertia, bias = reduced_state_warm(MF, MI, phi, phidot, q_warm, dm)
    if status != OK:
        return status, xdot
    act = MI[MI[H_I_ACT] : MI[H_I_ACT] + n]
    torque = np.empty(n)
    for i in range(n):
        torque[act[i]] = actuation[i]
    a, ok = solve_vec(inertia, torque - bias)
    if not ok:
        return CLOSURE_SINGULAR, xdot
    xdot[:n] = phidot
    xdot[n:] = a
    return OK, xdot


# ------------------------------------------------------------------------------ the laws
@njit(cache=True, no_cpython_wrapper=True)
def _lambdas(LF, m):
    return LF[0 : 2 * m]


@njit(cache=True, no_cpython_wrapper=True)
def _P(LF, m):
    k = 4 * m
    return LF[2 * m : 2 * m + k * k].reshape(k, k)


@njit(cache=True, no_cpython_wrapper=True)
def _scalar(LF, m, i):
    k = 4 * m
    return LF[2 * m + k * k + i]


@njit(cache=True, no_cpython_wrapper=True)
def _torque_limits(LF, m, n):
    """The actuators' limits in phi's order (after the law's scalars)."""
    o = 2 * m + 16 * m * m + N_LAW_SCALARS
    return LF[o : o + n]


@njit(cache=True, no_cpython_wrapper=True)
def _sensor_at(m, n):
    """Where the sensors' block starts in LF (after the torque limits)."""
    return 2 * m + 16 * m * m + N_LAW_SCALARS + n


@njit(cache=True, no_cpython_wrapper=True)
def augmented(U, Ud, desired, m):
    """(x = (eps, eps_dot)) (Eqs. 33, 35)."""
    x = np.empty(4 * m)
    for i in range(m):
        x[i] = U[i] - desired[i]
        x[m + i] = U[m + i] - desired[i]
        x[2 * m + i] = Ud[i] - desired[m + i]
        x[3 * m + i] = Ud[m + i] - desired[m + i]
    return x


@njit(cache=True, no_cpython_wrapper=True)
def stabilizing(LF, Gt, H, inertia, bias, x, desired, m):
    """(ok, T^s, sigma) (Eqs. 74, 86-87)."""
    lam = _lambdas(LF, m)
    k = 2 * m
    rhs = np.empty(k)
    for i in range(k):
        rhs[i] = (-2.0 * lam[i]) * x[k + i] + (-(lam[i] ** 2)) * x[i] - H[i]
    for i in range(m):
        rhs[i] += desired[2 * m + i]
        rhs[m + i] += desired[2 * m + i]
    sigma, ok = solve_checked_vec(Gt, rhs)
    return ok, bias + mv(inertia, sigma), sigma


@njit(cache=True, no_cpython_wrapper=True)
def robust_term(inertia, bias, Gt, P, x, sigma, form, bounds, r, m_nom, I_true, N_true, I_m, N_m):
    """laws.robust.robust_torque: (status, T^r, alpha, beta, gamma, delta, z_norm)."""
    n = inertia.shape[0]
    k = x.size // 2
    Px = mv(P, x)
    w = mv(Gt.T, Px[k:])
    beta = 0.0
    gamma = 0.0
    delta = 0.0
    alpha = 0.0
    weighted = form == 0
    L = np.zeros((n, n))
    if weighted:
        L, ok = cholesky(inertia)
        if not ok:
            return NOT_POSITIVE_DEFINITE, np.zeros(n), 0.0, 0.0, 0.0, 0.0, 0.0
    if bounds == 0:
        dI = I_true - inertia
        dN = N_true - bias
        if weighted:
            Iinv_L, ok = solve_mat(I_true, L)
            if not ok:
                return SINGULAR_JACOBIAN, np.zeros(n), 0.0, 0.0, 0.0, 0.0, 0.0
            S = mm(L.T, Iinv_L)
            alpha = gerschgorin_lower(S)
            LtIinv = Iinv_L.T
            gamma = norm2(mm(LtIinv, dI))
            delta = norm2(mv(LtIinv, dN))
        else:
            IinvdI, ok = solve_mat(I_true, dI)
            if not ok:
                return SINGULAR_JACOBIAN, np.zeros(n), 0.0, 0.0, 0.0, 0.0, 0.0
            Gamma = -0.5 * (IinvdI + IinvdI.T)
            alpha = gerschgorin_lower(np.eye(n) + Gamma)
            gamma = norm2(IinvdI)
            sd, ok = solve_vec(I_true, dN)
            delta = norm2(sd)
        if alpha > 0:
            beta = (gamma * norm2(sigma) + delta) / alpha
    else:
        if weighted:
            alpha = 1.0 / (1.0 + r)
            v = lower_solve_vec(L, mv(I_m, sigma) + N_m)
            gamma = r * m_nom * norm2(lower_solve_mat(L, I_m)) / (1.0 - r)
            delta = r * m_nom * norm2(lower_solve_vec(L, N_m)) / (1.0 - r)
            beta = r * m_nom * norm2(v) / ((1.0 - r) * alpha)
        else:
            K, ok = solve_mat(inertia, I_m)
            if not ok:
                return SINGULAR_JACOBIAN, np.zeros(n), 0.0, 0.0, 0.0, 0.0, 0.0
            kk = r * m_nom * math.sqrt(max(sym_max_eigenvalue(mm(K.T, K)), 0.0))
            if kk >= 1.0:
                return ASSUMPTION_VIOLATION, np.zeros(n), 0.0, 0.0, 0.0, 0.0, 0.0
            g = kk / (1.0 - kk)
            alpha = 1.0 - g
            gamma = g
            sd, ok = solve_vec(inertia, N_m)
            delta = r * m_nom * norm2(sd) / (1.0 - kk)
            if alpha > 0:
                beta = (gamma * norm2(sigma) + delta) / alpha
    if not alpha > 0:
        return ASSUMPTION_VIOLATION, np.zeros(n), alpha, beta, gamma, delta, 0.0
    if weighted:
        zz = alpha * beta * lower_solve_vec(L, w)
        direction = L
    else:
        zz = alpha * beta * w
        direction = inertia
    z_norm = norm2(zz)
    sat = zz if z_norm <= 1.0 else zz / z_norm
    torque = -beta * mv(direction, sat)
    return OK, torque, alpha, beta, gamma, delta, z_norm


@njit(cache=True)
def law(LF, LI, MI, Gt, U, Ud, H, inertia, bias, I_m, N_m, h_ll, desired, m_hat, radius):
    """One law evaluation: (status, torque, law diagnostics, acceleration or empty)."""
    m = MI[H_TASK]
    n = MI[H_NPHI]
    nm = MI[H_NMACRO]
    lid = LI[L_ID]
    diag = np.zeros(LI[L_NDIAG])
    none = np.zeros(0)
    if lid == LAW_STABILIZING:
        x = augmented(U, Ud, desired, m)
        ok, T, sigma = stabilizing(LF, Gt, H, inertia, bias, x, desired, m)
        return (OK if ok else SINGULAR_JACOBIAN), T, diag, none
    if lid == LAW_ROBUST:
        x = augmented(U, Ud, desired, m)
        ok, T_s, sigma = stabilizing(LF, Gt, H, inertia, bias, x, desired, m)
        if not ok:
            return SINGULAR_JACOBIAN, T_s, diag, none
        dm = _scalar(LF, m, 2)
        I_true = inertia + dm * I_m
        N_true = bias + dm * N_m
        status, T_r, alpha, beta, gamma, delta, z_norm = robust_term(
            inertia, bias, Gt, _P(LF, m), x, sigma, LI[L_FORM], LI[L_BOUNDS], _scalar(LF, m, 0),
            _scalar(LF, m, 1), I_true, N_true, I_m, N_m,
        )
        diag[:n] = T_r
        diag[n], diag[n + 1], diag[n + 2], diag[n + 3], diag[n + 4] = alpha, beta, gamma, delta, z_norm
        return status, T_s + T_r, diag, none
    if lid == LAW_ADAPTIVE:
        if not (math.isfinite(m_hat) and m_hat > 0 and math.isfinite(radius) and radius >= 0):
            return BAD_ESTIMATE, np.zeros(n), diag, none
        dm = m_hat - _scalar(LF, m, 1)
        I_hat = inertia + dm * I_m
        N_hat = bias + dm * N_m
        x = augmented(U, Ud, desired, m)
        ok, T_s, sigma = stabilizing(LF, Gt, H, I_hat, N_hat, x, desired, m)
        if not ok:
            return SINGULAR_JACOBIAN, T_s, diag, none
        r = min(max(radius / m_hat, 1e-12), 1.0 - 1e-9)
        status, T_r, alpha, beta, gamma, delta, z_norm = robust_term(
            I_hat, N_hat, Gt, _P(LF, m), x, sigma, 0, 1, r, m_hat, I_hat, N_hat, I_m, N_m
        )
        torque = T_s + T_r
        diag[:n] = T_r
        diag[n], diag[n + 1], diag[n + 2], diag[n + 3], diag[n + 4] = m_hat, radius, alpha, beta, z_norm
        acc, ok = solve_vec(I_hat, torque - N_hat)
        return status, torque, diag, acc
    lam_e = _scalar(LF, m, 3)
    lam_v = _scalar(LF, m, 4)
    G = np.ascontiguousarray(Gt[:m])
    e = U[:m] - desired[:m]
    e_dot = Ud[:m] - desired[m : 2 * m]
    eta = desired[2 * m : 3 * m] - 2.0 * lam_e * e_dot - lam_e**2 * e
    if lid == LAW_RESOLVED:
        rhs = eta - H[:m]
        sol, ok = solve_checked_vec(mm(G, G.T), rhs)
        xi = mv(G.T, sol)
        return (OK if ok else SINGULAR_JACOBIAN), mv(inertia, xi) + bias, diag, none
    if lid == LAW_MINTORQUE:
        Iinv, ok0 = solve_mat(inertia, np.eye(n))
        A = mm(G, Iinv)
        rhs = eta - H[:m] + mv(A, bias)
        sol, ok = solve_checked_vec(mm(A, A.T), rhs)
        return (OK if (ok and ok0) else SINGULAR_JACOBIAN), mv(A.T, sol), diag, none
    # LAW_DECOMPOSITION (Propositions 3-4)
    G_l = np.ascontiguousarray(G[:, :nm])
    G_s = np.ascontiguousarray(G[:, nm:])
    Gh_l = np.ascontiguousarray(Gt[m:, :nm])
    eb = U[m:] - desired[:m]
    eb_dot = Ud[m:] - desired[m : 2 * m]
    u_dd_d = desired[2 * m : 3 * m]
    b = 2.0 * u_dd_d - 2.0 * lam_v * eb_dot - lam_v**2 * eb - h_ll
    Gl_inv, ok1 = solve_checked_mat(G_l, np.eye(m))
    Mm = mm(Gh_l, Gl_inv)
    u_hat_dd, ok2 = solve_checked_vec(np.eye(m) + Mm, mv(Mm, b) + H[m:])
    xi_l, ok3 = solve_checked_vec(G_l, b - u_hat_dd)
    eta_s = -2.0 * lam_e * e_dot - lam_e**2 * e
    xi_s, ok4 = solve_checked_vec(G_s, eta_s - (H[:m] - h_ll))
    xi = np.concatenate((xi_l, xi_s))
    ok = ok1 and ok2 and ok3 and ok4
    return (OK if ok else SINGULAR_JACOBIAN), mv(inertia, xi) + bias, diag, none


# ------------------------------------------------------------------------------ estimator
@njit(cache=True, no_cpython_wrapper=True)
def estimator_sample(MF, MI, LF, mem, phi, phidot, y_hint):
    """control.estimation.estimator_sample: (status, new memory (torque slot kept), m_hat, radius).

    Memory: [seen, phi_prev (n), phidot_prev (n), torque_prev (n), S, R, E, n_eff, change]."""
    n = MI[H_NPHI]
    m = MI[H_TASK]
    lam = _scalar(LF, m, 6)
    min_exc = _scalar(LF, m, 7)
    conf = _scalar(LF, m, 8)
    floor = _scalar(LF, m, 9)
    m_low, m_high = _scalar(LF, m, 10), _scalar(LF, m, 11)
    declared = _scalar(LF, m, 12)
    h = _scalar(LF, m, 13)
    m_nom = _scalar(LF, m, 1)
    new = mem.copy()
    S, R, E, n_eff, change = mem[1 + 3 * n], mem[2 + 3 * n], mem[3 + 3 * n], mem[4 + 3 * n], mem[5 + 3 * n]
    c, threshold = _scalar(LF, m, 14), _scalar(LF, m, 15)
    m_hat, radius = m_nom, declared
    if mem[0] > 0.5:
        phi_p = mem[1 : 1 + n]
        phidot_p = mem[1 + n : 1 + 2 * n]
        torque_p = mem[1 + 2 * n : 1 + 3 * n]
        a = (phidot - phidot_p) / h
        phi_mid = 0.5 * (phi + phi_p)
        phidot_mid = 0.5 * (phidot + phidot_p)
        status, y, q, v, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll = model_step(MF, MI, phi_mid, phidot_mid, y_hint)
        if status != OK:
            return status, new, m_hat, radius
        L, ok = cholesky(inertia)
        if not ok:
            return NOT_POSITIVE_DEFINITE, new, m_hat, radius
        phi_w = lower_solve_vec(L, mv(I_m, a) + N_m)
        y_w = lower_solve_vec(L, torque_p - mv(inertia, a) - bias)
        S = lam * S + dot(phi_w, phi_w)
        R = lam * R + dot(phi_w, y_w)
        n_eff = lam * n_eff + 1.0
        if S >= min_exc:
            dm = R / S
            res = y_w - dm * phi_w
            residual = dot(res, res)
            if E > 0.0 and n_eff * (1.0 - c) >= 1.0:
                change = c * change + (1.0 - c) * (residual * n_eff / E)
                if change > threshold:
                    S, R, E, n_eff = dot(phi_w, phi_w), dot(phi_w, y_w), 0.0, 1.0
                    dm = R / S
                    res = y_w - dm * phi_w
                    residual = dot(res, res)
                    change = 0.0
            E = lam * E + residual
            m_hat = min(max(m_nom + dm, m_low), m_high)
            stderr = math.sqrt(E / (S * max(n_eff, 1.0) * n))
            radius = conf * stderr + floor
            radius = min(radius, declared)
    new[0] = 1.0
    new[1 : 1 + n] = phi
    new[1 + n : 1 + 2 * n] = phidot
    new[1 + 3 * n], new[2 + 3 * n], new[3 + 3 * n], new[4 + 3 * n], new[5 + 3 * n] = S, R, E, n_eff, change
    return OK, new, m_hat, radius


# ------------------------------------------------------------------------------- observer
@njit(cache=True, no_cpython_wrapper=True)
def observer_sample(MF, MI, LF, mem, so, phi_m, y_hint):
    """control.observer.observe: (status, phi_hat, phidot_hat, dm_hat, P_mm, the new sensor block).

    Block at mem[so:]: [seen, phi (n), phidot (n), dm, P ((2n+1)^2), torque (n)]."""
    n = MI[H_NPHI]
    m = MI[H_TASK]
    N = 2 * n + 1
    o = _sensor_at(m, n)
    h = LF[o + 2]
    R, q, v0, prior_mm, dm_bound, drift = LF[o + 3], LF[o + 4], LF[o + 5], LF[o + 6], LF[o + 7], LF[o + 8]
    size = 2 + 3 * n + N * N
    new = mem[so : so + size].copy()
    at_P = 2 + 2 * n
    at_T = at_P + N * N
    if mem[so] < 0.5:
        for i in range(N * N):
            new[at_P + i] = 0.0
        for i in range(n):
            new[at_P + i * N + i] = R
            new[at_P + (n + i) * N + n + i] = v0
            new[1 + i] = phi_m[i]
            new[1 + n + i] = 0.0
        new[at_P + 2 * n * N + 2 * n] = prior_mm
        new[0] = 1.0
        new[1 + 2 * n] = 0.0
        return OK, phi_m.copy(), np.zeros(n), 0.0, prior_mm, new
    phi = mem[so + 1 : so + 1 + n].copy()
    phidot = mem[so + 1 + n : so + 1 + 2 * n].copy()
    dm = mem[so + 1 + 2 * n]
    P = mem[so + at_P : so + at_T].copy().reshape((N, N))
    torque = mem[so + at_T : so + at_T + n]
    dmc = min(max(dm, -dm_bound), dm_bound)
    status, y, qq, v, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll = model_step(MF, MI, phi, phidot, y_hint)
    if status != OK:
        return status, phi, phidot, dm, 0.0, new
    LU, perm, ok = lu_factor(inertia + dmc * I_m)
    if not ok:
        return NOT_POSITIVE_DEFINITE, phi, phidot, dm, 0.0, new
    a = lu_solve_vec(LU, perm, torque - bias - dmc * N_m)
    g = lu_solve_vec(LU, perm, mv(I_m, a) + N_m)
    x = np.empty(N)
    for i in range(n):
        x[i] = phi[i] + h * phidot[i] + (0.5 * h * h) * a[i]
        x[n + i] = phidot[i] + h * a[i]
    x[2 * n] = dm
    F = np.eye(N)
    for i in range(n):
        F[i, n + i] = h
        F[i, 2 * n] = (0.5 * h * h) * -g[i]
        F[n + i, 2 * n] = h * -g[i]
    P = mm(mm(F, P), F.T.copy())
    for i in range(n):
        P[i, i] += q * h**3 / 3.0
        P[i, n + i] += q * h * h / 2.0
        P[n + i, i] += q * h * h / 2.0
        P[n + i, n + i] += q * h
    P[2 * n, 2 * n] += drift * h
    r = phi_m - x[:n]
    S = P[:n, :n].copy()
    for i in range(n):
        S[i, i] += R
    L, ok = cholesky(S)
    if not ok:
        return NOT_POSITIVE_DEFINITE, phi, phidot, dm, 0.0, new
    K = upper_solve_mat(L, lower_solve_mat(L, P[:n, :].copy())).T.copy()
    x = x + mv(K, r)
    A = np.eye(N)
    for i in range(N):
        for j in range(n):
            A[i, j] -= K[i, j]
    P = mm(mm(A, P), A.T.copy()) + R * mm(K, K.T.copy())
    for i in range(2 * n + 1):
        new[1 + i] = x[i]
    new[at_P:at_T] = P.ravel()
    return OK, x[:n].copy(), x[n : 2 * n].copy(), x[2 * n], P[2 * n, 2 * n], new


# ----------------------------------------------------------------------- one control period
@njit(cache=True, no_cpython_wrapper=True)
def measure(LF, LI, MI, mem, phi, phidot, noise):
    """The encoders: (phi_m, phidot_m, sensor memory) (control.sensors.measure, the reference).

    phi_m = the angles plus noise, quantized to the encoder's count; phidot_m the plant's
    velocity, the first or second-order backward difference of phi_m, or the first difference
    low-passed (v = a v + (1 - a) difference). Memory [seen, phi_prev, phi_prev2, velocity]."""
    n = MI[H_NPHI]
    m = MI[H_TASK]
    o = _sensor_at(m, n)
    quantum, a, h = LF[o], LF[o + 1], LF[o + 2]
    so = LI[L_SENSOR_AT]
    phi_m = phi + noise
    if quantum > 0.0:
        for i in range(n):
            phi_m[i] = np.round(phi_m[i] / quantum) * quantum
    mode = LI[L_SENSOR]
    seen = mem[so]
    prev = mem[so + 1 : so + 1 + n]
    prev2 = mem[so + 1 + n : so + 1 + 2 * n]
    velocity = mem[so + 1 + 2 * n : so + 1 + 3 * n]
    if mode == SENSOR_TRUE_VELOCITY:
        phidot_m = phidot.copy()
    elif seen < 0.5:
        phidot_m = np.zeros(n)
    else:
        diff = (phi_m - prev) / h
        if mode == SENSOR_DIFFERENCE or (mode == SENSOR_DIFFERENCE2 and seen < 1.5):
            phidot_m = diff
        elif mode == SENSOR_DIFFERENCE2:
            phidot_m = (3.0 * phi_m - 4.0 * prev + prev2) / (2.0 * h)
        else:
            phidot_m = a * velocity + (1.0 - a) * diff
    sensor = np.empty(1 + 3 * n)
    sensor[0] = min(seen + 1.0, 2.0)
    sensor[1 : 1 + n] = phi_m
    sensor[1 + n : 1 + 2 * n] = prev
    sensor[1 + 2 * n :] = phidot_m
    return phi_m, phidot_m, sensor


@njit(cache=True)
def control_period(MF, MI, LF, LI, t, xs, desired, ahead, mem, noise):
    """Everything of one control period in one call (MamiController.compute, with the
    encoders when on, the payload estimator when the law has one, and the hold compensation
    when on); ``noise``: the encoders' noise sample (n) [rad].

    Returns (status, actuation (plant order), diagnostics, new memory)."""
    n = MI[H_NPHI]
    m = MI[H_TASK]
    nq = MI[H_NQ]
    ndiag = 6 * m + n + 1 + LI[L_NDIAG]
    diag = np.zeros(ndiag)
    act = np.zeros(n)
    if not (all_finite(xs) and all_finite(desired) and all_finite(noise)):
        return NON_FINITE, act, diag, mem
    phi = np.empty(n)
    phidot = np.empty(n)
    for i in range(n):
        phi[i] = xs[MI[MI[H_I_PHIX] + i]]
        phidot[i] = xs[MI[MI[H_I_PHIDOTX] + i]]
    q_meas = xs[:nq].copy()  # a copy: the measured angles go in below, not into the caller's state
    sensor = np.zeros(0)
    observed_dm, observed_Pmm = 0.0, 0.0
    if LI[L_SENSOR] == SENSOR_OBSERVER:
        o = _sensor_at(m, n)
        quantum = LF[o]
        phi_m = phi + noise
        if quantum > 0.0:
            for i in range(n):
                phi_m[i] = np.round(phi_m[i] / quantum) * quantum
        status, phi, phidot, observed_dm, observed_Pmm, sensor = observer_sample(
            MF, MI, LF, mem, LI[L_SENSOR_AT], phi_m, hint_from_q(MF, MI, q_meas))
        if status != OK:
            return status, act, diag, mem
    elif LI[L_SENSOR] > 0:
        phi, phidot, sensor = measure(LF, LI, MI, mem, phi, phidot, noise)
    if LI[L_SENSOR] > 0:
        for i in range(n):
            q_meas[MI[MI[H_I_PHIX] + i]] = phi[i]  # the measured angles; passive ones warm-start
    y_hint = hint_from_q(MF, MI, q_meas)
    m_hat, radius = 0.0, 0.0
    new_mem = mem.copy()
    if LI[L_ESTIMATOR] == 1 and LI[L_SENSOR] == SENSOR_OBSERVER:
        # The observer's payload estimate (SampledMamiController._observer_estimate).
        m_nom = _scalar(LF, m, 1)
        m_hat = min(max(m_nom + observed_dm, _scalar(LF, m, 10)), _scalar(LF, m, 11))
        radius = _scalar(LF, m, 8) * math.sqrt(max(observed_Pmm, 0.0)) + _scalar(LF, m, 9)
        radius = min(radius, _scalar(LF, m, 12))
    elif LI[L_ESTIMATOR] == 1:
        status, new_mem, m_hat, radius = estimator_sample(MF, MI, LF, mem, phi, phidot, y_hint)
        if status != OK:
            return status, act, diag, mem
    if LI[L_SENSOR] > 0:
        so = LI[L_SENSOR_AT]
        new_mem[so : so + sensor.size] = sensor
    status, y, q, v, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll = model_step(MF, MI, phi, phidot, y_hint)
    if status != OK:
        return status, act, diag, mem
    x = augmented(U, Ud, desired, m)
    P = _P(LF, m)
    V = 0.5 * dot(x, mv(P, x))
    status, torque, ldiag, acc = law(LF, LI, MI, Gt, U, Ud, H, inertia, bias, I_m, N_m, h_ll, desired, m_hat, radius)
    if status != OK:
        return status, act, diag, mem
    if LI[L_HOLD] == 1:
        if not all_finite(ahead):
            return NON_FINITE, act, diag, mem
        tau = _scalar(LF, m, 5)
        if acc.size == 0:
            acc, ok = solve_vec(inertia, torque - bias)
        phi_m = phi + tau * phidot + (0.5 * tau * tau) * acc
        phidot_m = phidot + tau * acc
        status, y2, q2, v2, U2, Gt2, Ud2, H2, I2, N2, Im2, Nm2, hll2 = model_step(MF, MI, phi_m, phidot_m, y)
        if status != OK:
            return status, act, diag, mem
        status, torque, ldiag, acc = law(LF, LI, MI, Gt2, U2, Ud2, H2, I2, N2, Im2, Nm2, hll2, ahead, m_hat, radius)
        if status != OK:
            return status, act, diag, mem
    # diagnostics: torque, u, u_hat, eps, eps_dot, V, the law's own
    diag[:n] = torque
    diag[n : n + m] = U[:m]
    diag[n + m : n + 2 * m] = U[m:]
    diag[n + 2 * m : n + 6 * m] = x
    diag[n + 6 * m] = V
    diag[n + 6 * m + 1 :] = ldiag
    amap = MI[MI[H_I_ACT] : MI[H_I_ACT] + n]
    for i in range(n):
        act[i] = torque[amap[i]]
    limits = _torque_limits(LF, m, n)
    if LI[L_ESTIMATOR] == 1:
        # Anti-windup: the estimator regresses on the torque the plant receives.
        for i in range(n):
            new_mem[1 + 2 * n + i] = min(max(torque[i], -limits[i]), limits[i])
    if LI[L_SENSOR] == SENSOR_OBSERVER:
        # The observer's next prediction's torque: what the plant receives.
        at = LI[L_SENSOR_AT] + 2 + 2 * n + (2 * n + 1) * (2 * n + 1)
        for i in range(n):
            new_mem[at + i] = min(max(torque[i], -limits[i]), limits[i])
    return OK, act, diag, new_mem


@njit(cache=True)
def control_period_into(MF, MI, LF, LI, t, xs, desired, ahead, noise, actuation, diagnostics, memory):
    """:func:`control_period` writing into the given arrays (the controller's discrete state,
    so a period costs no copy in Python); ``memory`` is read, then overwritten. Nothing is
    written when the status is not OK."""
    status, act, diag, mem = control_period(MF, MI, LF, LI, t, xs, desired, ahead, memory.copy(), noise)
    if status == OK:
        actuation[:] = act
        diagnostics[:] = diag
        memory[:] = mem
    return status
