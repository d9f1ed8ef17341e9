"""The paper's baseline: resolved acceleration control (Luh et al., 1980; Proposition 1).

eta = u_dd_d - 2 lambda e_dot - lambda^2 e in task space, xi the minimum-norm solution of
G xi = eta - Gdot phidot (Eq. 5, Proposition 1), T = I~ xi + N~ (Eq. 4). Nothing in it
keeps the small joints near nominal: the redundancy's null-space motion is undamped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mami_drake.control.common import solve_checked, task_eta
from mami_drake.control.gains import DEFAULT_Q_SCALE, FeedbackGains
from mami_drake.control.laws._validate import positive
from mami_drake.control.laws.base import LawOutput, register_law

__all__ = ["ResolvedAcceleration", "resolved_acceleration_law"]


def resolved_acceleration_law(step, desired: np.ndarray, lambda_e: float, t: float | None = None) -> np.ndarray:
    """Proposition 1 with the minimum-norm xi: xi = G^+ (eta - Gdot phidot), T = I~ xi + N~."""
    G = step.actual.G
    rhs = task_eta(step, desired, lambda_e) - step.actual.Gdot_phidot
    xi = G.T @ solve_checked(G @ G.T, rhs, "G G^T (Eq. 5)", t)
    return step.inertia @ xi + step.bias


@register_law
@dataclass(frozen=True)
class ResolvedAcceleration:
    """Settings of the resolved-acceleration baseline (Proposition 1)."""

    name: ClassVar[str] = "resolved_acceleration"
    label: ClassVar[str] = "resolved acceleration (Luh 1980)"
    augmented_error_law: ClassVar[bool] = False

    lambda_e: float = 10.0
    """Double closed-loop eigenvalue -lambda_e on the task error e [1/s] (Eq. 115: the
    section-3 law's actual-error channel, so both are compared at the same bandwidth)."""
    lambda_virtual: float = 5.0
    """Used only for the logged V: the e_bar channel's lambda of Eq. 116 [1/s]."""

    def __post_init__(self):
        positive(self, "lambda_e", "lambda_virtual")

    def feedback_gains(self, task_dim: int) -> FeedbackGains:
        return FeedbackGains((self.lambda_e,) * task_dim + (self.lambda_virtual,) * task_dim, DEFAULT_Q_SCALE)

    def build(self, model, *, true_model=None):
        return _Law(self)


class _Law:
    diagnostics = ()

    def __init__(self, settings: ResolvedAcceleration):
        self.settings = settings

    def __call__(self, step, desired, t):
        return LawOutput(resolved_acceleration_law(step, desired, self.settings.lambda_e, t))
