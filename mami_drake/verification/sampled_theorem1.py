"""Theorem 1 under the hold: a certificate of the sampled robust loop that sees the robust term.

The L1 and ellipsoid certificates (:mod:`.channel`, :mod:`.sdp`) bound the channel's input by
a norm. For the robust law with interval bounds that input must cover every mass of the declared
set, where the logged robust term and the payload residual add; what is lost is that T^r is a
*feedback*, matched to the residual through B^T P x (docs/certificate.md §9). This module keeps
the feedback inside a Lyapunov argument of the sampled 12-state error system.

Over hold k the exact error system is x_(k+1) = Phi x_k + Gamma ubar_k + rho_k (x = (eps, eps_dot),
Phi and Gamma per component in closed form, :mod:`.channel`). Split the hold-mean input as
ubar_k = u1_k + u2_k with

- u1_k = p(m; t_k) = G~ I(m)^-1 (T^r_k - (m - m~) v_k) at the sample, the payload residual and
  the robust term at the state the law saw. With y_k = B^T P x_k (P the law's, Eq. 85), the
  Appendix's inequality holds at the sample exactly: y_k^T u1_k <= c* (1 / (4 (1 + r)) for
  interval bounds, docs/certificate.md §4; 1/4 for oracle bounds), and ||u1_k|| <= U_k;
- u2_k: the hold remainder and the motion of p over the hold, ||u2_k|| <= H + Delta_k.

With V = x^T X x / 2, X = (t / s) P + diag(N, 0) (t > 0, N diagonal: X B = (t / s) P B, so the
robust term stays matched), and the LMI (rate a in (0, 1), E = Phi^T X Gamma - h X B)

    [[Phi^T X Phi - (1 - a) X, E,             Phi^T X Gamma],
     [E^T,                     G - mu1 I,     G            ],   <= 0,    G = Gamma^T X Gamma,
     [Gamma^T X Phi,           G,             G - mu2 I    ]]

one hold gives V_(k+1) <= (1 - a) V_k + (t / s) h c* + mu1 U_k^2 / 2 + mu2 (H + Delta_k)^2 / 2, and
the intra-hold part rho_k adds ||rho_k||_X / sqrt(2) to sqrt(V). With [[X, C^T], [C, I]] >= 0,
||e_xy||^2 <= x^T X x = 2 V. Everything is per component (2 states, one entry of u1 and of u2),
so the LMI is six 4x4 blocks. mu1 is one per group of components with equal gains (the plate's e,
lambda = 10, and e_bar, lambda = 5, on the paper's gains), weighing that group's ||u1_g||^2 <= U_g^2:
the payload residual and robust term act almost only on e (U_e ~ 15 U_ebar), while the e_bar
blocks, with their larger P_22, need the larger multiplier. (t, N, mu1, mu2) minimize the
per-hold constant at reference input levels for each a (Clarabel, via Drake's MathematicalProgram), and a scan over a
minimizes the ultimate bound. Every returned point is verified: the blocks'
eigenvalues in floating point, then positive definiteness in exact rational arithmetic
(:func:`.sdp.exact_positive_definite`). A point that fails is discarded; if none passes,
:class:`~.sdp.CertificateRefused`. Cached on disk per gains, period, constant and reference levels.
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import asdict, dataclass

import numpy as np

from mami_drake.verification.channel import _phi_gamma
from mami_drake.verification.sdp import (
    SOLVER_NAME,
    CertificateRefused,
    cache_dir,
    exact_positive_definite,
    store_certificate,
)

__all__ = ["SampledTheorem1", "sampled_theorem1", "solve_sampled_theorem1", "verify_sampled_theorem1"]

INFLATE = 1e-6
"""The solver's point is made strictly feasible before it is checked: mu1, mu2 are raised and a
lowered by this relative amount (the bound moves by ~1e-6 relative)."""
RATE_FACTORS = (0.5, 0.75, 0.875, 0.9375, 1.0, 1.1, 1.2, 1.3, 1.4, 1.45, 1.5, 1.55, 1.6)
"""Rates scanned: a = f h delta_m (delta_m Theorem 1's continuous decay rate, that of the law's P).
The free N of X = (t / s) P + diag(N, 0) lets V decay faster than the law's P: the blocks stay
feasible up to f ~ 1.65 on the paper's gains, and the bound is smallest near f = 1.45 (1.78 mm at
the +20 % run's median levels, against 1.86 mm just below f = 1); past the feasible range the
solver reports failure and the rate is skipped."""


def component_groups(lambdas) -> tuple[tuple[int, ...], ...]:
    """The components grouped by equal gain lambda_i (equal blocks of P, Phi, Gamma), in order of
    first appearance: ((0, 1, 2), (3, 4, 5)) for the paper's (10, 10, 10, 5, 5, 5)."""
    out: dict[float, list[int]] = {}
    for i, lam in enumerate(lambdas):
        out.setdefault(float(lam), []).append(i)
    return tuple(tuple(v) for v in out.values())


