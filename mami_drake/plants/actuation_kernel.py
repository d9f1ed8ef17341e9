"""The compiled derivative of the actuated exact plant (plants/actuated.py): one joint's gear,
friction and transmission error, and the plant's xdot.

Kept apart from the plant's LeafSystem so that the numba cache (keyed on the compiled sources,
:func:`mami_drake.kernels.jit.compiled_sources`) depends on this physics only, not on the
plant's wiring.

For a compliant joint j (everything on the link side; docs/macro_actuation.md)::

    I* phiddot + N(phi, phidot) = tau_t,   tau_t = K(delta) + D delta_dot,  delta = theta + e(N theta) - phi
    B theta_ddot = tau_a - (1 + N e'(N theta)) tau_t - tau_f(theta_dot)

and for a rigid one ``(I* + B) phiddot + N = tau_a - tau_f(phidot)``.

:func:`actuated_xdot_shifted` integrates a compliant joint's motor side in the variable
theta~ = theta - psi(t), where psi is the motor side's exact response to the current loop's
transient (plants/actuated.py, "The drives' transient on the motor side"): the caller passes
psi, psi_dot and, on those joints, the held command T in place of tau_a(t), since
B psi_ddot = tau_a(t) - T. :func:`actuated_xdot` is the same function with psi = 0.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from mami_drake.kernels.compiled import H_I_ACT, H_NPHI, NON_FINITE, OK, reduced_state_warm
from mami_drake.kernels.gear import friction_torque as _friction_torque
from mami_drake.kernels.gear import stiffness_torque as _stiffness_torque
from mami_drake.kernels.gear import transmission_error as _transmission_error
from mami_drake.kernels.linalg import all_finite, cholesky, lower_solve_vec, upper_solve_vec
from mami_drake.plants.transmission import P

__all__ = ["actuated_plant_derivative", "actuated_xdot", "actuated_xdot_shifted", "drive_torques"]

P_B, P_N, P_K1, P_K2, P_K3, P_D1, P_D2 = P["B"], P["N"], P["K1"], P["K2"], P["K3"], P["d1"], P["d2"]
P_DAMP, P_FC, P_FS, P_VS, P_VISC, P_VREG = P["D"], P["Fc"], P["Fs"], P["vs"], P["b"], P["vreg"]
P_RATE = P["rate"]


@njit(cache=True)
def actuated_xdot_shifted(x, shift, tau_a, inertia, bias, params, te, ci):
    """xdot of the actuated plant at x = (phi, phidot, theta~_c, theta~_dot_c), theta = theta~ + psi.

    ``shift`` (2 n_c): (psi, psi_dot) per compliant joint (0: no shift; then theta~ = theta);
    ``tau_a``: the drives' torques in phi's order, with the held command T on the shifted joints
    (their transient is in psi); ``inertia``, ``bias``: I*, N at (phi, phidot); ``params``,
    ``te``, ``ci``: the :class:`~mami_drake.plants.transmission.ActuationTables`. The motor
    side's rows are d theta~ / dt = theta~_dot and B d theta~_dot / dt = tau_a - (1 + N e')
    tau_t - tau_f, with tau_t, tau_f at the true theta, theta_dot. Returns (ok, xdot); ok is
    False when a torque or the solve of (I* + diag(B)) phiddot = rhs is not finite."""
    n = inertia.shape[0]
    nc = 0
    for j in range(n):
        if ci[j] >= 0:
            nc += 1
    xdot = np.zeros(x.shape[0])
    phidot = x[n : 2 * n]
    o_th = 2 * n
    o_thd = 2 * n + nc
    M = inertia.copy()
    rhs = -bias.copy()
    for j in range(n):
        p = params[j]
        c = ci[j]
        if c >= 0:
            theta = x[o_th + c] + shift[c]
            thetadot = x[o_thd + c] + shift[nc + c]
            e, de = _transmission_error(p[P_N] * theta, te[j])
            ratio = 1.0 + p[P_N] * de  # d(theta + e(N theta)) / d theta
            delta = theta + e - x[j]
            delta_dot = ratio * thetadot - phidot[j]
            tt = _stiffness_torque(delta, p[P_K1], p[P_K2], p[P_K3], p[P_D1], p[P_D2]) + p[P_DAMP] * delta_dot
            rhs[j] += tt
            tf = _friction_torque(thetadot, p[P_FC], p[P_FS], p[P_VS], p[P_VISC], p[P_VREG])
            xdot[o_th + c] = x[o_thd + c]
            xdot[o_thd + c] = (tau_a[j] - ratio * tt - tf) / p[P_B]
        else:
            M[j, j] += p[P_B]
            rhs[j] += tau_a[j] - _friction_torque(phidot[j], p[P_FC], p[P_FS], p[P_VS], p[P_VISC], p[P_VREG])
    for j in range(n):
        if not (math.isfinite(M[j, j]) and math.isfinite(rhs[j])):
            return False, xdot
    L, ok = cholesky(M)  # I* + reflected inertia: symmetric positive definite, else a failure
    if not ok:
        return False, xdot
    a = upper_solve_vec(L, lower_solve_vec(L, rhs))
    xdot[:n] = phidot
    xdot[n : 2 * n] = a
    return True, xdot


@njit(cache=True)
def actuated_xdot(x, tau_a, inertia, bias, params, te, ci):
    """xdot of the actuated plant at x = (phi, phidot, theta_c, theta_dot_c) (no shift).

    ``tau_a``: the drives' torques in phi's order; the rest as :func:`actuated_xdot_shifted`,
    which this is with psi = 0 (the same arithmetic: theta + 0.0 is theta). Returns (ok, xdot)."""
    n = inertia.shape[0]
    nc = 0
    for j in range(n):
        if ci[j] >= 0:
            nc += 1
    return actuated_xdot_shifted(x, np.zeros(2 * nc), tau_a, inertia, bias, params, te, ci)


@njit(cache=True)
def drive_torques(t, drive, cmd, params, li, ci, shifted):
    """The drives' torques and the shifted motor sides' (psi, psi_dot) at time ``t``.

    ``drive`` = (t_s, tau_s over the joints with a current loop), ``cmd`` the held command T
    (phi's order), ``li`` / ``ci`` each joint's index among the loops / the compliant joints
    (-1: none), ``shifted`` (phi's order, 0 / 1) the compliant joints with a loop whose motor
    side is integrated as theta~ = theta - psi. With s = t - t_s and r = 2 pi f_c:

        tau_a = T + (tau_s - T) exp(-r s)                     (a joint with a loop, not shifted)
        tau = T,  psi = (tau_s - T) / (B r^2) (exp(-r s) - 1 + r s),
                  psi' = (tau_s - T) / (B r) (1 - exp(-r s))  (a shifted joint: B psi'' = tau_a - T)

    Returns (tau, shift): tau in phi's order (T elsewhere), shift = (psi, psi_dot) over the
    compliant joints (0 on the others)."""
    n = cmd.shape[0]
    nc = 0
    for j in range(n):
        if ci[j] >= 0:
            nc += 1
    tau = cmd.copy()
    shift = np.zeros(2 * nc)
    s = t - drive[0]
    for j in range(n):
        loop = li[j]
        if loop < 0:
            continue
        r = params[j, P_RATE]
        c = drive[1 + loop] - cmd[j]
        if shifted[j] != 0:
            k = ci[j]
            em = math.expm1(-r * s)
            b = params[j, P_B]
            shift[k] = c / (b * r * r) * (em + r * s)
            shift[nc + k] = -c / (b * r) * em
        else:
            tau[j] = cmd[j] + c * math.exp(-r * s)
    return tau, shift


@njit(cache=True)
def actuated_plant_derivative(MF, MI, y, w, actuation, q_warm, dm, t, drive, params, te, ci, li, shifted):
    """The compiled plant's whole derivative in one call: d y / dt of the context's state
    y = w x (x = (phi, phidot, theta~_c, theta~_dot_c), w the error weights), from the command
    ``actuation`` (the plant's actuator order), the drives' state ``drive`` at time ``t`` and the
    mechanism's compiled kernel (MF, MI; its closure from ``q_warm``, payload ``dm`` heavier).
    The same arithmetic as the reference path (the plant's own calls, one by one). Returns
    (status, w xdot); a status other than OK (a closure failure, a non-finite command or
    torque) leaves the message to the reference path."""
    xdot = np.zeros(y.shape[0])
    if not all_finite(actuation):
        return NON_FINITE, xdot
    n = MI[H_NPHI]
    x = y / w
    act = MI[MI[H_I_ACT] : MI[H_I_ACT] + n]
    cmd = np.empty(n)
    for i in range(n):
        cmd[act[i]] = actuation[i]
    tau, shift = drive_torques(t, drive, cmd, params, li, ci, shifted)
    status, q, v, inertia, bias = reduced_state_warm(MF, MI, x[:n], x[n : 2 * n], q_warm, dm)
    if status != OK:
        return status, xdot
    ok, xd = actuated_xdot_shifted(x, shift, tau, inertia, bias, params, te, ci)
    if not ok:
        return NON_FINITE, xdot
    return OK, xd * w
