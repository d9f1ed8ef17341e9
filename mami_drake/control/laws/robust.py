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
from dataclasses import dataclass
from typing import ClassVar

import numpy as np
from pydrake.math import RealContinuousLyapunovEquation

from mami_drake.control.common import AssumptionViolation, augmented_error, stabilizing_torque
from mami_drake.control.gains import DEFAULT_Q_SCALE, FeedbackGains
from mami_drake.control.laws.base import LawOutput, register_law
from mami_drake.mechanisms.base import ModelStep

__all__ = ["Robust", "RobustTerms", "robust_torque", "ROBUST_FORMS", "BOUND_MODES"]

ROBUST_FORMS = ("weighted", "paper")
BOUND_MODES = ("oracle", "interval")


@register_law
@dataclass(frozen=True)
class Robust:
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

    lambdas: tuple[float, ...] = (10.0, 10.0, 10.0, 5.0, 5.0, 5.0)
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
        return RobustLaw(self, model, true_model)


class RobustLaw:
    """T^s + T^r on one mechanism; returns T^r and the bound functions as diagnostics."""

    def __init__(self, settings: Robust, model, true_model=None):
        self.settings = settings
        self.model = model
        self.gains = settings.feedback_gains(model.task_dim)
        self.P = RealContinuousLyapunovEquation(self.gains.A_hat, self.gains.Q)  # Eq. 85
        # The oracle's true plant differs from the model only in the payload mass, and
        # I*, N are affine in it (the payload sensitivity): I = I~ + dm I_m.
        self._oracle_dm = None if true_model is None else true_model.payload_mass - model.payload_mass
        self.diagnostics = (
            ("torque_robust", model.n_phi),
            ("alpha", 1),
            ("beta", 1),
            ("gamma", 1),
            ("delta", 1),
            ("z_norm", 1),
        )

    def __call__(self, step: ModelStep, desired, t):
        eps, eps_dot = augmented_error(step, desired)
        x = np.concatenate([eps, eps_dot])
        T_s, sigma = stabilizing_torque(step, desired, self.gains, t, error=(eps, eps_dot))
        I_m, N_m = self.model.payload_sensitivity(step)
        true_step = None
        mass_derivative = None
        if self.settings.bounds == "oracle":
            dm = self._oracle_dm
            true_step = ModelStep(
                step.actual, step.virtual, step.inertia + dm * I_m, step.bias + dm * N_m, step.phidot, step.v
            )
        else:
            mass_derivative = (I_m, N_m)
        rt = robust_torque(
            step,
            sigma,
            x,
            self.P,
            self.settings,
            true_step=true_step,
            mass_derivative=mass_derivative,
            nominal_plate_mass=self.model.payload_mass,
            t=t,
        )
        return LawOutput(
            T_s + rt.torque,
            {
                "torque_robust": rt.torque,
                "alpha": rt.alpha,
                "beta": rt.beta,
                "gamma": rt.gamma,
                "delta": rt.delta,
                "z_norm": rt.z_norm,
            },
        )


def _gerschgorin_lower(A: np.ndarray) -> float:
    """inf of the union of Gerschgorin discs of a real matrix (Eqs. 106-108)."""
    radii = np.sum(np.abs(A), axis=1) - np.abs(np.diag(A))
    return float(np.min(np.diag(A) - radii))


@dataclass
class RobustTerms:
    """T^r (phi's order) with the bound functions it used (Eqs. 79, 91, 96, 105, 107)."""

    torque: np.ndarray
    alpha: float
    beta: float
    gamma: float
    delta: float
    z_norm: float


