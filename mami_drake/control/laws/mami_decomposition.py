"""Propositions 3-4: the macro-micro decomposition of section 2 (Eqs. 8-12).

Read so that the closed loop is well defined (docs/paper-errata.md §3.4):

* Eqs. 8 and 9 split the velocity-product term: xi_l takes only the large-joint term
  h_ll = Gdot phidot evaluated with phidot_s = 0; xi_s takes the rest.
* Eq. 12 uses the actual error e (as the left side of Eq. 15 requires), with positive
  gains: eta_s = -K_v,s e_dot - K_p,s e.
* Eq. 11 is implicit: u_hat_dd = G_hat_l xi_l + G_hat_dot phidot depends on xi_l. With
  b = 2 u_dd_d - K_v,l e_bar_dot - K_p,l e_bar - h_ll it reads xi_l = G_l^-1 (b - u_hat_dd),
  and substituting u_hat_dd gives the linear equation
  (I + G_hat_l G_l^-1) u_hat_dd = G_hat_l G_l^-1 b + G_hat_dot phidot, solved exactly here
  (the matrix is ~2 I near nominal, where G_hat_l ~ G_l).
* Then xi_s = G_s^-1 (eta_s - (Gdot phidot - h_ll)) and T = I~ xi + N~ (Eq. 4).

With G_hat_l = G_l the closed loop is e_bar_dd = -(K_v,l e_bar_dot + K_p,l e_bar)/2 and
e_dd + K_v,s e_dot + K_p,s e = e_bar_dd: a stable cascade. G_l and G_s must be square
(n_macro = n_micro = task_dim).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from mami_drake.control.common import solve_checked
from mami_drake.control.laws.base import register_law
from mami_drake.control.laws.task_space import FunctionLaw, TaskSpaceSettings

__all__ = ["MamiDecomposition", "mami_decomposition_law"]


def mami_decomposition_law(
    step, desired: np.ndarray, settings: MamiDecomposition, model, t: float | None = None
) -> np.ndarray:
    """Propositions 3-4 (Eqs. 8-12), see the module docstring."""
    lam_s, lam_l = settings.lambda_e, settings.lambda_virtual
    m, n_l = step.task_dim, step.n_macro
    G_l, G_s = step.actual.G_l, step.actual.G_s
    Gh_l = step.virtual.G_l
    e = step.actual.u - desired[0:m]
    e_dot = step.actual.u_dot - desired[m : 2 * m]
    eb = step.virtual.u - desired[0:m]
    eb_dot = step.virtual.u_dot - desired[m : 2 * m]
    u_dd_d = desired[2 * m : 3 * m]
    phidot_l_only = step.phidot.copy()
    phidot_l_only[n_l:] = 0.0
    h_ll = model.task_bias(step, phidot_l_only)
    b = 2.0 * u_dd_d - 2.0 * lam_l * eb_dot - lam_l**2 * eb - h_ll
    M = Gh_l @ solve_checked(G_l, np.eye(m), "G_l (Eq. 8)", t)
    u_hat_dd = solve_checked(np.eye(m) + M, M @ b + step.virtual.Gdot_phidot, "I + G_hat_l G_l^-1 (Eq. 11)", t)
    xi_l = solve_checked(G_l, b - u_hat_dd, "G_l (Eq. 8)", t)
    eta_s = -2.0 * lam_s * e_dot - lam_s**2 * e
    xi_s = solve_checked(G_s, eta_s - (step.actual.Gdot_phidot - h_ll), "G_s (Eq. 9)", t)
    xi = np.concatenate([xi_l, xi_s])
    return step.inertia @ xi + step.bias


@register_law
@dataclass(frozen=True)
class MamiDecomposition(TaskSpaceSettings):
    """Settings of the section-2 decomposition (Propositions 3-4): lambda_e on the actual
    error e, small-joint channel (Eqs. 12, 115); lambda_virtual on the virtual error e_bar,
    large-joint channel (Eqs. 11, 116)."""

    name: ClassVar[str] = "mami_decomposition"
    label: ClassVar[str] = "MAMI decomposition (Prop. 4)"
    augmented_error_law: ClassVar[bool] = False

    def build(self, model, *, true_model=None):
        if not (model.n_macro == model.n_micro == model.task_dim):
            raise ValueError(
                f"the MAMI decomposition needs square G_l and G_s (n_macro = n_micro = task_dim); "
                f"mechanism {model.name!r} has {model.n_macro}, {model.n_micro}, {model.task_dim}"
            )

        def law(step, desired, settings, t):
            return mami_decomposition_law(step, desired, settings, model, t)

        return FunctionLaw(law, self)