def _law_blocks(lambdas, q_scale: float) -> list[np.ndarray]:
    """The 2x2 blocks (eps_i, eps_i') of the law's P (Eq. 85, Drake's Lyapunov solver)."""
    from mami_drake.analysis import lyapunov_P
    from mami_drake.control.gains import FeedbackGains

    P = np.asarray(lyapunov_P(FeedbackGains(tuple(lambdas), q_scale)), dtype=float)
    n = len(lambdas)
    blocks = []
    for i in range(n):
        idx = [i, n + i]
        blocks.append(P[np.ix_(idx, idx)].copy())
    mask = np.zeros_like(P, dtype=bool)
    for i in range(n):
        idx = [i, n + i]
        mask[np.ix_(idx, idx)] = True
    off = float(np.max(np.abs(P[~mask]))) if (~mask).any() else 0.0
    if off > 1e-9 * float(np.max(np.abs(P))):
        raise ValueError(f"the law's P couples the components (largest coupling {off:.3g}); "
                         "the blocks assume it does not")
    return blocks


def _block_lmi(phi, g, X, a, h, mu1, mu2):
    """The 4x4 block of component i (module docstring), for numbers or Drake expressions."""
    b = np.array([[0.0], [1.0]])
    PX = phi.T @ X @ phi - (1.0 - a) * X
    E = phi.T @ X @ g - h * (X @ b)
    F = phi.T @ X @ g
    G = g.T @ X @ g
    return np.block([[PX, E, F], [E.T, G - mu1, G], [F.T, G, G - mu2]])


def _lmi_scale(phi, a: float) -> float:
    """2^k ~ 1 / (a ||Phi - I||): the blocks' entries cancel to O(a ||Phi - I||) of their data."""
    return 2.0 ** round(math.log2(1.0 / (a * float(np.linalg.norm(phi - np.eye(2), 2)))))


