"""A law's settings as its kernel reads them: the law blocks of ``LF`` (floats) and ``LI``
(integers), and :class:`LawKernel`, what a law registers to run compiled.

A law's numerics are one array function (numba ``njit``) in the law's own module, with the
signature of :data:`KERNEL_ARGUMENTS`; the Python :class:`KernelLaw` and the compiled control
period (:mod:`mami_drake.control.period`) both call it, so the law is written once. Its
``.py_func`` is the same text interpreted (the tests compare the two at 1e-12).

Every law shares the head of the block; what is the law's own it packs itself (its
``LawKernel.parameters``) and reads by its own names, so adding a law touches only its
module::

    LF: [lambdas (2m), P (4m x 4m, Eq. 85) | the law's own floats]
    LI: [CONTROLLER_F, CONTROLLER_I, NDIAG, NMACRO | the law's own ints]

``CONTROLLER_F`` and ``CONTROLLER_I`` say where the controller's blocks start (the sampled
period's, :mod:`mami_drake.control.period`, which follow the law's in the same arrays).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.math import RealContinuousLyapunovEquation

from mami_drake.kernels.jit import ASSUMPTION_VIOLATION, BAD_ESTIMATE, NOT_POSITIVE_DEFINITE, SINGULAR_JACOBIAN, njit

__all__ = [
    "KERNEL_ARGUMENTS", "LawKernel", "law_head_size", "law_lambdas", "law_P", "law_own", "law_own_int",
    "pack_law_block", "LI_CONTROLLER_F", "LI_CONTROLLER_I", "LI_NDIAG", "LI_NMACRO", "N_LAW_INTS",
]

KERNEL_ARGUMENTS = ("LF", "LI", "Gt", "U", "Ud", "H", "inertia", "bias", "I_m", "N_m", "h_ll", "desired", "m_hat",
                    "radius")
"""A law kernel's arguments: its settings (LF, LI); the controller's model at the state: U =
(u, u_hat), Gt = G~ (Eq. 38), Ud = (u_dot, u_hat_dot), H = H~ phidot, I~, N~, the payload
sensitivity I_m, N_m, h_ll (Gdot phidot with the micro rates zeroed, Eqs. 8-9); the desired
(u_d, u_d_dot, u_d_ddot); the payload estimate (m_hat, radius) (0, 0 when none).
It returns (status, torque (phi's order), the law's diagnostics, the acceleration it commands
on its own model (empty: I~^-1 (T - N~)), info (a number the failure's message names))."""

# The head of LI's law block, named in order (the law's own ints follow).
LI_CONTROLLER_F, LI_CONTROLLER_I, LI_NDIAG, LI_NMACRO = range(4)
N_LAW_INTS = LI_NMACRO + 1


def law_head_size(m: int) -> int:
    """Size of the head of LF's law block (lambdas, P) for a task of dimension m."""
    return 2 * m + 16 * m * m


@njit(cache=True, inline="always")
def law_lambdas(LF, m):
    return LF[0 : 2 * m]


@njit(cache=True, inline="always")
def law_P(LF, m):
    k = 4 * m
    return LF[2 * m : 2 * m + k * k].reshape(k, k)


@njit(cache=True, inline="always")
def law_own(LF, m, i):
    """The law's own float i (the i-th of its ``LawKernel.parameters``)."""
    k = 4 * m
    return LF[2 * m + k * k + i]


@njit(cache=True, inline="always")
def law_own_int(LI, i):
    """The law's own int i (the i-th of its ``LawKernel.parameters``)."""
    return LI[N_LAW_INTS + i]


def no_parameters(settings, model, true_model):
    """The ``parameters`` of a law with none of its own (lambdas and P only)."""
    return (), ()


@dataclass(frozen=True)
class LawKernel:
    """What a law registers to run compiled (its settings class's ``kernel`` attribute).

    Attributes:
        function: the njit array function (see :data:`KERNEL_ARGUMENTS`).
        diagnostics: (name, size) of its diagnostics, size ``"n"`` for n_phi.
        reads_estimate: whether it reads the payload estimate (m_hat, radius).
        reads_h_ll: whether it reads h_ll (costly on the Python path: computed only then).
        singular: what each SINGULAR_JACOBIAN ``info`` (0, 1, ...) names, for the message.
        parameters: ``(settings, model, true_model) -> (floats, ints)``, the law's own
            settings in the order its kernel reads them (:func:`law_own`,
            :func:`law_own_int`); ``model`` is the controller's, ``true_model`` the plant's
            (None unless the law has an oracle).
    """

    function: object
    diagnostics: tuple[tuple[str, object], ...] = ()
    reads_estimate: bool = False
    reads_h_ll: bool = False
    singular: tuple[str, ...] = ("G~ (Eq. 38)",)
    parameters: object = no_parameters

    def diagnostics_layout(self, n_phi: int) -> tuple[tuple[str, int], ...]:
        return tuple((name, n_phi if size == "n" else int(size)) for name, size in self.diagnostics)


def pack_law_block(settings, model, *, true_model=None) -> tuple[np.ndarray, np.ndarray]:
    """(LF, LI) law blocks of ``settings`` on ``model`` (the controller's); ``true_model``: the
    plant's (the oracle's payload offset). LI's ``CONTROLLER_F`` and ``CONTROLLER_I`` point past
    the blocks (where :func:`mami_drake.control.period.pack_controller` appends its own)."""
    m = model.task_dim
    kernel = type(settings).kernel
    gains = settings.feedback_gains(m)
    P = RealContinuousLyapunovEquation(gains.A_hat, gains.Q)  # Eq. 85, as MamiController.P
    own_f, own_i = kernel.parameters(settings, model, true_model)
    LF = np.concatenate([np.asarray(gains.lambdas, dtype=float), np.asarray(P, dtype=float).ravel(),
                         np.asarray(own_f, dtype=float)])
    LI = np.concatenate([np.zeros(N_LAW_INTS, dtype=np.int64), np.asarray(own_i, dtype=np.int64)])
    LI[LI_CONTROLLER_F] = LF.size
    LI[LI_CONTROLLER_I] = LI.size
    LI[LI_NDIAG] = sum(size for _, size in kernel.diagnostics_layout(model.n_phi))
    LI[LI_NMACRO] = model.n_macro
    return LF, LI


def failure(kernel: LawKernel, settings, status: int, info: float, diag, t: float | None) -> Exception:
    """The exception a law kernel's failure status stands for, with its message."""
    from mami_drake.control.common import AssumptionViolation, SingularJacobianError

    when = "" if t is None else f" at t={t:.4g} s"
    if status == SINGULAR_JACOBIAN:
        what = kernel.singular[int(info)] if 0 <= int(info) < len(kernel.singular) else "a Jacobian"
        return SingularJacobianError(f"{what} is singular{when}")
    if status == ASSUMPTION_VIOLATION:
        form, bounds = settings.form or "weighted", settings.bounds or "interval"
        if math.isfinite(info) and info >= 1.0 and form == "paper":
            return AssumptionViolation(
                f"Assumption 1 of Theorem 1 fails{when}: no positive alpha holds for the whole set "
                f"(paper form, interval bounds: r m~ ||I~^-1 I_m|| = {info:.3g} >= 1, so "
                "sigma_min(I + Gamma) has no positive lower bound; docs/paper-errata.md §3.8)"
            )
        return AssumptionViolation(
            f"Assumption 1 of Theorem 1 fails{when}: alpha = {info:.4g} <= 0 "
            f"({form} form, {bounds} bounds); beta would be negative and "
            "T^r positive feedback (docs/paper-errata.md §3.8)"
        )
    if status == NOT_POSITIVE_DEFINITE:
        return ValueError(f"the {settings.name} law: I~ is not positive definite{when}")
    if status == BAD_ESTIMATE:
        return ValueError(f"payload estimate (m_hat, radius) = ({diag[0]!r}, {diag[1]!r}){when}")
    return RuntimeError(f"the {settings.name} law failed{when} (status {status})")
