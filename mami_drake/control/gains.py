"""Gains of the control laws (Eqs. 58-60, 84-85, 110-116), as frozen dataclasses.

The gains are sized by the task: the augmented error eps = (e, e_bar) has 2 task_dim
components (6 for the planar task x, y, theta), one double eigenvalue -lambda_i each.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

__all__ = ["DEFAULT_Q_SCALE", "MAX_Q_SCALE", "FeedbackGains", "TaskGains"]

DEFAULT_Q_SCALE = 2e4
"""The default scale s of Q (Eq. 113): the largest scale at which, at 1 kHz and +-20 %
payload error on the parallel mechanism, ||z|| never saturates (no chattering); see the
README's trade-off. The laws without a robust term use it only for the logged V."""

MAX_Q_SCALE = 1e12
"""The largest scale s of Q accepted: a bound on nonsense, not a tuning limit. The robust term
saturates z, proportional to s (z = alpha_o beta L^-1 G~^T B^T P x, P proportional to s), so its
linear zone in the error shrinks as 1/s; ||z|| already saturates (chatters) above the default
2e4 (README trade-off), and at 1e12 the zone is 5e7 times narrower still."""


@dataclass(frozen=True)
class FeedbackGains:
    """Gains of the augmented-error law (Eqs. 58-60, 84-85, 110-116).

    The augmented error eps = (e, e_bar) has 6 components; component i gets the double
    closed-loop eigenvalue -lambda_i. A_hat = [[0, I], [K_p, K_v]] (Eqs. 60, 84) with

        K_p = diag(-lambda_i^2)   (Eq. 110)
        K_v = diag(-2 lambda_i)   (Eq. 111 with its sign corrected, docs/paper-errata.md §3.1:
                                   the printed +2 lambda_i gives eigenvalue +lambda_i)

    and the Lyapunov weight Q = q_scale * blockdiag(diag(lambda_i), I) (Eq. 113; the
    scale s of docs/paper-errata.md §3.6, 1 reproduces the paper).
    """

    lambdas: tuple[float, ...] = (10.0, 10.0, 10.0, 5.0, 5.0, 5.0)
    """One per component of eps = (e, e_bar): for the planar task, lambda_1..3 = 10 on e
    and lambda_4..6 = 5 on e_bar [1/s] (Eqs. 115-116)."""
    q_scale: float = 1.0
    """Scale s of Q (Eq. 113); P scales with it (docs/paper-errata.md §3.6)."""

    def __post_init__(self):
        lam = np.asarray(self.lambdas, dtype=float)
        if lam.ndim != 1 or lam.size < 2 or lam.size % 2 or not np.all(np.isfinite(lam)) or np.any(lam <= 0):
            raise ValueError(
                "lambdas must be 2 task_dim positive finite numbers (one per component of the "
                f"augmented error), got {self.lambdas!r}"
            )
        q = self.q_scale
        if isinstance(q, bool) or not (isinstance(q, (int, float)) and math.isfinite(q) and 0 < q <= MAX_Q_SCALE):
            raise ValueError(f"q_scale must be positive and finite, at most {MAX_Q_SCALE:g} (Eq. 113's s), got {q!r}")

    @functools.cached_property
    def kp_diagonal(self) -> np.ndarray:
        """The diagonal of K_p, -lambda_i^2 (Eq. 110)."""
        return -np.asarray(self.lambdas, dtype=float) ** 2

    @functools.cached_property
    def kv_diagonal(self) -> np.ndarray:
        """The diagonal of K_v, -2 lambda_i (Eq. 111, sign corrected)."""
        return -2.0 * np.asarray(self.lambdas, dtype=float)

    @property
    def K_p(self) -> np.ndarray:
        """diag(-lambda_i^2) (Eq. 110)."""
        return np.diag(-np.asarray(self.lambdas) ** 2)

    @property
    def K_v(self) -> np.ndarray:
        """diag(-2 lambda_i) (Eq. 111, sign corrected: docs/paper-errata.md §3.1)."""
        return np.diag(-2.0 * np.asarray(self.lambdas))

    @property
    def A_hat(self) -> np.ndarray:
        """[[0, I], [K_p, K_v]] (Eqs. 60, 84): Hurwitz, double eigenvalues -lambda_i."""
        n = len(self.lambdas)
        return np.block([[np.zeros((n, n)), np.eye(n)], [self.K_p, self.K_v]])

    @property
    def Q(self) -> np.ndarray:
        """q_scale * blockdiag(diag(lambda_i), I) (Eq. 113)."""
        n = len(self.lambdas)
        return self.q_scale * np.block(
            [[np.diag(self.lambdas), np.zeros((n, n))], [np.zeros((n, n)), np.eye(n)]]
        )


@dataclass(frozen=True)
class TaskGains:
    """Gains of the 3-dof task-space laws (resolved acceleration, Eqs. 5-6, 11-12).

    eta = u_dd_d - K_v (u_dot - u_dot_d) - K_p (u - u_d), with positive gains here
    (the paper's sign convention for Eq. 11-12 uses u_d - u); the defaults give the
    double eigenvalue -lambda = -10 of the section-3 law's actual-error channel, so
    baseline and augmented-error law are compared at the same bandwidth.
    """

    lambda_e: float = 10.0
    """Closed-loop double eigenvalue on the actual error e [1/s] (Eq. 115)."""
    lambda_virtual: float = 5.0
    """Double eigenvalue on the virtual error e_bar for Proposition 4 [1/s] (Eq. 116)."""

    def __post_init__(self):
        for name in ("lambda_e", "lambda_virtual"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be positive and finite, got {v!r}")