@dataclass(frozen=True)
class SampledTheorem1:
    """A verified certificate of the sampled robust loop (module docstring).

    Attributes:
        lambdas, q_scale, h, c_star: what it was computed for.
        t, n: X_i = (t / s) P_i + diag(n_i, 0) per component i.
        mu1, mu2, a: the LMI's constants and rate per hold; mu1 one per group of
            :func:`component_groups` (weighing ||u1_g||^2).
        u_ref, d_ref: the reference levels of ||u1_g|| (per group) and ||u2|| the constants were
            optimized at.
        ultimate: the ultimate bound on ||e_xy|| at the reference levels, sqrt(2 c / a) [m].
    """

    lambdas: tuple[float, ...]
    q_scale: float
    h: float
    c_star: float
    t: float
    n: tuple[float, ...]
    mu1: tuple[float, ...]
    mu2: float
    a: float
    u_ref: tuple[float, ...]
    d_ref: float
    ultimate: float
    solver: str
    verified_exactly: bool

    def blocks(self) -> list[np.ndarray]:
        P = _law_blocks(self.lambdas, self.q_scale)
        return [self.t / self.q_scale * Pi + np.diag([ni, 0.0]) for Pi, ni in zip(P, self.n, strict=True)]

    @property
    def groups(self) -> tuple[tuple[int, ...], ...]:
        return component_groups(self.lambdas)

    def mu1_of(self, i: int) -> float:
        """mu1 of component i (its group's)."""
        return next(m for g, m in zip(self.groups, self.mu1, strict=True) if i in g)

    def constant(self, u1, u2: np.ndarray, c_star=None) -> np.ndarray:
        """The per-hold increment (t / s) h c* + sum_g mu1_g u1_g^2 / 2 + mu2 u2^2 / 2.

        Args:
            u1: (groups, N) bounds on ||u1_g|| per group (one row per :func:`component_groups`).
            u2: (N,) bounds on ||u2||.
            c_star: a per-hold relay constant (N,) <= self.c_star (the state's own,
                docs/certificate.md §9.5); self.c_star when None.
        """
        u1 = np.atleast_2d(np.asarray(u1, dtype=float))
        if u1.shape[0] != len(self.mu1):
            raise ValueError(f"u1 needs one row per group of components ({len(self.mu1)}), got {u1.shape[0]}")
        cs = self.c_star
        if c_star is not None:
            cs = np.asarray(c_star, dtype=float)
            if not np.all(cs <= self.c_star):
                raise ValueError("a per-hold relay constant above the certificate's c*")
        out = (self.t / self.q_scale) * self.h * cs + 0.5 * self.mu2 * np.square(np.asarray(u2, dtype=float))
        for m, row in zip(self.mu1, u1, strict=True):
            out = out + 0.5 * m * np.square(row)
        return out

    def envelope(self, x0: np.ndarray, u1, u2: np.ndarray, rho: np.ndarray, c_star=None) -> np.ndarray:
        """Bound on ||e_xy(t_k)||, k = 0..n: sqrt(2 V_k) with V_0 = x0^T X x0 / 2 and the
        recursion of the module docstring; ``rho`` (n,) bounds ||rho_k|| (Euclidean, 12 states);
        ``u1``, ``c_star`` as in :meth:`constant`."""
        X = self.blocks()
        m = len(X)
        x0 = np.asarray(x0, dtype=float)
        v0 = sum(float(np.array([x0[i], x0[m + i]]) @ X[i] @ np.array([x0[i], x0[m + i]])) for i in range(m)) / 2.0
        lam_max = max(float(np.linalg.eigvalsh(Xi)[-1]) for Xi in X)
        c = np.broadcast_to(self.constant(u1, u2, c_star), np.shape(u2))
        kick = np.sqrt(lam_max / 2.0) * np.asarray(rho, dtype=float)
        v = np.empty(c.size + 1)
        v[0] = v0
        for k in range(c.size):
            v[k + 1] = (math.sqrt((1.0 - self.a) * v[k] + c[k]) + kick[k]) ** 2
        # Round-off of the recursion: a few ulps per step, relative; 1e-12 covers 2000 steps.
        return np.sqrt(2.0 * v) * (1.0 + 1e-12)


