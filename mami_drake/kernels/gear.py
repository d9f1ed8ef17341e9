"""A joint's gear, written once: its friction, its stiffness curve and the curve's inverse, and
its transmission error, as scalar functions (numba ``njit``).

Every user calls these: the actuated plant's compiled derivative
(:mod:`mami_drake.plants.actuation_kernel`), the SAP plant's actuation forces and the plant's
Python reference (through ``.py_func``, the same text interpreted), the 10 kHz stage's macro
compensation (:mod:`mami_drake.kernels.endpoint`), and the datasheet classes of
:mod:`mami_drake.plants.transmission` (``Friction.torque``, ``Compliance.torque`` and
``.deflection``, ``TransmissionError.error``), whose fields are these functions' arguments.
Every angle, velocity and torque is on the link (output) side; docs/macro_actuation.md states
the model.
"""

from __future__ import annotations

import math

from mami_drake.kernels.jit import njit

__all__ = ["friction_torque", "stiffness_torque", "deflection", "transmission_error"]


@njit(cache=True)
def friction_torque(v, Fc, Fs, vs, b, vreg):
    """tau_f(v) = (F_c + (F_s - F_c) exp(-(v / v_s)^2)) tanh(v / v_reg) + b v: Coulomb, Stribeck
    and viscous friction at the motor side's velocity v, the sign regularized below v_reg."""
    level = Fc + (Fs - Fc) * math.exp(-((v / vs) ** 2))
    return level * math.tanh(v / vreg) + b * v


@njit(cache=True)
def stiffness_torque(delta, K1, K2, K3, d1, d2):
    """K(delta) of the odd, piecewise-linear curve (slopes K1, K2, K3 past deflections d1, d2;
    d1 = d2 = inf for a linear gear)."""
    a = abs(delta)
    if a <= d1:
        m = K1 * a
    elif a <= d2:
        m = K1 * d1 + K2 * (a - d1)
    else:
        m = K1 * d1 + K2 * (d2 - d1) + K3 * (a - d2)
    return m if delta >= 0.0 else -m


@njit(cache=True)
def deflection(torque, linear, K1, K2, K3, T1, T2, d1, d2):
    """The deflection at a static transmission torque (the catalogue's formula, the inverse of
    :func:`stiffness_torque`): ``linear`` true for a one-slope gear (then only K1 is read)."""
    a = abs(torque)
    if linear:
        return math.copysign(a / K1, torque)
    if a <= T1:
        d = a / K1
    elif a <= T2:
        d = d1 + (a - T1) / K2
    else:
        d = d2 + (a - T2) / K3
    return math.copysign(d, torque)


@njit(cache=True)
def transmission_error(theta_m, te_row):
    """(e, de/dtheta_m) of e = sum a_k sin(h_k theta_m + p_k) at the motor angle theta_m;
    ``te_row`` = (amplitudes, harmonics, phases) as a (3, K) array (zero amplitudes skipped)."""
    e = 0.0
    de = 0.0
    for k in range(te_row.shape[1]):
        a = te_row[0, k]
        if a == 0.0:
            continue
        h = te_row[1, k]
        arg = h * theta_m + te_row[2, k]
        e += a * math.sin(arg)
        de += a * h * math.cos(arg)
    return e, de
