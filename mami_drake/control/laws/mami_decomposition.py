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

from mami_drake.control.laws.base import KernelLaw, register_law
from mami_drake.control.laws.params import LI_NDIAG, LI_NMACRO, LawKernel, law_own
from mami_drake.control.laws.task_space import (
    TS_LAMBDA_E,
    TS_LAMBDA_VIRTUAL,
    TaskSpaceSettings,
    task_error_law,
    task_space_parameters,
)
from mami_drake.kernels.jit import OK, SINGULAR_JACOBIAN, njit
from mami_drake.kernels.linalg import mm, mv, solve_checked_mat, solve_checked_vec

__all__ = ["MamiDecomposition", "mami_decomposition_kernel"]


@njit(cache=True)
def mami_decomposition_kernel(LF, LI, Gt, U, Ud, H, inertia, bias, I_m, N_m, h_ll, desired, m_hat, radius):
    """Propositions 3-4 (Eqs. 8-12), see the module docstring and params.KERNEL_ARGUMENTS."""
    m = U.size // 2
    nm = LI[LI_NMACRO]
    lam_e = law_own(LF, m, TS_LAMBDA_E)
    lam_v = law_own(LF, m, TS_LAMBDA_VIRTUAL)
    G = np.ascontiguousarray(Gt[:m])
    e, e_dot, eta = task_error_law(U, Ud, desired, lam_e, m)
    G_l = np.ascontiguousarray(G[:, :nm])
    G_s = np.ascontiguousarray(G[:, nm:])
    Gh_l = np.ascontiguousarray(Gt[m:, :nm])
    eb = U[m:] - desired[:m]
    eb_dot = Ud[m:] - desired[m : 2 * m]
    u_dd_d = desired[2 * m : 3 * m]
    b = 2.0 * u_dd_d - 2.0 * lam_v * eb_dot - lam_v**2 * eb - h_ll
    Gl_inv, ok1 = solve_checked_mat(G_l, np.eye(m))
    Mm = mm(Gh_l, Gl_inv)
    u_hat_dd, ok2 = solve_checked_vec(np.eye(m) + Mm, mv(Mm, b) + H[m:])
    xi_l, ok3 = solve_checked_vec(G_l, b - u_hat_dd)
    eta_s = -2.0 * lam_e * e_dot - lam_e**2 * e
    xi_s, ok4 = solve_checked_vec(G_s, eta_s - (H[:m] - h_ll))
    xi = np.concatenate((xi_l, xi_s))
    ok = ok1 and ok2 and ok3 and ok4
    info = 0.0 if not (ok1 and ok3) else (1.0 if not ok2 else 2.0)
    return (OK if ok else SINGULAR_JACOBIAN), mv(inertia, xi) + bias, np.zeros(LI[LI_NDIAG]), np.zeros(0), info


@register_law
@dataclass  # mutable: a scenario config, loaded by yaml_load_typed (mami_drake/scenario.py)
class MamiDecomposition(TaskSpaceSettings):
    """Settings of the section-2 decomposition (Propositions 3-4): lambda_e on the actual
    error e, small-joint channel (Eqs. 12, 115); lambda_virtual on the virtual error e_bar,
    large-joint channel (Eqs. 11, 116)."""

    name: ClassVar[str] = "mami_decomposition"
    label: ClassVar[str] = "MAMI decomposition (Prop. 4)"
    augmented_error_law: ClassVar[bool] = False
    kernel: ClassVar[LawKernel] = LawKernel(
        mami_decomposition_kernel, reads_h_ll=True,
        singular=("G_l (Eq. 8)", "I + G_hat_l G_l^-1 (Eq. 11)", "G_s (Eq. 9)"),
        parameters=task_space_parameters,
    )

    def build(self, model, *, true_model=None):
        if not (model.n_macro == model.n_micro == model.task_dim):
            raise ValueError(
                f"the MAMI decomposition needs square G_l and G_s (n_macro = n_micro = task_dim); "
                f"mechanism {model.name!r} has {model.n_macro}, {model.n_micro}, {model.task_dim}"
            )
        return KernelLaw(self, model)