def solve_sampled_theorem1(lambdas, q_scale: float, h: float, c_star: float, a: float, u_ref,
                           d_ref: float):
    """For rate a: (t, n, mu1 (per group), mu2) minimizing the per-hold constant at (u_ref (per
    group of :func:`component_groups`), d_ref), or None."""
    from pydrake.solvers import ClarabelSolver, MathematicalProgram

    P = _law_blocks(lambdas, q_scale)
    prog = MathematicalProgram()
    t = prog.NewContinuousVariables(1, "t")[0]
    nv = prog.NewContinuousVariables(len(lambdas), "n")
    # Scaling (Clarabel's tolerances are absolute): mu = mscale m with mscale ~ Gamma^T (P / s) Gamma,
    # and the cost times cscale ~ 1 / ((t / s) h c*), both powers of two; the per-hold constant
    # is ~1e-8 unscaled, at the solver's tolerance.
    mscale = 2.0 ** round(math.log2(max(float(g @ (Pi / q_scale) @ g) for g, Pi in
                                        zip((_phi_gamma(float(lam), h)[1] for lam in lambdas), P, strict=True))))
    ref = h * max(c_star, 1e-300) / q_scale
    cscale = 2.0 ** round(math.log2(1.0 / ref))
    groups = component_groups(lambdas)
    u_ref = tuple(float(v) for v in np.atleast_1d(u_ref))
    if len(u_ref) != len(groups):
        raise ValueError(f"u_ref needs one level per group of components ({len(groups)}), got {len(u_ref)}")
    m_var = prog.NewContinuousVariables(len(groups) + 1, "m")
    prog.AddBoundingBoxConstraint(0.0, np.inf, m_var)
    with np.errstate(invalid="ignore"):  # numpy's float fast path on Drake variables; exact
        mu = m_var * mscale
    mu1_of = {i: mu[gi] for gi, g in enumerate(groups) for i in g}
    mu2 = mu[len(groups)]
    c_vec = np.array([[1.0], [0.0]], dtype=object)
    # numpy's object-array arithmetic on Drake expressions warns "invalid value" for its float
    # fast path; the symbolic results are exact.
    with np.errstate(invalid="ignore"):
        for i, lam in enumerate(lambdas):
            phi, g = _phi_gamma(float(lam), h)
            X = (P[i] / q_scale).astype(object) * t + np.array([[nv[i], 0.0], [0.0, 0.0]], dtype=object)
            M = _block_lmi(phi, g.reshape(2, 1), X, a, h, mu1_of[i], mu2)
            prog.AddPositiveSemidefiniteConstraint(-M * _lmi_scale(phi, a))
            if i < 2:
                prog.AddPositiveSemidefiniteConstraint(np.block([[X, c_vec], [c_vec.T, np.eye(1, dtype=object)]]))
            else:
                prog.AddPositiveSemidefiniteConstraint(X)
    cost = t * h * c_star / q_scale + mu2 * d_ref**2 / 2.0
    for gi in range(len(groups)):
        cost = cost + mu[gi] * u_ref[gi] ** 2 / 2.0
    prog.AddLinearCost(cscale * cost)
    result = ClarabelSolver().Solve(prog)
    if not result.is_success():
        return None
    m = result.GetSolution(m_var) * mscale
    return (float(result.GetSolution(t)), tuple(float(v) for v in result.GetSolution(nv)),
            tuple(float(v) for v in m[:-1]), float(m[-1]))


