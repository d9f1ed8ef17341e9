"""An invariant-ellipsoid certificate of the sampled error channel, by SDP, verified exactly.

For xi_(k+1) = Phi xi_k + Gamma w_k (the plate channel of :mod:`.channel`, both axes: 4
states, 2 inputs) and a rate a in (0, 1), the linear matrix inequality

    M(P) = [[Phi^T P Phi - (1 - a) P,  Phi^T P Gamma],
            [Gamma^T P Phi,           Gamma^T P Gamma - a I]]  <=  -margin I        (LMI 1)

gives, for V_k = xi_k^T P xi_k, V_(k+1) <= (1 - a) V_k + a ||w_k||^2 (multiply LMI 1 by
(xi_k, w_k) on both sides). With

    [[P, C^T], [C, gamma I]] >= 0                                                    (LMI 2)

(C picks e_xy), ||e_xy,k||^2 <= gamma V_k (Schur complement: C P^-1 C^T <= gamma I). So for
||w_k|| <= W the ellipsoid {V <= W^2} is invariant and ||e_xy|| <= sqrt(gamma) W: a
peak-to-peak certificate, and with a time-varying bound W_k the recursion on V_k gives a
time-varying envelope. P is free (4x4 symmetric); for each a the SDP minimizes gamma, and a
golden-section search over log a picks the best. The solver is Clarabel (pydrake's pip
wheel; its default tolerances, 1e-8 on the duality gap and feasibility).

A solver's "success" is not a proof. :func:`verify_ellipsoid` checks a returned (P, gamma, a):
the eigenvalues of -M and of LMI 2 with a margin in floating point, then the same inequalities
in exact rational arithmetic on the float values of Phi, Gamma, P, gamma and a (an LDL^T
factorization in :class:`fractions.Fraction` whose pivots must all be positive). A certificate
that fails is refused (:class:`CertificateRefused`). The float Phi, Gamma differ from the exact
matrix exponential by ~1e-16 relative, far inside the margin (1e-9 of ||P||).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import asdict, dataclass
from fractions import Fraction
from pathlib import Path

import numpy as np

__all__ = [
    "CachedCertificateRefused",
    "CertificateRefused",
    "EllipsoidCertificate",
    "best_ellipsoid",
    "cache_dir",
    "exact_positive_definite",
    "solve_ellipsoid",
    "verify_ellipsoid",
]

SOLVER_NAME = "Clarabel"
LMI_MARGIN = 1e-4
"""-M(P) >= LMI_MARGIN * trace(P) I is asked of the solver and checked; it makes the
inequality strict, so the exact check is not at the mercy of the solver's last digit."""
GOLDEN_ITERATIONS = 24
"""Golden-section steps over log a in [log 1e-6, log 0.5]: the bracket (13 wide) shrinks by 0.618^24 ~ 1e-5,
to 1e-4 in log a; the gain is flat there (it changes by < 1e-6 relative)."""


class CertificateRefused(RuntimeError):
    """An SDP solution failed independent verification (the message says which check)."""


class CachedCertificateRefused(UserWarning):
    """A cached certificate file failed its re-verification on load: it is not used, and the
    certificate is computed afresh (and the file rewritten)."""


def refuse_cached(path: Path, why: str) -> None:
    """Warns that the cache file ``path`` was refused (:class:`CachedCertificateRefused`)."""
    import warnings

    warnings.warn(f"{path}: cached certificate refused ({why}); computed afresh", CachedCertificateRefused,
                  stacklevel=3)


