"""The augmented-error feedback linearization T^s alone (Eqs. 29-60, 86-87).

T^s = N~ + I~ Sigma with Sigma = G~^-1 (K_v eps_dot + K_p eps - H~ phidot + (u_dd_d, u_dd_d))
(Eq. 74): exact on an exact model, with the closed-loop error dynamics eps_dd = K_v eps_dot
+ K_p eps (double eigenvalues -lambda_i, Eqs. 110-111 with the sign corrected).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

from mami_drake.control.common import stabilizing_torque
from mami_drake.control.gains import DEFAULT_Q_SCALE, FeedbackGains
from mami_drake.control.laws.base import register_law
from mami_drake.control.laws.task_space import FunctionLaw

__all__ = ["Stabilizing"]


@register_law
@dataclass(frozen=True)
class Stabilizing:
    """Settings of T^s alone (Eq. 86)."""

    name: ClassVar[str] = "stabilizing"
    label: ClassVar[str] = "$T^s$ alone (Eq. 86)"
    augmented_error_law: ClassVar[bool] = True

    lambdas: tuple[float, ...] = (10.0, 10.0, 10.0, 5.0, 5.0, 5.0)
    """One per component of eps = (e, e_bar) [1/s] (Eqs. 115-116)."""
    q_scale: float = DEFAULT_Q_SCALE
    """Scale s of Q (Eq. 113): only the logged V and the Theorem 1 check use it."""

    def __post_init__(self):
        FeedbackGains(tuple(self.lambdas), self.q_scale)

    def feedback_gains(self, task_dim: int) -> FeedbackGains:
        return FeedbackGains(tuple(self.lambdas), self.q_scale)

    def build(self, model, *, true_model=None):
        gains = self.feedback_gains(model.task_dim)

        def law(step, desired, settings, t):
            return stabilizing_torque(step, desired, gains, t)[0]

        return FunctionLaw(law, self)