def verify_sampled_theorem1(cert: SampledTheorem1) -> None:
    """Checks the LMI blocks and the projection of ``cert``; raises CertificateRefused naming the
    failed check. Floating point first (eigenvalues), then exact: each -c M_i (c a power of two),
    each [[X_i, c], [c^T, 1 + 1e-9]] (i = 0, 1) and X_i (i >= 2) positive definite by the LDL^T
    pivots of their rational values (the float data of Phi, Gamma, X, a, mu as fractions)."""
    if not (cert.t > 0 and all(m >= 0 for m in cert.mu1) and cert.mu2 >= 0 and 0 < cert.a < 1
            and len(cert.mu1) == len(cert.groups)):
        raise CertificateRefused(
            f"constants out of range: t={cert.t:.3g}, mu1={cert.mu1}, mu2={cert.mu2:.3g}, a={cert.a:.3g}")
    from fractions import Fraction

    X = cert.blocks()
    for i, lam in enumerate(cert.lambdas):
        phi, g = _phi_gamma(float(lam), cert.h)
        g = g.reshape(2, 1)
        sc = _lmi_scale(phi, cert.a)
        mu1 = cert.mu1_of(i)
        M = _block_lmi(phi, g, X[i], cert.a, cert.h, mu1, cert.mu2)
        eig = float(np.max(np.linalg.eigvalsh((M + M.T) / 2.0)))
        if not eig < 0:
            raise CertificateRefused(f"component {i}: LMI block fails in floating point, lambda_max = {eig:.3g}")
        # Exact: the block rebuilt in rationals from the float data.
        F = lambda A: [[Fraction(float(v)) for v in row] for row in np.atleast_2d(A)]  # noqa: E731
        Fphi, Fg, FX = F(phi), F(g), F(X[i])
        Fa, Fh, Fm1, Fm2 = Fraction(cert.a), Fraction(cert.h), Fraction(mu1), Fraction(cert.mu2)

        def mm(A, B):
            return [[sum((A[r][k] * B[k][c] for k in range(len(B))), Fraction(0)) for c in range(len(B[0]))]
                    for r in range(len(A))]

        def tr(A):
            return [list(r) for r in zip(*A, strict=True)]

        PXP = mm(mm(tr(Fphi), FX), Fphi)
        PXG = mm(mm(tr(Fphi), FX), Fg)
        GXG = mm(mm(tr(Fg), FX), Fg)[0][0]
        XB = [FX[0][1], FX[1][1]]
        rows = []
        for r in range(2):
            rows.append([PXP[r][0] - (1 - Fa) * FX[r][0], PXP[r][1] - (1 - Fa) * FX[r][1],
                         PXG[r][0] - Fh * XB[r], PXG[r][0]])
        rows.append([rows[0][2], rows[1][2], GXG - Fm1, GXG])
        rows.append([rows[0][3], rows[1][3], GXG, GXG - Fm2])
        neg = [[-v * Fraction(sc) for v in row] for row in rows]
        from mami_drake.verification.sdp import _ldl_pivots

        piv = _ldl_pivots(neg)
        if len(piv) < 4 or not all(p > 0 for p in piv):
            raise CertificateRefused(f"component {i}: LMI block fails in exact arithmetic (pivot {len(piv)})")
        if i < 2:
            S = np.array([[X[i][0, 0], X[i][0, 1], 1.0], [X[i][1, 0], X[i][1, 1], 0.0], [1.0, 0.0, 1.0 + 1e-9]])
        else:
            S = X[i]
        S = (S + S.T) / 2.0
        if not exact_positive_definite(S):
            raise CertificateRefused(f"component {i}: the projection / positivity of X fails in exact arithmetic")


def _key(**kw) -> str:
    payload = json.dumps({**kw, "solver": SOLVER_NAME, "inflate": INFLATE, "rates": RATE_FACTORS,
                          "version": 4}, sort_keys=True)
    return hashlib.sha256(payload.encode()).hexdigest()[:32]


def _load_verified(path, **expected) -> SampledTheorem1 | None:
    """The cached certificate of ``path`` if it is the one asked for (its lambdas, q_scale, h,
    c_star and reference levels equal ``expected``: a file whose c* or levels were edited is
    refused), passes :func:`verify_sampled_theorem1` (float and exact: a file whose multipliers
    or rate were edited is refused) and states its own ultimate bound; else None, with a
    :class:`~.sdp.CachedCertificateRefused` warning (the caller computes it afresh)."""
    from mami_drake.verification.sdp import refuse_cached

    try:
        d = json.loads(path.read_text())
        d["lambdas"], d["n"], d["mu1"], d["u_ref"] = (tuple(float(v) for v in d[k])
                                                      for k in ("lambdas", "n", "mu1", "u_ref"))
        cert = SampledTheorem1(**d)
        for name, want in expected.items():
            if getattr(cert, name) != want:
                raise CertificateRefused(f"its {name} is {getattr(cert, name)!r}, not the {want!r} asked for")
        verify_sampled_theorem1(cert)
        c = float(cert.constant(np.array(cert.u_ref)[:, None], np.array([cert.d_ref]))[0])
        if not math.isclose(cert.ultimate, math.sqrt(2.0 * c / cert.a), rel_tol=1e-12):
            raise CertificateRefused(f"its ultimate bound {cert.ultimate!r} is not its constants' "
                                     f"{math.sqrt(2.0 * c / cert.a)!r}")
        if cert.solver != SOLVER_NAME or not cert.verified_exactly:
            raise CertificateRefused(f"solver {cert.solver!r}, verified_exactly {cert.verified_exactly!r}")
    except (OSError, ValueError, TypeError, KeyError, CertificateRefused) as exc:
        refuse_cached(path, str(exc).splitlines()[0] if str(exc) else type(exc).__name__)
        return None
    return cert


