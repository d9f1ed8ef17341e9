"""Proposition 2: the minimum-norm torque that realizes the task acceleration.

The minimum-norm T with G I~^-1 T = eta - Gdot phidot + G I~^-1 N~ (Eq. 7), for the
resolved-acceleration task law eta. The cheapest torque moves the light small joints.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mami_drake.control.laws.base import KernelLaw, register_law
from mami_drake.control.laws.params import LI_NDIAG, LawKernel, law_own
from mami_drake.control.laws.task_space import TS_LAMBDA_E, TaskSpaceSettings, task_error_law, task_space_parameters
from mami_drake.kernels.jit import OK, SINGULAR_JACOBIAN, njit
from mami_drake.kernels.linalg import mm, mv, solve_checked_vec, solve_mat

__all__ = ["MinimumTorque", "minimum_torque_kernel"]


@njit(cache=True)
def minimum_torque_kernel(LF, LI, Gt, U, Ud, H, inertia, bias, I_m, N_m, h_ll, desired, m_hat, radius):
    """Proposition 2: the minimum-norm T with G I~^-1 T = eta - Gdot phidot + G I~^-1 N~ (Eq. 7;
    see params.KERNEL_ARGUMENTS)."""
    m = U.size // 2
    n = inertia.shape[0]
    G = np.ascontiguousarray(Gt[:m])
    e, e_dot, eta = task_error_law(U, Ud, desired, law_own(LF, m, TS_LAMBDA_E), m)
    Iinv, ok0 = solve_mat(inertia, np.eye(n))
    A = mm(G, Iinv)
    rhs = eta - H[:m] + mv(A, bias)
    sol, ok = solve_checked_vec(mm(A, A.T), rhs)
    status = OK if (ok and ok0) else SINGULAR_JACOBIAN
    return status, mv(A.T, sol), np.zeros(LI[LI_NDIAG]), np.zeros(0), 1.0 if (ok0 and not ok) else 0.0


@register_law
@dataclass  # mutable: a scenario config, loaded by yaml_load_typed (mami_drake/scenario.py)
class MinimumTorque(TaskSpaceSettings):
    """Settings of Proposition 2's minimum-norm torque law."""

    name: ClassVar[str] = "minimum_torque"
    label: ClassVar[str] = "min-norm torque (Prop. 2)"
    augmented_error_law: ClassVar[bool] = False
    kernel: ClassVar[LawKernel] = LawKernel(
        minimum_torque_kernel, singular=("I~", "G I~^-1 G^T... (Eq. 7)"), parameters=task_space_parameters
    )

    def build(self, model, *, true_model=None):
        return KernelLaw(self, model)
