"""The paper's baseline: resolved acceleration control (Luh et al., 1980; Proposition 1).

eta = u_dd_d - 2 lambda e_dot - lambda^2 e in task space, xi the minimum-norm solution of
G xi = eta - Gdot phidot (Eq. 5, Proposition 1), T = I~ xi + N~ (Eq. 4). Nothing in it
keeps the small joints near nominal: the redundancy's null-space motion is undamped.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mami_drake.control.laws.base import KernelLaw, register_law
from mami_drake.control.laws.params import LI_NDIAG, LawKernel, law_own
from mami_drake.control.laws.task_space import TS_LAMBDA_E, TaskSpaceSettings, task_error_law, task_space_parameters
from mami_drake.kernels.jit import OK, SINGULAR_JACOBIAN, njit
from mami_drake.kernels.linalg import mm, mv, solve_checked_vec

__all__ = ["ResolvedAcceleration", "resolved_acceleration_kernel"]


@njit(cache=True)
def resolved_acceleration_kernel(LF, LI, Gt, U, Ud, H, inertia, bias, I_m, N_m, h_ll, desired, m_hat, radius):
    """Proposition 1 with the minimum-norm xi: xi = G^+ (eta - Gdot phidot), T = I~ xi + N~
    (Eqs. 4-5; see params.KERNEL_ARGUMENTS)."""
    m = U.size // 2
    G = np.ascontiguousarray(Gt[:m])
    e, e_dot, eta = task_error_law(U, Ud, desired, law_own(LF, m, TS_LAMBDA_E), m)
    rhs = eta - H[:m]
    sol, ok = solve_checked_vec(mm(G, G.T), rhs)
    xi = mv(G.T, sol)
    return (OK if ok else SINGULAR_JACOBIAN), mv(inertia, xi) + bias, np.zeros(LI[LI_NDIAG]), np.zeros(0), 0.0


@register_law
@dataclass  # mutable: a scenario config, loaded by yaml_load_typed (mami_drake/scenario.py)
class ResolvedAcceleration(TaskSpaceSettings):
    """Settings of the resolved-acceleration baseline (Proposition 1)."""

    name: ClassVar[str] = "resolved_acceleration"
    label: ClassVar[str] = "resolved acceleration (Luh 1980)"
    augmented_error_law: ClassVar[bool] = False
    kernel: ClassVar[LawKernel] = LawKernel(
        resolved_acceleration_kernel, singular=("G G^T (Eq. 5)",), parameters=task_space_parameters
    )

    def build(self, model, *, true_model=None):
        return KernelLaw(self, model)
