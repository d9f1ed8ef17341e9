"""The adaptive controller: certainty equivalence on an on-line payload estimate, plus a
robust term for what the estimate does not yet know (docs/adaptive.md).

The payload mass is the one unknown of the model. A
:class:`~mami_drake.control.estimation.PayloadEstimator` (wired beside the controller)
estimates it by least squares from the measured motion and the held torques, projected onto
the declared set [m~ (1 - r), m~ (1 + r)], with a radius rho that the data justify. This law
then

- evaluates T^s (Eq. 86) on the model at m_hat: I(m_hat) = I~ + (m_hat - m~) I_m, N likewise;
- adds the inertia-weighted robust term of Theorem 1 with interval bounds re-centred on
  m_hat, of relative radius rho / m_hat (docs/theorem1.md §6.1), so the Lyapunov argument holds
  whenever the true mass is within rho of m_hat; until the estimate is excited, rho is the
  declared set's radius, and the law is the deployable robust law.

It is evaluated at the middle of each hold by default (docs/hold_compensation.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from mami_drake.control.common import augmented, stabilizing
from mami_drake.control.estimation import EstimatorSettings, PayloadEstimator
from mami_drake.control.gains import DEFAULT_Q_SCALE, FeedbackGains
from mami_drake.control.laws.base import KernelLaw, LawSettingsBase, register_law
from mami_drake.control.laws.params import LI_NDIAG, LawKernel, law_lambdas, law_own, law_P
from mami_drake.control.laws.robust import Robust, robust_term
from mami_drake.kernels.jit import BAD_ESTIMATE, SINGULAR_JACOBIAN, njit
from mami_drake.kernels.linalg import solve_vec

__all__ = ["Adaptive", "adaptive_kernel"]


@register_law
@dataclass  # mutable: a scenario config, loaded by yaml_load_typed (mami_drake/scenario.py)
class Adaptive(LawSettingsBase):
    """Settings of the adaptive controller (docs/adaptive.md)."""

    name: ClassVar[str] = "adaptive"
    label: ClassVar[str] = "adaptive (estimate + robust)"
    augmented_error_law: ClassVar[bool] = True
    hold_compensation_default: ClassVar[bool] = True
    estimates_payload: ClassVar[bool] = True
    kernel: ClassVar[LawKernel]

    lambdas: list[float] = field(default_factory=lambda: [10.0, 10.0, 10.0, 5.0, 5.0, 5.0])
    """One per component of eps = (e, e_bar) [1/s] (Eqs. 115-116)."""
    q_scale: float = DEFAULT_Q_SCALE
    """Scale s of Q (Eq. 113) of the robust term and the logged V."""
    relative_mass_uncertainty: float = 0.2
    """r of the declared set: |m - m~| <= r m~ (section 3.4: 20 %)."""
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    """The payload estimator's settings."""

    def __post_init__(self):
        FeedbackGains(tuple(self.lambdas), self.q_scale)
        Robust(relative_mass_uncertainty=self.relative_mass_uncertainty)  # validates r
        if not isinstance(self.estimator, EstimatorSettings):
            raise ValueError(f"Adaptive.estimator must be EstimatorSettings, got {self.estimator!r}")

    def feedback_gains(self, task_dim: int) -> FeedbackGains:
        return FeedbackGains(tuple(self.lambdas), self.q_scale)

    def build(self, model, *, true_model=None):
        return KernelLaw(self, model)

    def make_estimator(self, model, *, period: float, offset: float = 0.0) -> PayloadEstimator:
        """The estimator this law reads (sampled at the control period, at the hold's instants)."""
        return PayloadEstimator(
            model=model, period=period, relative_mass_uncertainty=self.relative_mass_uncertainty,
            settings=self.estimator, offset=offset,
        )


# The adaptive law's own float in LF (its ``LawKernel.parameters``).
A_NOMINAL_MASS = 0


def adaptive_parameters(settings, model, true_model):
    """The adaptive law's own setting: the nominal payload mass m~ (the estimate's origin)."""
    return (float(model.payload_mass),), ()


@njit(cache=True)
def adaptive_kernel(LF, LI, Gt, U, Ud, H, inertia, bias, I_m, N_m, h_ll, desired, m_hat, radius):
    """T^s on the model at m_hat plus T^r with interval bounds of radius rho about m_hat (see
    params.KERNEL_ARGUMENTS); diagnostics (T^r, m_hat, radius, alpha, beta, z_norm); the
    acceleration it commands on the model at m_hat (for the hold compensation)."""
    m = U.size // 2
    n = inertia.shape[0]
    diag = np.zeros(LI[LI_NDIAG])
    none = np.zeros(0)
    if not (math.isfinite(m_hat) and m_hat > 0 and math.isfinite(radius) and radius >= 0):
        return BAD_ESTIMATE, np.zeros(n), diag, none, 0.0
    # Certainty equivalence: the model at m_hat (I*, N affine in m).
    dm = m_hat - law_own(LF, m, A_NOMINAL_MASS)
    I_hat = inertia + dm * I_m
    N_hat = bias + dm * N_m
    x = augmented(U, Ud, desired, m)
    ok, T_s, sigma = stabilizing(law_lambdas(LF, m), Gt, H, I_hat, N_hat, x, desired, m)
    if not ok:
        return SINGULAR_JACOBIAN, T_s, diag, none, 0.0
    # The radius the robust term covers, relative to the estimate (0 < r' < 1).
    r = min(max(radius / m_hat, 1e-12), 1.0 - 1e-9)
    status, T_r, alpha, beta, gamma, delta, z_norm, info = robust_term(
        I_hat, N_hat, Gt, law_P(LF, m), x, sigma, 0, 1, r, m_hat, I_hat, N_hat, I_m, N_m
    )
    torque = T_s + T_r
    diag[:n] = T_r
    diag[n], diag[n + 1], diag[n + 2], diag[n + 3], diag[n + 4] = m_hat, radius, alpha, beta, z_norm
    acc, ok = solve_vec(I_hat, torque - N_hat)
    return status, torque, diag, acc, info


Adaptive.kernel = LawKernel(
    adaptive_kernel,
    diagnostics=(("torque_robust", "n"), ("m_hat", 1), ("radius", 1), ("alpha", 1), ("beta", 1), ("z_norm", 1)),
    reads_estimate=True,
    singular=("G~ (Eq. 38)", "I* at m_hat", "I* at m_hat"),
    parameters=adaptive_parameters,
)