def robust_torque(
    step: ModelStep,
    sigma: np.ndarray,
    x: np.ndarray,
    P: np.ndarray,
    settings: Robust,
    *,
    true_step: ModelStep | None = None,
    mass_derivative: tuple[np.ndarray, np.ndarray] | None = None,
    nominal_plate_mass: float | None = None,
    t: float | None = None,
) -> RobustTerms:
    """T^r and its bound functions (Eqs. 79, 88-91, 96, 105, 107; docs/paper-errata.md §3.9).

    Args:
        step: the controller's model at the state (I~ = step.inertia, N~ = step.bias).
        sigma: Sigma of Eq. 74; x: (eps, eps_dot); P: Lyapunov matrix of Eq. 85.
        true_step: the true plant's model at the state (oracle bounds).
        mass_derivative: (I_m, N_m), the derivatives of I* and N w.r.t. the plate mass
            (interval bounds; I* and N are affine in it).
        nominal_plate_mass: m~ (interval bounds).

    Raises:
        AssumptionViolation: alpha <= 0 (Assumption 1 fails); the message names the time
            and the value.
    """
    n = step.n_phi
    I_nom = step.inertia
    w = step.G_tilde.T @ (P @ x)[x.size // 2 :]  # G~^T B^T P x, the vector of Eq. 91
    beta = gamma = delta = 0.0
    weighted = settings.form == "weighted"
    L = np.linalg.cholesky(I_nom) if weighted else None
    if settings.bounds == "oracle":
        if true_step is None:
            raise ValueError("oracle bounds need the true plant's model (true_step)")
        I_true = true_step.inertia
        dI = I_true - I_nom
        dN = true_step.bias - step.bias
        if weighted:
            # S = L^T I^-1 L; gamma_w = ||L^T I^-1 dI||_F, delta_w = ||L^T I^-1 dN||.
            Iinv_L = np.linalg.solve(I_true, L)
            S = L.T @ Iinv_L
            alpha = _gerschgorin_lower(S)
            LtIinv = Iinv_L.T  # (I^-1 L)^T = L^T I^-1 (I symmetric)
            gamma = float(np.linalg.norm(LtIinv @ dI, "fro"))
            delta = float(np.linalg.norm(LtIinv @ dN))
        else:
            IinvdI = np.linalg.solve(I_true, dI)
            Gamma = -0.5 * (IinvdI + IinvdI.T)  # Eq. 70
            alpha = _gerschgorin_lower(np.eye(n) + Gamma)  # Eq. 107
            gamma = float(np.linalg.norm(IinvdI, "fro"))  # Eq. 105
            delta = float(np.linalg.norm(np.linalg.solve(I_true, dN)))  # Eq. 96
        if alpha > 0:
            beta = (gamma * np.linalg.norm(sigma) + delta) / alpha  # Eq. 79
    else:
        if mass_derivative is None or nominal_plate_mass is None:
            raise ValueError("interval bounds need (I_m, N_m) and the nominal plate mass")
        I_m, N_m = mass_derivative
        r = settings.relative_mass_uncertainty
        m_nom = nominal_plate_mass
        if weighted:
            # eig(S) in [1/(1+r), 1/(1-r)] for every m in the set (docs/theorem1.md).
            alpha = 1.0 / (1.0 + r)
            v = np.linalg.solve(L, I_m @ sigma + N_m)
            # ||L^T Omega|| <= r m~ ||L^-1 (I_m Sigma + N_m)|| / (1 - r) = alpha beta.
            gamma = r * m_nom * float(np.linalg.norm(np.linalg.solve(L, I_m), "fro")) / (1.0 - r)
            delta = r * m_nom * float(np.linalg.norm(np.linalg.solve(L, N_m))) / (1.0 - r)
            beta = r * m_nom * float(np.linalg.norm(v)) / ((1.0 - r) * alpha)
        else:
            # I^-1 dI = (m - m~) (I + (m - m~) K)^-1 K with K = I~^-1 I_m; for the whole
            # set ||I^-1 dI||_2 <= g = r m~ ||K|| / (1 - r m~ ||K||) when r m~ ||K|| < 1,
            # and sigma_min(I + Gamma) >= 1 - g.
            K = np.linalg.solve(I_nom, I_m)
            k = r * m_nom * float(np.linalg.norm(K, 2))
            if k >= 1.0:
                when = "" if t is None else f" at t={t:.4g} s"
                raise AssumptionViolation(
                    f"Assumption 1 of Theorem 1 fails{when}: no positive alpha holds for the whole set "
                    f"(paper form, interval bounds: r m~ ||I~^-1 I_m|| = {k:.3g} >= 1, so "
                    "sigma_min(I + Gamma) has no positive lower bound; docs/paper-errata.md §3.8)"
                )
            else:
                g = k / (1.0 - k)
                alpha = 1.0 - g
                gamma = g
                delta = r * m_nom * float(np.linalg.norm(np.linalg.solve(I_nom, N_m))) / (1.0 - k)
                if alpha > 0:
                    beta = (gamma * np.linalg.norm(sigma) + delta) / alpha
    if not alpha > 0:
        when = "" if t is None else f" at t={t:.4g} s"
        raise AssumptionViolation(
            f"Assumption 1 of Theorem 1 fails{when}: alpha = {alpha:.4g} <= 0 "
            f"({settings.form} form, {settings.bounds} bounds); beta would be negative and "
            "T^r positive feedback (docs/paper-errata.md §3.8)"
        )
    alpha_o = alpha
    if weighted:
        z = alpha_o * beta * np.linalg.solve(L, w)
        torque_dir = L
    else:
        z = alpha_o * beta * w  # Eq. 91
        torque_dir = I_nom  # Eq. 89
    z_norm = float(np.linalg.norm(z))
    sat = z if z_norm <= 1.0 else z / z_norm  # Eq. 90
    torque = -beta * (torque_dir @ sat)  # Eqs. 89 / docs/paper-errata.md §3.9
    return RobustTerms(torque, float(alpha), float(beta), float(gamma), float(delta), z_norm)
