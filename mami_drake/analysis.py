"""Theorem 1 and Corollary 1 in numbers: the Lyapunov matrix, its constants, and log checks.

The augmented error eps = (e, e_bar) (6 components) and x = (eps, eps_dot) (12) obey,
under the law T = T^s + T^r of Theorem 1, xdot = A_hat x + (bounded disturbance terms)
(Eq. 140). With P solving Eq. (85) and V = x^T P x / 2 (Eq. 141), the Appendix shows
dV/dt <= -delta_m V + 1/4 (Eq. 161), hence the V bound of Eq. (94) and the envelope
||eps|| <= ||x|| <= sqrt(2 V / lambda_min(P)).

This module computes P (Drake's Lyapunov solver and the corrected closed form; the printed
Eq. 114 is kept only to show that it is wrong), the constants delta_m, delta_M,
lambda_min(P), the ultimate bounds, the time envelopes, and checks a logged run against
them. The derivation is written out in ``docs/theorem1.md``; the corrections to the printed
paper are docs/paper-errata.md §3.1-3.3.

Block layout everywhere: x = (eps, eps_dot), so 12x12 matrices are [[ee, ed], [de, dd]]
with 6x6 diagonal blocks for diagonal gains.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass

import numpy as np
from pydrake.math import RealContinuousLyapunovEquation

from mami_drake.control.gains import FeedbackGains

__all__ = [
    "check_estimate_log",
    "LyapunovCheck",
    "LyapunovConstants",
    "check_lyapunov_log",
    "closed_form_P",
    "eps_envelope",
    "lyapunov_P",
    "lyapunov_constants",
    "lyapunov_residual",
    "printed_P_eq114",
    "printed_eq92_envelope",
    "printed_gains_A_hat",
    "solve_lyapunov",
    "v_bound",
    "v_bound_atol",
]

Z_TERM_MAX = 0.25
"""max over z of ||z|| - rho(z) ||z||^2 (Eqs. 155, 160): attained at ||z|| = 1/2; the 1/4 of Eq. (161)."""

V_FACTOR = 0.5
"""V = x^T P x / 2 (Eq. 141): the factor in front of the quadratic form."""

MIN_LOG_SAMPLES = 3
"""Second-order finite differences of V (np.gradient, edge_order=2) need three samples."""

_FD_EDGE_ORDER = 2
"""Edge order of np.gradient: second-order one-sided differences at both ends."""

FP_CANCELLATION_ULPS = 8.0
"""Machine epsilons in the absolute tolerance of the V bound (see :func:`v_bound_atol`)."""


# --------------------------------------------------------------------------------------
# The Lyapunov matrix
# --------------------------------------------------------------------------------------


def _check_hurwitz(a_hat: np.ndarray, name: str = "A_hat") -> None:
    eig = np.linalg.eigvals(a_hat)
    worst = int(np.argmax(eig.real))
    if not eig[worst].real < 0.0:
        raise ValueError(
            f"{name} is not Hurwitz: eigenvalue {complex(eig[worst]):.6g} has real part "
            f"{eig[worst].real:.6g} >= 0, so Eq. (85) has no positive definite solution"
        )


def solve_lyapunov(a_hat: np.ndarray, q: np.ndarray) -> np.ndarray:
    """P with P A_hat + A_hat^T P = -Q (Eq. 85), for a Hurwitz A_hat and symmetric Q.

    Drake's ``RealContinuousLyapunovEquation(A, Q)`` solves A^T X + X A + Q = 0, which is
    Eq. (85) with A = A_hat, X = P: no transposition is needed. The result is symmetrized
    (the solver's round-off is not exactly symmetric).

    Raises:
        ValueError: if A_hat is not Hurwitz (the message names the offending eigenvalue),
            or the shapes do not match.
    """
    a_hat = np.asarray(a_hat, dtype=float)
    q = np.asarray(q, dtype=float)
    if a_hat.ndim != 2 or a_hat.shape[0] != a_hat.shape[1] or q.shape != a_hat.shape:
        raise ValueError(f"A_hat and Q must be square of equal size, got {a_hat.shape} and {q.shape}")
    _check_hurwitz(a_hat)
    p = RealContinuousLyapunovEquation(a_hat, q)
    return (p + p.T) / 2.0


def lyapunov_P(gains: FeedbackGains) -> np.ndarray:
    """The 12x12 P solving Eq. (85) for ``gains.A_hat`` and ``gains.Q`` (Drake's solver)."""
    return solve_lyapunov(gains.A_hat, gains.Q)


def lyapunov_residual(p: np.ndarray, a_hat: np.ndarray, q: np.ndarray) -> float:
    """||P A_hat + A_hat^T P + Q||_F / ||Q||_F: relative residual of Eq. (85)."""
    r = p @ a_hat + a_hat.T @ p + q
    return float(np.linalg.norm(r) / np.linalg.norm(q))


def _diag_blocks(ee: np.ndarray, ed: np.ndarray, dd: np.ndarray) -> np.ndarray:
    """[[diag(ee), diag(ed)], [diag(ed), diag(dd)]]: the 12x12 layout of x = (eps, eps_dot)."""
    return np.block([[np.diag(ee), np.diag(ed)], [np.diag(ed), np.diag(dd)]])


def closed_form_P(gains: FeedbackGains) -> np.ndarray:
    """Corrected closed form of P for the diagonal gains of Eqs. (110), (111 corrected), (113).

    Pair i (e_i, edot_i) has A_i = [[0, 1], [-lambda^2, -2 lambda]] and Q_i = s diag(lambda, 1);
    writing P_i = [[a, b], [b, c]], Eq. (85) reads entrywise

        (1,1): -2 lambda^2 b = -s lambda          -> b = s / (2 lambda)
        (2,2): 2 b - 4 lambda c = -s              -> c = s (lambda + 1) / (4 lambda^2)
        (1,2): a - 2 lambda b - lambda^2 c = 0    -> a = s (lambda + 5) / 4

    which is docs/paper-errata.md §3.2 (derived in docs/theorem1.md). It replaces the printed Eq. (114).
    """
    lam = np.asarray(gains.lambdas, dtype=float)
    s = gains.q_scale
    return s * _diag_blocks((lam + 5.0) / 4.0, 1.0 / (2.0 * lam), (lam + 1.0) / (4.0 * lam**2))


def printed_P_eq114(gains: FeedbackGains) -> np.ndarray:
    """The printed Eq. (114), P = 1/2 [[diag(-3 lambda), I], [I, diag(-1/lambda)]].

    Kept only to show that it is wrong: it does not solve Eq. (85) and is negative
    definite on e. (The printed formula has no q_scale; it is returned as printed.)
    """
    lam = np.asarray(gains.lambdas, dtype=float)
    return V_FACTOR * _diag_blocks(-3.0 * lam, np.ones_like(lam), -1.0 / lam)


def printed_gains_A_hat(gains: FeedbackGains) -> np.ndarray:
    """A_hat = [[0, I], [K_p, K_v]] with K_v = diag(+2 lambda) as printed in Eq. (111).

    Its eigenvalues are the double +lambda_i (unstable; docs/paper-errata.md §3.1).
    """
    lam = np.asarray(gains.lambdas, dtype=float)
    n = lam.size
    return np.block([[np.zeros((n, n)), np.eye(n)], [gains.K_p, np.diag(2.0 * lam)]])


# --------------------------------------------------------------------------------------
# Constants of Theorem 1 / Corollary 1
# --------------------------------------------------------------------------------------


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class LyapunovConstants:
    """The constants of Theorem 1 and Corollary 1 for one choice of gains.

    Attributes:
        P, Q: the Lyapunov pair of Eq. (85) (read-only arrays).
        delta_m, delta_M: min / max real eigenvalue of P^-1 Q (Eq. 145).
        lambda_min_P, lambda_max_P: extreme eigenvalues of P.
        v_ultimate: 1/(4 delta_m), the limit of the V bound of Eq. (94) as t -> oo, and the
            level of the invariant sublevel set {V <= 1/(4 delta_m)} that Eq. (161) gives.
        x_ultimate_bound: sqrt(2 v_ultimate / lambda_min(P)): ultimate bound on ||x||
            (docs/paper-errata.md §3.3, with V = x^T P x / 2, Eq. 141).
        eps_ultimate_bound: the same number, as a bound on ||eps|| (||eps|| <= ||x||).
        eps_ultimate_bound_projected: sqrt(2 v_ultimate lambda_max(C P^-1 C^T)), C = [I 0]:
            the largest ||eps|| on the ellipsoid {V <= v_ultimate}. Also valid, and much
            tighter than the paper's ||eps|| <= ||x|| step.
        printed_m_quadratic_level: the printed set M of Eq. (162), {x : delta_m x^T P x <=
            1/(4 delta_m)}, is {x^T P x <= 1/(4 delta_m^2)}: this level.
        printed_m_v_level: the same set as a sublevel set of V: V <= 1/(8 delta_m^2).
        printed_eps_ultimate_bound: xi epsilon of the printed Eq. (92),
            lambda_min(P)^-1/2 / (2 sqrt(delta_m)); a factor sqrt(2) below x_ultimate_bound.
        eps_projection_gain: lambda_max(C P^-1 C^T) = max over x of ||eps||^2 / (x^T P x).
    """

    P: np.ndarray
    Q: np.ndarray
    delta_m: float
    delta_M: float
    lambda_min_P: float
    lambda_max_P: float
    v_ultimate: float
    x_ultimate_bound: float
    eps_ultimate_bound: float
    eps_ultimate_bound_projected: float
    printed_m_quadratic_level: float
    printed_m_v_level: float
    printed_eps_ultimate_bound: float
    eps_projection_gain: float

    def lyapunov_value(self, x: np.ndarray) -> np.ndarray:
        """V(x) = x^T P x / 2 (Eq. 141), vectorized over the leading axes of x (..., 12)."""
        x = np.asarray(x, dtype=float)
        return V_FACTOR * np.einsum("...i,ij,...j->...", x, self.P, x)

    def in_invariant_set(self, x: np.ndarray) -> np.ndarray:
        """x in {V(x) <= 1/(4 delta_m)}: the sublevel set that Eq. (161) makes invariant."""
        return self.lyapunov_value(x) <= self.v_ultimate

    def in_printed_m(self, x: np.ndarray) -> np.ndarray:
        """x in the printed M of Eq. (162): delta_m x^T P x <= 1/(4 delta_m)."""
        return self.delta_m * self.lyapunov_value(x) / V_FACTOR <= Z_TERM_MAX / self.delta_m

    def as_dict(self) -> dict:
        """The scalar constants as plain floats (for metrics.json)."""
        return {k: float(v) for k, v in asdict(self).items() if k not in ("P", "Q")}


def lyapunov_constants(gains: FeedbackGains) -> LyapunovConstants:
    """Constants of Theorem 1 / Corollary 1 for ``gains`` (P from Drake's solver, Eq. 85)."""
    p = lyapunov_P(gains)
    q = np.asarray(gains.Q, dtype=float)
    n = p.shape[0] // 2
    # P^-1 Q is similar to the symmetric P^-1/2 Q P^-1/2: real eigenvalues (Eq. 145).
    delta = np.linalg.eigvals(np.linalg.solve(p, q)).real
    lam_p = np.linalg.eigvalsh(p)
    delta_m = float(delta.min())
    lam_min = float(lam_p[0])
    v_ult = Z_TERM_MAX / delta_m
    x_bound = math.sqrt(v_ult / (V_FACTOR * lam_min))
    p_inv_ee = np.linalg.inv(p)[:n, :n]
    proj_gain = float(np.linalg.eigvalsh(p_inv_ee)[-1])
    printed_xi = lam_min**-0.5
    printed_epsilon = 1.0 / (2.0 * math.sqrt(delta_m))
    return LyapunovConstants(
        P=_frozen(p),
        Q=_frozen(q),
        delta_m=delta_m,
        delta_M=float(delta.max()),
        lambda_min_P=lam_min,
        lambda_max_P=float(lam_p[-1]),
        v_ultimate=v_ult,
        x_ultimate_bound=x_bound,
        eps_ultimate_bound=x_bound,
        eps_ultimate_bound_projected=math.sqrt(v_ult * proj_gain / V_FACTOR),
        printed_m_quadratic_level=Z_TERM_MAX / delta_m**2,
        printed_m_v_level=V_FACTOR * Z_TERM_MAX / delta_m**2,
        printed_eps_ultimate_bound=printed_xi * printed_epsilon,
        eps_projection_gain=proj_gain,
    )


# --------------------------------------------------------------------------------------
# Envelopes in time
# --------------------------------------------------------------------------------------


def v_bound(t, V0, t0: float, delta_m: float) -> np.ndarray:
    """V(t) <= 1/(4 delta_m) + (V0 - 1/(4 delta_m)) exp(-delta_m (t - t0)) (Eq. 94).

    From Eq. (161) by the integrating factor exp(delta_m t) (Eq. 93). Vectorized in t (and V0).
    """
    t = np.asarray(t, dtype=float)
    v_ult = Z_TERM_MAX / delta_m
    return v_ult + (np.asarray(V0, dtype=float) - v_ult) * np.exp(-delta_m * (t - t0))


def v_bound_atol(V0: float, v_ultimate: float) -> float:
    """Absolute floating-point tolerance of comparing V(t) with v_bound(t).

    v_bound = v_ult + (V0 - v_ult) exp(-delta_m (t - t0)) is evaluated in floating point:
    the difference V0 - v_ult, the product with exp(.) and the final sum each round to
    within one unit in the last place, so the computed bound differs from the exact one by
    at most ~ (2 |V0 - v_ult| + v_bound) eps <= 3 eps (V0 + v_ult). The worst case is
    t = t0, where the exact bound *equals* V0: with V0 << v_ult (a run starting on the
    desired trajectory, V0 ~ 1e-27) the subtraction cancels V0 completely and the computed
    bound is 0 or a few ulps of v_ult off V0, a spurious "violation" of ~1e-27 (and an
    infinite relative one). V itself, a 12-term quadratic form, carries a relative error of
    ~12 eps, which is covered for V <= V0 + v_ult. FP_CANCELLATION_ULPS = 8 machine epsilons
    of (V0 + v_ult) cover both with a factor ~2 to spare, and are ~1e-16 for the paper's
    gains: far below any physical margin (integration errors are >= 1e-10 of v_ult).
    """
    return FP_CANCELLATION_ULPS * float(np.finfo(float).eps) * (abs(float(V0)) + float(v_ultimate))


def eps_envelope(t, V0, t0: float, constants: LyapunovConstants) -> np.ndarray:
    """Corollary 1 from V: ||eps(t)|| <= ||x(t)|| <= sqrt(2 v_bound(t) / lambda_min(P)).

    ||x||^2 lambda_min(P) <= x^T P x = 2 V (Eq. 141) and V <= v_bound (Eq. 94). This replaces
    the printed Eq. (92) (see :func:`printed_eq92_envelope`). Equivalently
    xi epsilon sqrt(1 + (epsilon_o^2 - 1) exp(-delta_m (t - t0))) with xi = lambda_min(P)^-1/2,
    epsilon = 1/sqrt(2 delta_m), epsilon_o = sqrt(2 delta_m) ||P^1/2 x0||.
    """
    vb = v_bound(t, V0, t0, constants.delta_m)
    return np.sqrt(vb / (V_FACTOR * constants.lambda_min_P))


def printed_eq92_envelope(t, x0: np.ndarray, t0: float, constants: LyapunovConstants) -> np.ndarray:
    """Eq. (92) exactly as printed (for comparison only; it is not a valid bound).

    xi = lambda_min(P)^-1/2, epsilon = 1/(2 sqrt(delta_m)), epsilon_o = 2 sqrt(delta_m)
    ||P^1/2 x0||, and ||eps|| <= xi epsilon if epsilon_o <= 1, else
    xi epsilon {1 + (epsilon_o^2 - 1) exp(-delta_m (t - t0)^1/2)}: the square root sits on
    (t - t0) in the exponent and not on the braces, as the text prints it. Compared with
    :func:`eps_envelope`: the limit xi epsilon is sqrt(2) too small, and for
    epsilon_o > 1 the value at t0 is quadratic in ||x0|| instead of linear.
    """
    t = np.asarray(t, dtype=float)
    x0 = np.asarray(x0, dtype=float)
    dm = constants.delta_m
    xi = constants.lambda_min_P**-0.5
    epsilon = 1.0 / (2.0 * math.sqrt(dm))
    p_half_x0_sq = float(x0 @ constants.P @ x0)  # ||P^1/2 x0||^2
    epsilon_o = 2.0 * math.sqrt(dm) * math.sqrt(p_half_x0_sq)
    if epsilon_o <= 1.0:
        return np.full_like(t, xi * epsilon)
    return xi * epsilon * (1.0 + (epsilon_o**2 - 1.0) * np.exp(-dm * np.sqrt(t - t0)))


# --------------------------------------------------------------------------------------
# Checking a logged run
# --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class LyapunovCheck:
    """Result of :func:`check_lyapunov_log`: Theorem 1's conclusions measured on one run.

    Attributes:
        n_samples, t0, t_end: the log's extent (t0 = t[0] is the t0 of Eq. 94).
        V0, V_max, V_final: V = x^T P x / 2 (Eq. 141) at t0, its maximum, its last value.
        v_ultimate: 1/(4 delta_m); delta_m: Eq. (145).
        v_margin: min_k (V_bound(t_k) - V(t_k)) (Eq. 94), raw (no tolerance); >= -atol
            means the bound held to floating-point accuracy.
        atol: the absolute floating-point tolerance of the comparison,
            :func:`v_bound_atol` (8 eps (V0 + 1/(4 delta_m))).
        worst_relative_violation: max_k (V - V_bound - atol) / (V_bound + atol): <= 0 when
            the bound held to within atol; finite even when V_bound(t0) = V0 = 0.
        eps_envelope_margin: min_k (envelope(t_k) - ||eps(t_k)||) (Corollary 1, from V), raw.
        eps_envelope_holds: ||eps|| <= sqrt(2 ((1 + rtol) V_bound + atol) / lambda_min(P))
            at every sample (the envelope with the same tolerances as ``holds``).
        eps_projected_margin: the same with the tighter projected envelope
            sqrt(2 V_bound lambda_max(C P^-1 C^T)).
        dvdt_margin: min_k (-delta_m V + 1/4 - dV/dt) with dV/dt by central differences
            (Eq. 161); dvdt_fraction: fraction of samples where that margin is >= 0.
        v_log_mismatch: max |V_log - V| / max(V) if the log carried V, else None.
        rtol: the tolerance used; holds: worst_relative_violation <= rtol, i.e.
            V(t_k) <= (1 + rtol) (V_bound(t_k) + atol) at every sample. The envelope follows from the
            V bound exactly, so ``holds`` covers it; Eq. (161) is only a sufficient condition
            and its finite-difference check is reported, not part of ``holds``.
    """

    n_samples: int
    t0: float
    t_end: float
    V0: float
    V_max: float
    V_final: float
    delta_m: float
    v_ultimate: float
    v_margin: float
    atol: float
    worst_relative_violation: float
    eps_envelope_margin: float
    eps_envelope_holds: bool
    eps_projected_margin: float
    dvdt_margin: float
    dvdt_fraction: float
    v_log_mismatch: float | None
    rtol: float
    holds: bool
    saturated_from: float | None = None
    """The first logged time at which a commanded torque exceeded its actuator's limit (the
    plant then received less than the law asked for), or None."""

    state_from_sensors: bool = False
    """Whether the controller read encoders (or an observer's estimate) instead of the plant's
    state: Theorem 1 assumes the state is known."""

    compliant_gears: bool = False
    """Whether the plant's macro joints have compliant gears (the log's ``compliant_joints`` is
    not empty): the plant is then not Eq. (1), the rigid model Theorem 1 is proven on, and the
    law reads the encoders corrected for the deflection. Theorem 1 does not apply; the disturbed
    Theorem 1 and the (b) a-priori certificate do (docs/certificate.md §11)."""

    @property
    def assumptions_hold(self) -> bool:
        """Whether Theorem 1's setting held: the rigid plant of Eq. (1), the controller knew the
        state, and the commanded torque reached the plant at every sample. A saturated run voids
        the theorem from ``saturated_from`` on; ``holds`` then only reports what V did."""
        return self.saturated_from is None and not self.state_from_sensors and not self.compliant_gears

    @property
    def verdict(self) -> str:
        """"holds", "violated", "not applicable (compliant gears: ...)", "void (saturated from
        t = ... s)" or "void (measured state; V held|violated)"."""
        if self.compliant_gears:
            return f"not applicable ({COMPLIANT_GEARS_REASON}; V {'held' if self.holds else 'left'} its bound)"
        if self.saturated_from is not None:
            return f"void (saturated from t = {self.saturated_from:.4g} s)"
        if self.state_from_sensors:
            return f"void (measured state; V {'held' if self.holds else 'violated'})"
        return "holds" if self.holds else "violated"

    def as_dict(self) -> dict:
        """Plain Python scalars (JSON-serializable) for metrics.json."""
        out = {}
        for k, v in asdict(self).items():
            if v is None or isinstance(v, bool | int):
                out[k] = v
            else:
                out[k] = float(v)
        out["assumptions_hold"] = self.assumptions_hold
        out["verdict"] = self.verdict
        return out


def _field(log, name: str, shape_tail: tuple[int, ...]) -> np.ndarray:
    if name not in log:
        raise ValueError(f"log has no field {name!r}")
    try:
        a = np.asarray(log[name], dtype=float)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"log field {name!r} is not numeric: {exc}") from exc
    if a.ndim != 1 + len(shape_tail) or a.shape[1:] != shape_tail:
        want = "(N" + "".join(f", {d}" for d in shape_tail) + ")"
        raise ValueError(f"log field {name!r} must have shape {want}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.isfinite(a)))
        raise ValueError(f"log field {name!r} has {bad} NaN or infinite entries")
    return a


COMPLIANT_GEARS_REASON = ("compliant gears: Theorem 1 is of the rigid plant of Eq. (1); the disturbed Theorem 1 "
                          "and the (b) a-priori certificate apply")
"""Why Theorem 1's V bound is not applicable to a run on compliant gears (the same reason the
a-posteriori certificate gives)."""


def check_lyapunov_log(log: Mapping, gains: FeedbackGains, rtol: float = 0.0) -> LyapunovCheck:
    """Check a logged run against Eq. (94), Corollary 1 and Eq. (161).

    Args:
        log: a mapping (dict, or the NpzFile of ``np.load``) with ``t`` (N,), ``eps`` (N, 6),
            ``eps_dot`` (N, 6), and optionally ``V`` (N,) as logged by the controller.
        gains: the gains the run used (they fix P, Q, delta_m).
        rtol: relative tolerance of ``holds`` (V <= (1 + rtol) (V_bound + atol) at every
            sample, atol = :func:`v_bound_atol`, the floating-point error of evaluating the
            bound). Default 0: the theorem as stated; an integrated run may need a small
            positive value for its integration error.

    Raises:
        ValueError: a field is missing, misshapen, non-finite (the message names it), t is
            not strictly increasing, there are fewer than 3 samples, or rtol < 0.
    """
    if not (math.isfinite(rtol) and rtol >= 0.0):
        raise ValueError(f"rtol must be finite and >= 0, got {rtol!r}")
    n = len(gains.lambdas)
    t = _field(log, "t", ())
    if t.shape[0] < MIN_LOG_SAMPLES:
        raise ValueError(f"log field 't' has {t.shape[0]} samples; at least {MIN_LOG_SAMPLES} are needed")
    eps = _field(log, "eps", (n,))
    eps_dot = _field(log, "eps_dot", (n,))
    for name, a in (("eps", eps), ("eps_dot", eps_dot)):
        if a.shape[0] != t.shape[0]:
            raise ValueError(f"log field {name!r} has {a.shape[0]} samples but 't' has {t.shape[0]}")
    if not np.all(np.diff(t) > 0):
        raise ValueError("log field 't' must be strictly increasing")
    v_log = None
    if "V" in log:
        v_log = _field(log, "V", ())
        if v_log.shape[0] != t.shape[0]:
            raise ValueError(f"log field 'V' has {v_log.shape[0]} samples but 't' has {t.shape[0]}")

    c = lyapunov_constants(gains)
    x = np.hstack([eps, eps_dot])
    v = c.lyapunov_value(x)
    t0 = float(t[0])
    vb = v_bound(t, v[0], t0, c.delta_m)
    # Without a tolerance a perfect run "fails" at t0, where the exact bound equals V0 and
    # the computed one is off by round-off (see v_bound_atol); atol > 0 also keeps the
    # relative measure finite when V0 = 0.
    atol = v_bound_atol(v[0], c.v_ultimate)
    rel = (v - vb - atol) / (np.maximum(vb, 0.0) + atol)
    eps_norm = np.linalg.norm(eps, axis=1)
    envelope = eps_envelope(t, v[0], t0, c)
    tolerant_envelope = np.sqrt(np.maximum((1.0 + rtol) * (vb + atol), 0.0) / (V_FACTOR * c.lambda_min_P))
    projected = np.sqrt(np.maximum(vb, 0.0) * c.eps_projection_gain / V_FACTOR)
    dvdt = np.gradient(v, t, edge_order=_FD_EDGE_ORDER)
    dvdt_slack = -c.delta_m * v + Z_TERM_MAX - dvdt
    worst = float(rel.max())
    mismatch = None
    if v_log is not None:
        mismatch = float(np.max(np.abs(v_log - v)) / max(float(v.max()), np.finfo(float).tiny))
    return LyapunovCheck(
        n_samples=int(t.shape[0]),
        t0=t0,
        t_end=float(t[-1]),
        V0=float(v[0]),
        V_max=float(v.max()),
        V_final=float(v[-1]),
        delta_m=c.delta_m,
        v_ultimate=c.v_ultimate,
        v_margin=float(np.min(vb - v)),
        atol=float(atol),
        worst_relative_violation=worst,
        eps_envelope_margin=float(np.min(envelope - eps_norm)),
        eps_envelope_holds=bool(np.all(eps_norm <= tolerant_envelope)),
        eps_projected_margin=float(np.min(projected - eps_norm)),
        dvdt_margin=float(dvdt_slack.min()),
        dvdt_fraction=float(np.mean(dvdt_slack >= 0.0)),
        v_log_mismatch=mismatch,
        rtol=float(rtol),
        holds=bool(worst <= rtol),
        saturated_from=_saturated_from(log, t),
        state_from_sensors=bool(log["state_from_sensors"]) if "state_from_sensors" in log else False,
        compliant_gears=bool("compliant_joints" in log and np.asarray(log["compliant_joints"]).size > 0),
    )


def _saturated_from(log: Mapping, t: np.ndarray) -> float | None:
    """The first time the log marks as saturated (its ``saturated`` field), or None."""
    if "saturated" not in log:
        return None
    sat = np.asarray(log["saturated"], dtype=bool)
    if sat.shape != t.shape:
        raise ValueError(f"log field 'saturated' must have shape {t.shape}, got {sat.shape}")
    return float(t[np.argmax(sat)]) if sat.any() else None


ESTIMATE_TOLERANCE = 5e-3
"""|m_hat - m| / m counted as converged (0.5 %)."""


def check_estimate_log(log, *, relative_uncertainty: float, at: float = 0.1) -> dict:
    """The adaptive law's payload estimate against the truth (docs/adaptive.md §4).

    Reads ``t``, ``m_hat``, ``radius``, ``payload_mass_true`` and ``payload_mass_nominal``.
    Returns: the relative error at ``at`` seconds, the time from which it stays within
    0.5 %, the fraction of samples whose interval [m_hat - radius, m_hat + radius] holds the
    true mass, whether it held at every sample (the assumption the robust term's bounds rest
    on), whether the true mass is in the declared set [m~ (1 - r), m~ (1 + r)], and whether
    the projection was active.
    """
    t = np.asarray(log["t"], dtype=float)
    m_hat = np.asarray(log["m_hat"], dtype=float)
    radius = np.asarray(log["radius"], dtype=float)
    # The truth at every sample (a payload step changes it); older logs hold one value.
    m = np.asarray(log["payload_mass_true_at"], dtype=float) if "payload_mass_true_at" in log else (
        np.full(t.shape, float(log["payload_mass_true"]))
    )
    m_nom = float(log["payload_mass_nominal"])
    rel = np.abs(m_hat - m) / m
    k = min(int(np.searchsorted(t, at - 1e-12)), t.size - 1)
    bad = np.flatnonzero(rel > ESTIMATE_TOLERANCE)
    converged_at = float(t[0]) if bad.size == 0 else (float(t[bad[-1] + 1]) if bad[-1] + 1 < t.size else None)
    # Inside up to the regression's rounding (1e-9 kg on tens of kg).
    inside = np.abs(m_hat - m) <= radius + 1e-9 * m
    lo, hi = m_nom * (1.0 - relative_uncertainty), m_nom * (1.0 + relative_uncertainty)
    outside = np.flatnonzero(~inside)
    return {
        "true_mass": float(m[-1]),
        "relative_error_at": float(at),
        "relative_error": float(rel[k]),
        "converged_within_0.5%_from": converged_at,
        "inside_fraction": float(np.mean(inside)),
        "interval_holds": bool(inside.all()),
        "first_outside_time": None if outside.size == 0 else float(t[outside[0]]),
        "true_mass_in_declared_set": bool(np.all((lo <= m) & (m <= hi))),
        "projection_active": bool(np.any((m_hat <= lo * (1 + 1e-12)) | (m_hat >= hi * (1 - 1e-12)))),
        "final_m_hat": float(m_hat[-1]),
        "final_radius": float(radius[-1]),
    }
