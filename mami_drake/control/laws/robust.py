"""Theorem 1's robust controller: T = T^s + T^r (Eqs. 88-91).

Two forms of T^r, with w = G~^T B^T P x (the vector Eq. 91 multiplies):

``weighted`` (the default; docs/paper-errata.md §3.9)
    I~ = L L^T (Cholesky), z = alpha_o beta L^-1 w, T^r = -beta L sat(z), with
    alpha <= lambda_min(L^T I^-1 L) and alpha beta >= ||L^T Omega||: the Appendix's proof
    goes through line by line, for any mass ratio of the large and small joints.
``paper``
    Eqs. 88-91, 96, 105, 107 as printed: z = alpha_o beta w, T^r = -beta I~ sat(z). Assumption 1
    fails on the paper's own example (docs/paper-errata.md §3.8), which is refused.

and two ways to bound the uncertainty:

``oracle``
    the true plant's I*, N (what the paper's simulation evidently used);
``interval``
    every payload mass m with |m - m~| <= r m~, from the nominal model alone (deployable;
    docs/theorem1.md §6.1). I* and N are affine in m (the mechanism's payload sensitivity).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from mami_drake.control.common import augmented, stabilizing
from mami_drake.control.gains import DEFAULT_Q_SCALE, FeedbackGains
from mami_drake.control.laws.base import KernelLaw, LawSettingsBase, register_law
from mami_drake.control.laws.params import LI_NDIAG, LawKernel, law_lambdas, law_own, law_own_int, law_P
from mami_drake.kernels.jit import ASSUMPTION_VIOLATION, NOT_POSITIVE_DEFINITE, OK, SINGULAR_JACOBIAN, njit
from mami_drake.kernels.linalg import (
    cholesky,
    gerschgorin_lower,
    lower_solve_mat,
    lower_solve_vec,
    mm,
    mv,
    norm2,
    solve_mat,
    solve_vec,
    sym_max_eigenvalue,
)

__all__ = ["Robust", "robust_term", "robust_kernel", "ROBUST_FORMS", "BOUND_MODES"]

ROBUST_FORMS = ("weighted", "paper")
BOUND_MODES = ("oracle", "interval")


@register_law
@dataclass  # mutable: a scenario config, loaded by yaml_load_typed (mami_drake/scenario.py)
class Robust(LawSettingsBase):
    """Settings of Theorem 1's controller T^s + T^r.

    Attributes:
        lambdas, q_scale: the augmented-error gains (Eqs. 110-116) and the scale s of Q
            (Eq. 113) whose P (Eq. 85) the robust term uses.
        form: "weighted" or "paper" (see the module docstring).
        bounds: "oracle" or "interval".
        relative_mass_uncertainty: r of the interval set (0 < r < 1).
    """

    name: ClassVar[str] = "robust"
    label: ClassVar[str] = "robust $T^s+T^r$ (Thm. 1)"
    augmented_error_law: ClassVar[bool] = True
    kernel: ClassVar[LawKernel]

    lambdas: list[float] = field(default_factory=lambda: [10.0, 10.0, 10.0, 5.0, 5.0, 5.0])
    """One per component of eps = (e, e_bar) [1/s] (Eqs. 115-116)."""
    q_scale: float = DEFAULT_Q_SCALE
    """Scale s of Q (Eq. 113)."""
    form: str = "weighted"
    """"weighted" (docs/paper-errata.md §3.9) or "paper" (Eqs. 88-91 as printed)."""
    bounds: str = "oracle"
    """"oracle" (the true plant) or "interval" (the declared payload set)."""
    relative_mass_uncertainty: float = 0.2
    """r of the interval set: |m - m~| <= r m~ (section 3.4: 20 %)."""

    def __post_init__(self):
        FeedbackGains(tuple(self.lambdas), self.q_scale)
        if self.form not in ROBUST_FORMS:
            raise ValueError(f"robust form must be one of {ROBUST_FORMS}, got {self.form!r}")
        if self.bounds not in BOUND_MODES:
            raise ValueError(f"bounds must be one of {BOUND_MODES}, got {self.bounds!r}")
        r = self.relative_mass_uncertainty
        if isinstance(r, bool) or not (isinstance(r, (int, float)) and math.isfinite(r) and 0 < r < 1):
            raise ValueError(f"relative_mass_uncertainty must be in (0, 1), got {r!r}")

    def feedback_gains(self, task_dim: int) -> FeedbackGains:
        return FeedbackGains(tuple(self.lambdas), self.q_scale)

    def build(self, model, *, true_model=None):
        if self.bounds == "oracle" and true_model is None:
            raise ValueError("the robust controller with oracle bounds needs the true plant's model")
        return KernelLaw(self, model, true_model=true_model)


@njit(cache=True, inline="always")
def robust_term(inertia, bias, Gt, P, x, sigma, form, bounds, r, m_nom, I_true, N_true, I_m, N_m):
    """T^r and its bound functions (Eqs. 79, 88-91, 96, 105, 107; docs/paper-errata.md §3.9):
    (status, T^r, alpha, beta, gamma, delta, z_norm, info).

    Args:
        inertia, bias: the controller's model at the state (I~, N~); Gt = G~.
        P: the Lyapunov matrix of Eq. 85; x = (eps, eps_dot); sigma: Sigma of Eq. 74.
        form: 0 weighted, 1 paper; bounds: 0 oracle, 1 interval.
        r, m_nom: the interval set |m - m~| <= r m~.
        I_true, N_true: the true plant's model at the state (oracle bounds).
        I_m, N_m: the derivatives of I* and N w.r.t. the payload mass (interval bounds; I* and N
            are affine in it).

    ``info`` on ASSUMPTION_VIOLATION: alpha, or (paper form, interval bounds) r m~ ||I~^-1 I_m||
    when it is >= 1 (no positive alpha holds for the whole set).
    """
    n = inertia.shape[0]
    k = x.size // 2
    Px = mv(P, x)
    w = mv(Gt.T, Px[k:])  # G~^T B^T P x, the vector of Eq. 91
    beta = 0.0
    gamma = 0.0
    delta = 0.0
    alpha = 0.0
    weighted = form == 0
    if weighted:
        L, ok = cholesky(inertia)
        if not ok:
            return NOT_POSITIVE_DEFINITE, np.zeros(n), 0.0, 0.0, 0.0, 0.0, 0.0, 0.0
    else:
        L = inertia  # not read on the paper form (its direction is I~ itself)
    if bounds == 0:
        dI = I_true - inertia
        dN = N_true - bias
        if weighted:
            # S = L^T I^-1 L; gamma_w = ||L^T I^-1 dI||_F, delta_w = ||L^T I^-1 dN||.
            Iinv_L, ok = solve_mat(I_true, L)
            if not ok:
                return SINGULAR_JACOBIAN, np.zeros(n), 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
            S = mm(L.T, Iinv_L)
            alpha = gerschgorin_lower(S)
            LtIinv = Iinv_L.T  # (I^-1 L)^T = L^T I^-1 (I symmetric)
            gamma = norm2(mm(LtIinv, dI))
            delta = norm2(mv(LtIinv, dN))
        else:
            IinvdI, ok = solve_mat(I_true, dI)
            if not ok:
                return SINGULAR_JACOBIAN, np.zeros(n), 0.0, 0.0, 0.0, 0.0, 0.0, 1.0
            Gamma = -0.5 * (IinvdI + IinvdI.T)  # Eq. 70
            alpha = gerschgorin_lower(np.eye(n) + Gamma)  # Eq. 107
            gamma = norm2(IinvdI)  # Eq. 105
            sd, ok = solve_vec(I_true, dN)
            delta = norm2(sd)  # Eq. 96
        if alpha > 0:
            beta = (gamma * norm2(sigma) + delta) / alpha  # Eq. 79
    else:
        if weighted:
            # eig(S) in [1/(1+r), 1/(1-r)] for every m in the set (docs/theorem1.md).
            alpha = 1.0 / (1.0 + r)
            v = lower_solve_vec(L, mv(I_m, sigma) + N_m)
            # ||L^T Omega|| <= r m~ ||L^-1 (I_m Sigma + N_m)|| / (1 - r) = alpha beta.
            gamma = r * m_nom * norm2(lower_solve_mat(L, I_m)) / (1.0 - r)
            delta = r * m_nom * norm2(lower_solve_vec(L, N_m)) / (1.0 - r)
            beta = r * m_nom * norm2(v) / ((1.0 - r) * alpha)
        else:
            # I^-1 dI = (m - m~) (I + (m - m~) K)^-1 K with K = I~^-1 I_m; for the whole
            # set ||I^-1 dI||_2 <= g = r m~ ||K|| / (1 - r m~ ||K||) when r m~ ||K|| < 1,
            # and sigma_min(I + Gamma) >= 1 - g.
            K, ok = solve_mat(inertia, I_m)
            if not ok:
                return SINGULAR_JACOBIAN, np.zeros(n), 0.0, 0.0, 0.0, 0.0, 0.0, 2.0
            kk = r * m_nom * math.sqrt(max(sym_max_eigenvalue(mm(K.T, K)), 0.0))
            if kk >= 1.0:
                return ASSUMPTION_VIOLATION, np.zeros(n), 0.0, 0.0, 0.0, 0.0, 0.0, kk
            g = kk / (1.0 - kk)
            alpha = 1.0 - g
            gamma = g
            sd, ok = solve_vec(inertia, N_m)
            delta = r * m_nom * norm2(sd) / (1.0 - kk)
            if alpha > 0:
                beta = (gamma * norm2(sigma) + delta) / alpha
    if not alpha > 0:
        return ASSUMPTION_VIOLATION, np.zeros(n), alpha, beta, gamma, delta, 0.0, alpha
    if weighted:
        zz = alpha * beta * lower_solve_vec(L, w)
        direction = L
    else:
        zz = alpha * beta * w  # Eq. 91
        direction = inertia  # Eq. 89
    z_norm = norm2(zz)
    sat = zz if z_norm <= 1.0 else zz / z_norm  # Eq. 90
    torque = -beta * mv(direction, sat)  # Eqs. 89 / docs/paper-errata.md §3.9
    return OK, torque, alpha, beta, gamma, delta, z_norm, 0.0


# The robust law's own floats and ints in LF / LI (its ``LawKernel.parameters``), named in order.
R_RELATIVE_UNCERTAINTY, R_NOMINAL_MASS, R_ORACLE_DM = range(3)
R_FORM, R_BOUNDS = range(2)


def robust_parameters(settings, model, true_model):
    """The robust law's own settings: floats (r, m~, the oracle's payload offset m - m~), ints
    (form: 1 paper, 0 weighted; bounds: 0 oracle, 1 interval)."""
    dm = 0.0 if true_model is None else float(true_model.payload_mass) - float(model.payload_mass)
    floats = (float(settings.relative_mass_uncertainty), float(model.payload_mass), dm)
    return floats, (1 if settings.form == "paper" else 0, 0 if settings.bounds == "oracle" else 1)


@njit(cache=True)
def robust_kernel(LF, LI, Gt, U, Ud, H, inertia, bias, I_m, N_m, h_ll, desired, m_hat, radius):
    """Theorem 1's T^s + T^r (see params.KERNEL_ARGUMENTS); diagnostics (T^r, alpha, beta,
    gamma, delta, z_norm). The oracle's true plant differs from the model only in the payload
    mass, and I*, N are affine in it: I = I~ + dm I_m, N = N~ + dm N_m."""
    m = U.size // 2
    n = inertia.shape[0]
    diag = np.zeros(LI[LI_NDIAG])
    none = np.zeros(0)
    x = augmented(U, Ud, desired, m)
    ok, T_s, sigma = stabilizing(law_lambdas(LF, m), Gt, H, inertia, bias, x, desired, m)
    if not ok:
        return SINGULAR_JACOBIAN, T_s, diag, none, 0.0
    dm = law_own(LF, m, R_ORACLE_DM)
    I_true = inertia + dm * I_m
    N_true = bias + dm * N_m
    status, T_r, alpha, beta, gamma, delta, z_norm, info = robust_term(
        inertia, bias, Gt, law_P(LF, m), x, sigma, law_own_int(LI, R_FORM), law_own_int(LI, R_BOUNDS),
        law_own(LF, m, R_RELATIVE_UNCERTAINTY), law_own(LF, m, R_NOMINAL_MASS), I_true, N_true, I_m, N_m,
    )
    diag[:n] = T_r
    diag[n], diag[n + 1], diag[n + 2], diag[n + 3], diag[n + 4] = alpha, beta, gamma, delta, z_norm
    return status, T_s + T_r, diag, none, info


Robust.kernel = LawKernel(
    robust_kernel,
    diagnostics=(("torque_robust", "n"), ("alpha", 1), ("beta", 1), ("gamma", 1), ("delta", 1), ("z_norm", 1)),
    singular=("G~ (Eq. 38)", "the true plant's I* (oracle bounds)", "I~"),
    parameters=robust_parameters,
)