@dataclass(frozen=True)
class EllipsoidCertificate:
    """A verified invariant-ellipsoid certificate: V_(k+1) <= (1 - a) V_k + a ||w_k||^2 and
    ||e_xy||^2 <= gamma V. ``gain`` = sqrt(gamma): the peak of ||e_xy|| per unit of sup ||w||."""

    P: tuple[tuple[float, ...], ...]
    gamma: float
    a: float
    gain: float
    solver: str
    verified_exactly: bool
    min_eig_margin: float

    def P_array(self) -> np.ndarray:
        return np.array(self.P, dtype=float)

    def envelope(self, xi0: np.ndarray, w_bound: np.ndarray) -> np.ndarray:
        """sqrt(gamma V_k), V_0 = xi0^T P xi0, V_(k+1) = (1 - a) V_k + a W_k^2: k = 0..n."""
        w = np.asarray(w_bound, dtype=float)
        v = np.empty(w.size + 1)
        v[0] = float(xi0 @ self.P_array() @ xi0)
        for k in range(w.size):
            v[k + 1] = (1.0 - self.a) * v[k] + self.a * w[k] * w[k]
        return np.sqrt(self.gamma * v) * (1.0 + 1e-12)


def _lmi(phi, gamma_in, P, a):
    n, m = gamma_in.shape
    top = np.hstack([phi.T @ P @ phi - (1.0 - a) * P, phi.T @ P @ gamma_in])
    bot = np.hstack([gamma_in.T @ P @ phi, gamma_in.T @ P @ gamma_in - a * np.eye(m)])
    return np.vstack([top, bot])


def _input_scale(gamma_in) -> float:
    """2^k ~ 1 / ||Gamma||: the input scaling under which the SDP is solved and checked."""
    return 2.0 ** round(math.log2(1.0 / float(np.linalg.norm(np.asarray(gamma_in, dtype=float), 2))))


def _lmi_scale(phi, a: float) -> float:
    """A positive factor for LMI 1 (an equivalent inequality): M is O(a ||Phi - I||) while its
    data are O(1), and Clarabel's tolerances are relative to the data, so unscaled it returns
    points that violate LMI 1 by 1e-3 of ||P|| (measured); scaled, by < 1e-13 of it."""
    return 2.0 ** round(math.log2(1.0 / (a * float(np.linalg.norm(np.asarray(phi) - np.eye(len(phi)), 2)))))


def solve_ellipsoid(phi: np.ndarray, gamma_in: np.ndarray, C: np.ndarray, a: float):
    """min gamma s.t. LMI 1 (rate a) and LMI 2, P = P^T: (P, gamma) or None if infeasible."""
    from pydrake.solvers import ClarabelSolver, MathematicalProgram

    n, m = gamma_in.shape
    p = C.shape[0]
    # Scale: the channel's inputs act through Gamma ~ h^2; scaling P by s leaves both LMIs'
    # structure and gamma / s invariant. Normalize so that Gamma^T P Gamma ~ a.
    prog = MathematicalProgram()
    P = prog.NewSymmetricContinuousVariables(n, "P")
    g = prog.NewContinuousVariables(1, "gamma")[0]
    tr = sum(P[i, i] for i in range(n))

    def margin_eye(k):
        out = np.zeros((k, k), dtype=object)
        for i in range(k):
            out[i, i] = LMI_MARGIN * tr
        return out

    # numpy's object-array arithmetic on Drake expressions warns "invalid value" for its float
    # fast path; the symbolic results are exact.
    with np.errstate(invalid="ignore"):
        M = _lmi(phi, gamma_in, P, a) * _lmi_scale(phi, a)
        prog.AddPositiveSemidefiniteConstraint(-M - margin_eye(n + m))
        prog.AddPositiveSemidefiniteConstraint(
            np.block([[P, C.T.astype(object)], [C.astype(object), g * np.eye(p)]]))
        prog.AddPositiveSemidefiniteConstraint(P - margin_eye(n))
    prog.AddLinearCost(g)
    result = ClarabelSolver().Solve(prog)
    if not result.is_success():
        return None
    Pv = result.GetSolution(P)
    return (Pv + Pv.T) / 2.0, float(result.GetSolution(g))


def _ldl_pivots(A: list[list[Fraction]]) -> list[Fraction]:
    """Pivots of the LDL^T factorization of a symmetric rational matrix (no pivoting); the
    matrix is positive definite iff all are positive (Sylvester). Stops at the first pivot
    <= 0 and returns the pivots so far (that last one non-positive)."""
    n = len(A)
    a = [row[:] for row in A]
    pivots = []
    for k in range(n):
        d = a[k][k]
        pivots.append(d)
        if d <= 0:
            return pivots
        for i in range(k + 1, n):
            f = a[i][k] / d
            if f == 0:
                continue
            for j in range(k + 1, i + 1):
                a[i][j] -= f * a[k][j]
                a[j][i] = a[i][j]
    return pivots


