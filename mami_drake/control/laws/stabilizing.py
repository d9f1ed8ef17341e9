"""The augmented-error feedback linearization T^s alone (Eqs. 29-60, 86-87).

T^s = N~ + I~ Sigma with Sigma = G~^-1 (K_v eps_dot + K_p eps - H~ phidot + (u_dd_d, u_dd_d))
(Eq. 74): exact on an exact model, with the closed-loop error dynamics eps_dd = K_v eps_dot
+ K_p eps (double eigenvalues -lambda_i, Eqs. 110-111 with the sign corrected).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

import numpy as np

from mami_drake.control.common import augmented, stabilizing
from mami_drake.control.gains import DEFAULT_Q_SCALE, FeedbackGains
from mami_drake.control.laws.base import KernelLaw, LawSettingsBase, register_law
from mami_drake.control.laws.params import LI_NDIAG, LawKernel, law_lambdas
from mami_drake.kernels.jit import OK, SINGULAR_JACOBIAN, njit

__all__ = ["Stabilizing", "stabilizing_kernel"]


@register_law
@dataclass  # mutable: a scenario config, loaded by yaml_load_typed (mami_drake/scenario.py)
class Stabilizing(LawSettingsBase):
    """Settings of T^s alone (Eq. 86)."""

    name: ClassVar[str] = "stabilizing"
    label: ClassVar[str] = "$T^s$ alone (Eq. 86)"
    augmented_error_law: ClassVar[bool] = True
    kernel: ClassVar[LawKernel]

    lambdas: list[float] = field(default_factory=lambda: [10.0, 10.0, 10.0, 5.0, 5.0, 5.0])
    """One per component of eps = (e, e_bar) [1/s] (Eqs. 115-116)."""
    q_scale: float = DEFAULT_Q_SCALE
    """Scale s of Q (Eq. 113): only the logged V and the Theorem 1 check use it."""

    def __post_init__(self):
        FeedbackGains(tuple(self.lambdas), self.q_scale)

    def feedback_gains(self, task_dim: int) -> FeedbackGains:
        return FeedbackGains(tuple(self.lambdas), self.q_scale)

    def build(self, model, *, true_model=None):
        return KernelLaw(self, model)


@njit(cache=True)
def stabilizing_kernel(LF, LI, Gt, U, Ud, H, inertia, bias, I_m, N_m, h_ll, desired, m_hat, radius):
    """T^s = N~ + I~ Sigma (Eqs. 74, 86-87; see params.KERNEL_ARGUMENTS)."""
    m = U.size // 2
    x = augmented(U, Ud, desired, m)
    ok, T, sigma = stabilizing(law_lambdas(LF, m), Gt, H, inertia, bias, x, desired, m)
    return (OK if ok else SINGULAR_JACOBIAN), T, np.zeros(LI[LI_NDIAG]), np.zeros(0), 0.0


Stabilizing.kernel = LawKernel(stabilizing_kernel)
