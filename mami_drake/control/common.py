"""What the augmented-error laws share: the augmented error, Sigma, T^s, and safe solves.

Every function takes one :class:`~mami_drake.mechanisms.base.ModelStep` of the
*controller's* model (the nominal payload: the paper's "~" quantities) and reads the
mechanism's sizes from it, so it runs on any macro-micro mechanism.
"""

from __future__ import annotations

import numpy as np

from mami_drake.control.gains import FeedbackGains
from mami_drake.kernels.jit import njit
from mami_drake.kernels.linalg import SINGULARITY_RATIO as _KERNEL_SINGULARITY_RATIO
from mami_drake.kernels.linalg import mv, solve_checked_vec
from mami_drake.mechanisms.base import ModelStep

__all__ = [
    "AssumptionViolation",
    "SingularJacobianError",
    "SINGULARITY_RATIO",
    "solve_checked",
    "augmented_error",
    "commanded_acceleration",
    "augmented",
    "sigma_kernel",
    "stabilizing",
]


class AssumptionViolation(RuntimeError):
    """An assumption of Theorem 1 fails at a state (e.g. Assumption 1: alpha <= 0)."""


class SingularJacobianError(RuntimeError):
    """G~ (Eq. 38) or a task Jacobian is singular at the current state."""


SINGULARITY_RATIO = 1e-12
"""A Jacobian counts as singular when |det A| / prod_i ||row_i(A)|| (Hadamard's ratio, 1
for orthogonal rows, 0 for dependent ones) falls below this. At the parallel mechanism's
home G~ has ratio ~2e-4; 1e-12 is where a double-precision solve has lost all but ~4
significant digits."""
assert _KERNEL_SINGULARITY_RATIO == SINGULARITY_RATIO


def solve_checked(A, b, what: str, t: float | None):
    """A^-1 b, or a :class:`SingularJacobianError` naming ``what`` and the time."""
    try:
        ratio = abs(np.linalg.det(A)) / np.prod(np.linalg.norm(A, axis=1))
        if not ratio >= SINGULARITY_RATIO:  # also catches NaN
            raise np.linalg.LinAlgError
        return np.linalg.solve(A, b)
    except np.linalg.LinAlgError:
        when = "" if t is None else f" at t={t:.4g} s"
        raise SingularJacobianError(
            f"{what} is singular{when} (condition number {np.linalg.cond(A):.3g})"
        ) from None


def augmented_error(step: ModelStep, desired: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """eps = (f(phi) - u_d, f(phi_l, phi_s0) - u_d) and its rate (Eqs. 33, 35).

    ``desired`` = (u_d, u_d_dot, u_d_ddot), task_dim each.
    """
    m = step.task_dim
    u_d, u_d_dot = desired[0:m], desired[m : 2 * m]
    eps = np.concatenate([step.actual.u - u_d, step.virtual.u - u_d])
    eps_dot = np.concatenate([step.actual.u_dot - u_d_dot, step.virtual.u_dot - u_d_dot])
    return eps, eps_dot


def commanded_acceleration(
    step: ModelStep, desired: np.ndarray, gains: FeedbackGains, t: float | None = None, *, error=None
) -> np.ndarray:
    """Sigma = G~^-1 (K_v eps_dot + K_p eps - H~ phidot + (u_dd_d, u_dd_d)) (Eq. 74), by
    :func:`sigma_kernel`.

    ``error`` = (eps, eps_dot) if already computed. K_p, K_v are diagonal (Eqs. 110-111).
    """
    m = step.task_dim
    eps, eps_dot = augmented_error(step, desired) if error is None else error
    x = np.concatenate([eps, eps_dot])
    sigma, ok = sigma_kernel(np.asarray(gains.lambdas, dtype=float), np.ascontiguousarray(step.G_tilde),
                             np.asarray(step.H_tilde_phidot, dtype=float), x, np.asarray(desired, dtype=float), m)
    if not ok:
        solve_checked(step.G_tilde, np.zeros(2 * m), "G~ (Eq. 38)", t)  # raises, naming G~ and the time
    return sigma


# ------------------------------------------------------------------ the kernels' forms
@njit(cache=True, inline="always")
def augmented(U, Ud, desired, m):
    """x = (eps, eps_dot) (Eqs. 33, 35) from U = (u, u_hat), Ud = (u_dot, u_hat_dot)."""
    x = np.empty(4 * m)
    for i in range(m):
        x[i] = U[i] - desired[i]
        x[m + i] = U[m + i] - desired[i]
        x[2 * m + i] = Ud[i] - desired[m + i]
        x[3 * m + i] = Ud[m + i] - desired[m + i]
    return x


@njit(cache=True, inline="always")
def sigma_kernel(lam, Gt, H, x, desired, m):
    """(Sigma, ok) of Eq. 74 with K_v = -2 lambda, K_p = -lambda^2 (Eqs. 110-111)."""
    k = 2 * m
    rhs = np.empty(k)
    for i in range(k):
        rhs[i] = (-2.0 * lam[i]) * x[k + i] + (-(lam[i] ** 2)) * x[i] - H[i]
    for i in range(m):
        rhs[i] += desired[2 * m + i]
        rhs[m + i] += desired[2 * m + i]
    return solve_checked_vec(Gt, rhs)


@njit(cache=True, inline="always")
def stabilizing(lam, Gt, H, inertia, bias, x, desired, m):
    """(ok, T^s, Sigma) (Eqs. 74, 86-87)."""
    sigma, ok = sigma_kernel(lam, Gt, H, x, desired, m)
    return ok, bias + mv(inertia, sigma), sigma