def exact_positive_definite(A: np.ndarray) -> bool:
    """Whether the symmetric matrix with exactly these float entries is positive definite,
    decided in rational arithmetic (LDL^T pivots, :class:`fractions.Fraction`)."""
    A = np.asarray(A, dtype=float)
    if not np.array_equal(A, A.T):
        raise ValueError("exact_positive_definite needs an exactly symmetric matrix")
    F = [[Fraction(float(v)) for v in row] for row in A]
    return all(p > 0 for p in _ldl_pivots(F))


def _fr(x) -> list[list[Fraction]]:
    return [[Fraction(float(v)) for v in row] for row in np.atleast_2d(np.asarray(x, dtype=float))]


def _mm(A, B):
    return [[sum((A[i][k] * B[k][j] for k in range(len(B))), Fraction(0)) for j in range(len(B[0]))]
            for i in range(len(A))]


def _tr(A):
    return [list(r) for r in zip(*A, strict=True)]


def verify_ellipsoid(phi, gamma_in, C, P, gamma: float, a: float) -> float:
    """Checks (P, gamma, a) against LMI 1 and LMI 2; returns the smallest eigenvalue margin.

    1. Floating point: lambda_max(c M(P)) <= -LMI_MARGIN/2 trace(P) (c > 0 the solver's scale
       of LMI 1, a power of two), lambda_min(P) > 0 and lambda_min of LMI 2 >= -1e-12 gamma.
    2. Exact: with F = the rational values of the floats, -c M(P) - (LMI_MARGIN/4) trace(P) I and
       [[P, C^T], [C, gamma' I]] (gamma' = gamma (1 + 1e-9), the slack the float check allowed)
       are positive definite by LDL^T pivots.

    Raises:
        CertificateRefused: naming the failed check and its number.
    """
    # The check runs on the input scaled by s (a power of two, so exactly): w = s u, P -> P / s^2,
    # gamma -> gamma s^2; the inequalities are the same, and the margin is then relative to the
    # scale the solver worked in.
    sc = _input_scale(gamma_in)
    gamma_in = np.asarray(gamma_in, dtype=float) * sc
    P = np.asarray(P, dtype=float) / (sc * sc)
    gamma = gamma * sc * sc
    P = (P + P.T) / 2.0
    n, m = np.asarray(gamma_in).shape
    p = C.shape[0]
    trace = float(np.trace(P))
    scale = _lmi_scale(phi, a)
    M = _lmi(phi, gamma_in, P, a) * scale
    eig_m = float(np.max(np.linalg.eigvalsh((M + M.T) / 2.0)))
    eig_p = float(np.min(np.linalg.eigvalsh(P)))
    if not (eig_p > 0 and eig_m <= -0.5 * LMI_MARGIN * trace):
        raise CertificateRefused(
            f"LMI 1 fails in floating point: lambda_max(M) = {eig_m:.3g} (needs <= {-0.5 * LMI_MARGIN * trace:.3g}), "
            f"lambda_min(P) = {eig_p:.3g}"
        )
    gamma_v = gamma * (1.0 + 1e-9)
    S = np.block([[P, C.T], [C, gamma_v * np.eye(p)]])
    eig_s = float(np.min(np.linalg.eigvalsh(S)))
    if not eig_s >= -1e-12 * gamma_v:
        raise CertificateRefused(f"LMI 2 fails in floating point: lambda_min = {eig_s:.3g}")
    # Exact: -M - margin/4 trace I > 0 with M assembled in rationals from the float data.
    Fphi, Fg, FP = _fr(phi), _fr(gamma_in), _fr(P)
    Fa = Fraction(float(a))
    Fscale = Fraction(scale)
    PhiTPPhi = _mm(_mm(_tr(Fphi), FP), Fphi)
    PhiTPG = _mm(_mm(_tr(Fphi), FP), Fg)
    GTPG = _mm(_mm(_tr(Fg), FP), Fg)
    Ftrace = sum((FP[i][i] for i in range(n)), Fraction(0))
    eps = Fraction(LMI_MARGIN) / 4 * Ftrace
    size = n + m
    negM = [[Fraction(0)] * size for _ in range(size)]
    for i in range(size):
        for j in range(size):
            if i < n and j < n:
                v = PhiTPPhi[i][j] - (1 - Fa) * FP[i][j]
            elif i < n:
                v = PhiTPG[i][j - n]
            elif j < n:
                v = PhiTPG[j][i - n]
            else:
                v = GTPG[i - n][j - n] - (Fa if i == j else 0)
            negM[i][j] = -v * Fscale - (eps if i == j else 0)
    piv = _ldl_pivots(negM)
    if not all(q > 0 for q in piv) or len(piv) < size:
        raise CertificateRefused(f"LMI 1 fails in exact arithmetic: LDL^T pivot {len(piv)} = {float(piv[-1]):.3g}")
    FS = [[Fraction(0)] * (n + p) for _ in range(n + p)]
    FC = _fr(C)
    Fgam = Fraction(float(gamma_v))
    for i in range(n + p):
        for j in range(n + p):
            if i < n and j < n:
                FS[i][j] = FP[i][j]
            elif i < n:
                FS[i][j] = FC[j - n][i]
            elif j < n:
                FS[i][j] = FC[i - n][j]
            else:
                FS[i][j] = Fgam if i == j else Fraction(0)
    piv = _ldl_pivots(FS)
    if not all(q > 0 for q in piv) or len(piv) < n + p:
        raise CertificateRefused(f"LMI 2 fails in exact arithmetic: LDL^T pivot {len(piv)} = {float(piv[-1]):.3g}")
    return -eig_m / trace


