"""What the augmented-error laws share: the augmented error, Sigma, T^s, and safe solves.

Every function takes one :class:`~mami_drake.mechanisms.base.ModelStep` of the
*controller's* model (the nominal payload: the paper's "~" quantities) and reads the
mechanism's sizes from it, so it runs on any macro-micro mechanism.
"""

from __future__ import annotations

import numpy as np

from mami_drake.control.gains import FeedbackGains
from mami_drake.mechanisms.base import ModelStep

__all__ = [
    "AssumptionViolation",
    "SingularJacobianError",
    "SINGULARITY_RATIO",
    "solve_checked",
    "augmented_error",
    "commanded_acceleration",
    "stabilizing_torque",
    "task_eta",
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
    """Sigma = G~^-1 (K_v eps_dot + K_p eps - H~ phidot + (u_dd_d, u_dd_d)) (Eq. 74).

    ``error`` = (eps, eps_dot) if already computed. K_p, K_v are diagonal (Eqs. 110-111).
    """
    m = step.task_dim
    eps, eps_dot = augmented_error(step, desired) if error is None else error
    u_dd_d = desired[2 * m : 3 * m]
    rhs = gains.kv_diagonal * eps_dot + gains.kp_diagonal * eps - step.H_tilde_phidot
    rhs[:m] += u_dd_d
    rhs[m:] += u_dd_d
    return solve_checked(step.G_tilde, rhs, "G~ (Eq. 38)", t)


def stabilizing_torque(
    step: ModelStep, desired: np.ndarray, gains: FeedbackGains, t: float | None = None, *, error=None
) -> tuple[np.ndarray, np.ndarray]:
    """(T^s, Sigma) with T^s = N~ + I~ Sigma (Eqs. 86-87)."""
    sigma = commanded_acceleration(step, desired, gains, t, error=error)
    return step.bias + step.inertia @ sigma, sigma


def task_eta(step: ModelStep, desired: np.ndarray, lambda_e: float) -> np.ndarray:
    """eta = u_dd_d - 2 lambda e_dot - lambda^2 e (the resolved-acceleration task law)."""
    m = step.task_dim
    e = step.actual.u - desired[0:m]
    e_dot = step.actual.u_dot - desired[m : 2 * m]
    return desired[2 * m : 3 * m] - 2.0 * lambda_e * e_dot - lambda_e**2 * e
