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
from pydrake.math import RealContinuousLyapunovEquation

from mami_drake.control.common import augmented_error, stabilizing_torque
from mami_drake.control.estimation import ESTIMATE_SIZE, EstimatorSettings, PayloadEstimator
from mami_drake.control.gains import DEFAULT_Q_SCALE, FeedbackGains
from mami_drake.control.laws.base import LawOutput, register_law
from mami_drake.control.laws.robust import Robust, robust_torque
from mami_drake.mechanisms.base import ModelStep

__all__ = ["Adaptive", "AdaptiveLaw"]


@register_law
@dataclass(frozen=True)
class Adaptive:
    """Settings of the adaptive controller (docs/adaptive.md)."""

    name: ClassVar[str] = "adaptive"
    label: ClassVar[str] = "adaptive (estimate + robust)"
    augmented_error_law: ClassVar[bool] = True
    hold_compensation_default: ClassVar[bool] = True

    lambdas: tuple[float, ...] = (10.0, 10.0, 10.0, 5.0, 5.0, 5.0)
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
        return AdaptiveLaw(self, model)

    def make_estimator(self, model, *, period: float, offset: float = 0.0) -> PayloadEstimator:
        """The estimator this law reads (sampled at the control period, at the hold's instants)."""
        return PayloadEstimator(
            model=model, period=period, relative_mass_uncertainty=self.relative_mass_uncertainty,
            settings=self.estimator, offset=offset,
        )


@dataclass(frozen=True)
class _IntervalBounds:
    """What :func:`robust_torque` reads of a Robust setting: the weighted form with interval
    bounds of relative radius r (built each sample, without Robust's validation)."""

    relative_mass_uncertainty: float
    form: str = "weighted"
    bounds: str = "interval"


class AdaptiveLaw:
    """T^s on the model at m_hat plus T^r with interval bounds of radius rho about m_hat."""

    inputs = (("payload_estimate", ESTIMATE_SIZE),)

    def __init__(self, settings: Adaptive, model):
        self.settings = settings
        self.model = model
        self.gains = settings.feedback_gains(model.task_dim)
        self.P = RealContinuousLyapunovEquation(self.gains.A_hat, self.gains.Q)  # Eq. 85
        self.m_nominal = float(model.payload_mass)
        self.diagnostics = (
            ("torque_robust", model.n_phi),
            ("m_hat", 1),
            ("radius", 1),
            ("alpha", 1),
            ("beta", 1),
            ("z_norm", 1),
        )

    def __call__(self, step: ModelStep, desired, t, *, payload_estimate):
        m_hat, radius = (float(v) for v in payload_estimate)
        if not (math.isfinite(m_hat) and m_hat > 0 and math.isfinite(radius) and radius >= 0):
            raise ValueError(f"payload estimate (m_hat, radius) = ({m_hat!r}, {radius!r}) at t={t:.4g} s")
        I_m, N_m = self.model.payload_sensitivity(step)
        dm = m_hat - self.m_nominal
        # Certainty equivalence: the model at m_hat (I*, N affine in m).
        step_hat = ModelStep(
            step.actual, step.virtual, step.inertia + dm * I_m, step.bias + dm * N_m, step.phidot, step.v
        )
        eps, eps_dot = augmented_error(step_hat, desired)
        x = np.concatenate([eps, eps_dot])
        T_s, sigma = stabilizing_torque(step_hat, desired, self.gains, t, error=(eps, eps_dot))
        # The radius the robust term covers, relative to the estimate (0 < r' < 1).
        r = min(max(radius / m_hat, 1e-12), 1.0 - 1e-9)
        bounds = _IntervalBounds(relative_mass_uncertainty=r)
        rt = robust_torque(
            step_hat, sigma, x, self.P, bounds, mass_derivative=(I_m, N_m), nominal_plate_mass=m_hat, t=t
        )
        torque = T_s + rt.torque
        return LawOutput(
            torque,
            {
                "torque_robust": rt.torque,
                "m_hat": m_hat,
                "radius": radius,
                "alpha": rt.alpha,
                "beta": rt.beta,
                "z_norm": rt.z_norm,
            },
            acceleration=np.linalg.solve(step_hat.inertia, torque - step_hat.bias),
        )