def cache_dir() -> Path:
    """Where certificates are cached: $MAMI_CERTIFICATE_CACHE, else ~/.cache/mami-drake/certificates."""
    env = os.environ.get("MAMI_CERTIFICATE_CACHE")
    return Path(env) if env else Path.home() / ".cache" / "mami-drake" / "certificates"


def store_certificate(path: Path, cert) -> None:
    """Writes a verified certificate (a dataclass) to the cache file ``path``, atomically (a
    reader never sees a half-written file)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(asdict(cert)))
    tmp.replace(path)


def _key(phi, gamma_in, C) -> str:
    payload = json.dumps(
        {"phi": np.asarray(phi).tolist(), "gamma": np.asarray(gamma_in).tolist(), "C": np.asarray(C).tolist(),
         "solver": SOLVER_NAME, "margin": LMI_MARGIN, "iterations": GOLDEN_ITERATIONS, "version": 1},
        sort_keys=True,
    )
    return hashlib.sha256(payload.encode()).hexdigest()[:32]


def _load_ellipsoid(path: Path, phi, gamma_in, C) -> EllipsoidCertificate | None:
    """The cached certificate of ``path``, re-verified against (Phi, Gamma, C) as when it was
    computed (:func:`verify_ellipsoid`, float and exact; gain = sqrt(gamma)); None (with a
    :class:`CachedCertificateRefused` warning) when the file is unreadable or fails."""
    try:
        d = json.loads(path.read_text())
        d["P"] = tuple(tuple(float(v) for v in r) for r in d["P"])
        cert = EllipsoidCertificate(**d)
        verify_ellipsoid(phi, gamma_in, C, cert.P_array(), cert.gamma, cert.a)
        if not (cert.gain == math.sqrt(cert.gamma) and cert.solver == SOLVER_NAME and cert.verified_exactly):
            raise CertificateRefused(f"its gain {cert.gain!r} is not sqrt(gamma) = {math.sqrt(cert.gamma)!r}")
    except (OSError, ValueError, TypeError, KeyError, CertificateRefused) as exc:
        refuse_cached(path, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        return None
    return cert


def best_ellipsoid(phi: np.ndarray, gamma_in: np.ndarray, C: np.ndarray, *, use_cache: bool = True
                   ) -> EllipsoidCertificate:
    """The verified ellipsoid with the smallest gain sqrt(gamma) over the rate a (golden section).

    Cached on disk (:func:`cache_dir`) under a hash of (Phi, Gamma, C, solver, margin), and
    re-verified when read back (a file that fails is refused and recomputed).

    Raises:
        CertificateRefused: no rate gave a solution that passed :func:`verify_ellipsoid`.
    """
    phi = np.asarray(phi, dtype=float)
    gamma_in = np.asarray(gamma_in, dtype=float)
    C = np.asarray(C, dtype=float)
    path = cache_dir() / f"ellipsoid-{_key(phi, gamma_in, C)}.json"
    if use_cache and path.is_file():
        cert = _load_ellipsoid(path, phi, gamma_in, C)
        if cert is not None:
            return cert
    # Normalize the input so that the SDP is well scaled: w = s u, s ~ 1 / ||Gamma|| a power of
    # two, so that Gamma s and P s^2 are exact in floating point and the scaled certificate
    # verified below is exactly the unscaled one.
    s = _input_scale(gamma_in)
    gs = gamma_in * s

    def value(log_a: float):
        # A rate whose solution fails verification counts as infeasible: the search only ever
        # keeps verified points.
        sol = solve_ellipsoid(phi, gs, C, math.exp(log_a))
        if sol is None:
            return math.inf, None
        # gamma from P itself (LMI 2 is C P^-1 C^T <= gamma I): the solver's value may sit
        # a tolerance below it.
        Pv = sol[0]
        sol = (Pv, float(np.max(np.linalg.eigvalsh(C @ np.linalg.solve(Pv, C.T)))) * (1.0 + 1e-8))
        try:
            margin = verify_ellipsoid(phi, gamma_in, C, sol[0] * s * s, sol[1] / (s * s), math.exp(log_a))
        except CertificateRefused:
            return math.inf, None
        return sol[1], (*sol, margin)

    lo, hi = math.log(1e-6), math.log(0.5)
    r = (math.sqrt(5.0) - 1.0) / 2.0
    x1, x2 = hi - r * (hi - lo), lo + r * (hi - lo)
    f1, s1 = value(x1)
    f2, s2 = value(x2)
    best = min([(f1, x1, s1), (f2, x2, s2)], key=lambda v: v[0])
    for _ in range(GOLDEN_ITERATIONS):
        if f1 <= f2:
            hi, x2, f2, s2 = x2, x1, f1, s1
            x1 = hi - r * (hi - lo)
            f1, s1 = value(x1)
        else:
            lo, x1, f1, s1 = x1, x2, f2, s2
            x2 = lo + r * (hi - lo)
            f2, s2 = value(x2)
        for f, x, sol in ((f1, x1, s1), (f2, x2, s2)):
            if f < best[0]:
                best = (f, x, sol)
    if best[2] is None:
        raise CertificateRefused("the SDP found no invariant ellipsoid for any rate a in [1e-6, 0.5]")
    a = math.exp(best[1])
    P_s, gam_s, margin = best[2]
    # Undo the input scaling: V(xi) = xi^T P_s xi bounds with inputs u = w / s; for w, P = P_s s^2
    # keeps M's input block (Gamma^T P Gamma - a I) as it is in u, and gamma = gam_s / s^2.
    P = P_s * s * s
    gam = gam_s / (s * s)
    margin = verify_ellipsoid(phi, gamma_in, C, P, gam * (1.0 + 1e-9), a)
    cert = EllipsoidCertificate(
        P=tuple(tuple(float(v) for v in row) for row in P), gamma=float(gam * (1.0 + 1e-9)), a=float(a),
        gain=float(math.sqrt(gam * (1.0 + 1e-9))), solver=SOLVER_NAME, verified_exactly=True,
        min_eig_margin=float(margin),
    )
    if use_cache:
        store_certificate(path, cert)
    return cert