def sampled_theorem1(lambdas, q_scale: float, h: float, c_star: float, u_ref, d_ref: float, *,
                     use_cache: bool = True) -> SampledTheorem1:
    """The verified certificate with the smallest ultimate bound over the rate a (a scan of
    a / (h delta_m) towards 1, delta_m the continuous decay rate of Theorem 1); cached on disk.
    ``u_ref``: the reference level of ||u1_g|| per group of :func:`component_groups` (a number:
    the same for every group). A cached file is re-verified when read (:func:`_load_verified`);
    one that fails is refused and the certificate computed afresh.

    Raises:
        CertificateRefused: no rate gave a point that passed :func:`verify_sampled_theorem1`.
    """
    lambdas = tuple(float(v) for v in lambdas)
    groups = component_groups(lambdas)
    u_ref = tuple(float(v) for v in np.broadcast_to(np.asarray(u_ref, dtype=float), (len(groups),)))
    for name, v in (("q_scale", q_scale), ("h", h), ("c_star", c_star), ("d_ref", d_ref),
                    *(("u_ref", u) for u in u_ref)):
        if not (math.isfinite(v) and v >= 0) or (name in ("q_scale", "h") and v <= 0):
            raise ValueError(f"sampled_theorem1: {name} must be finite and non-negative "
                             f"(positive for q_scale and h), got {v!r}")
    key = _key(lambdas=lambdas, q_scale=q_scale, h=h, c_star=c_star, u_ref=u_ref, d_ref=d_ref)
    path = cache_dir() / f"sampled-theorem1-{key}.json"
    if use_cache and path.is_file():
        cert = _load_verified(path, lambdas=lambdas, q_scale=float(q_scale), h=float(h), c_star=float(c_star),
                              u_ref=u_ref, d_ref=float(d_ref))
        if cert is not None:
            return cert
    from mami_drake.analysis import lyapunov_constants
    from mami_drake.control.gains import FeedbackGains

    a_max = h * lyapunov_constants(FeedbackGains(lambdas, q_scale)).delta_m

    def value(f: float):
        a = f * a_max
        sol = solve_sampled_theorem1(lambdas, q_scale, h, c_star, a, u_ref, d_ref)
        if sol is None:
            return math.inf, None
        t, n, mu1, mu2 = sol
        cert = None
        # The solver's point made strictly feasible: INFLATE first, then 100x and 10^4x that when
        # the check fails (the solver's accuracy varies between rates; the bound moves by as much).
        for inflate in (INFLATE, 1e2 * INFLATE, 1e4 * INFLATE):
            trial = SampledTheorem1(
                lambdas=lambdas, q_scale=float(q_scale), h=float(h), c_star=float(c_star), t=t, n=n,
                mu1=tuple(max(m, 0.0) * (1.0 + inflate) + 1e-300 for m in mu1),
                mu2=max(mu2, 0.0) * (1.0 + inflate) + 1e-300,
                a=a * (1.0 - inflate), u_ref=u_ref, d_ref=float(d_ref), ultimate=0.0, solver=SOLVER_NAME,
                verified_exactly=True,
            )
            try:
                verify_sampled_theorem1(trial)
            except CertificateRefused:
                continue
            cert = trial
            break
        if cert is None:
            return math.inf, None
        c = float(cert.constant(np.array(u_ref)[:, None], np.array([d_ref]))[0])
        ult = math.sqrt(2.0 * c / cert.a)
        return ult, cert.__class__(**{**asdict(cert), "lambdas": lambdas, "n": n, "mu1": cert.mu1, "u_ref": u_ref,
                                      "ultimate": ult})

    # The solver's optimum is noisy at the 1e-3 level between neighbouring rates, so a search
    # that assumes unimodality can stall: scan RATE_FACTORS and keep the best verified point.
    best = (math.inf, None)
    for factor in RATE_FACTORS:
        f, sol = value(factor)
        if f < best[0]:
            best = (f, sol)
    if best[1] is None:
        raise CertificateRefused("the SDP found no sampled Theorem 1 certificate for any rate a")
    cert = best[1]
    if use_cache:
        store_certificate(path, cert)
    return cert
