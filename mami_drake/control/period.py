"""The sampled controller's period as one compiled call: the encoders or the observer, the
payload estimator, the model step, the law, the hold compensation, written once as a template
and compiled once per law (:func:`compiled_period`).

Every piece is the function its own module defines and the Python path calls too: the law's
kernel (its settings class's ``kernel``), :func:`~mami_drake.control.sensors.measure_kernel`,
:func:`~mami_drake.control.observer.observer_correct` and its parts,
:func:`~mami_drake.control.estimation.estimator_update`; the mechanism's model step is the
compiled kernel's (:mod:`mami_drake.kernels.compiled`), the one piece with a second
implementation (Drake's, the reference that the kernel is checked against).

The packed settings: ``LF`` = [the law's block (:mod:`~mami_drake.control.laws.params`) | tau
(half the hold), the estimator's constants (``EF``), the torque limits (n, phi's order; inf:
none), the sensors' constants (``SF``), the observer's (``OF``)]; ``LI`` = [the law's ints |
hold on, estimator on, the sensor mode, where the sensors' memory starts]. The memory:
[the estimator's | the sensors' (or the observer's)].
"""

from __future__ import annotations

import math

import numpy as np

from mami_drake.control.common import augmented
from mami_drake.control.estimation import (
    EF_CONFIDENCE,
    EF_DECLARED,
    EF_M_HIGH,
    EF_M_LOW,
    EF_M_NOMINAL,
    EF_RADIUS_FLOOR,
    EM_TORQUE_PREV,
    N_EF,
    estimator_constants,
    estimator_midpoint,
    estimator_update,
)
from mami_drake.control.laws.params import LI_CONTROLLER_F, LI_CONTROLLER_I, LI_NDIAG, law_P, pack_law_block
from mami_drake.control.observer import (
    N_OF,
    observer_constants,
    observer_correct,
    observer_model_terms,
    observer_start,
    observer_state,
)
from mami_drake.control.sensors import (
    N_SF,
    SENSOR_MODES,
    SENSOR_OBSERVER,
    SF_PERIOD,
    SF_QUANTUM,
    measure_kernel,
    quantize,
)
from mami_drake.kernels.compiled import H_I_ACT, H_I_PHIDOTX, H_I_PHIX, H_NPHI, H_NQ, H_TASK, hint_from_q, model_step
from mami_drake.kernels.jit import NON_FINITE, NOT_POSITIVE_DEFINITE, OK, njit, specialize
from mami_drake.kernels.linalg import all_finite, dot, mv, solve_vec

__all__ = ["compiled_period", "pack_controller", "CI_HOLD", "CI_ESTIMATOR", "CI_SENSOR", "CI_SENSOR_AT"]

# The controller's block of LF, from LI[LI_CONTROLLER_F]: tau, then EF, then n limits, SF, OF.
CF_TAU = 0
CF_EF = CF_TAU + 1
CF_LIMITS = CF_EF + N_EF
# The controller's block of LI, from LI[LI_CONTROLLER_I], named in order.
CI_HOLD, CI_ESTIMATOR, CI_SENSOR, CI_SENSOR_AT = range(4)
N_CI = CI_SENSOR_AT + 1


def pack_controller(settings, model, *, true_model=None, hold: float | None, period: float, torque_limits,
                    sensors, sensor_at: int) -> tuple[np.ndarray, np.ndarray]:
    """(LF, LI) of the sampled controller: the law's block, then the controller's."""
    LF_law, LI_law = pack_law_block(settings, model, true_model=true_model)
    n = model.n_phi
    m_nom = float(model.payload_mass)
    has_estimator = settings.estimates_payload
    EF = np.zeros(N_EF)
    if has_estimator:
        EF = estimator_constants(settings.estimator, period, n, m_nom, settings.relative_mass_uncertainty)
    limits = np.full(n, np.inf) if torque_limits is None else np.asarray(torque_limits, dtype=float)
    SF, OF = np.zeros(N_SF), np.zeros(N_OF)
    mode = 0
    if sensors is not None and sensors.active:
        SF = sensors.constants(period)
        mode = SENSOR_MODES[sensors.velocity]
        if mode == SENSOR_OBSERVER:
            OF = observer_constants(sensors.observer, sensors.quantum, sensors.noise, period, m_nom, n)
    tau = 0.0 if hold is None else 0.5 * hold
    LF = np.concatenate([LF_law, [tau], EF, limits, SF, OF])
    ci = LI_law[LI_CONTROLLER_I]
    LI = np.concatenate([LI_law, np.zeros(N_CI, dtype=np.int64)])
    LI[ci + CI_HOLD] = 0 if hold is None else 1
    LI[ci + CI_ESTIMATOR] = 1 if has_estimator else 0
    LI[ci + CI_SENSOR] = mode
    LI[ci + CI_SENSOR_AT] = sensor_at
    assert LI_law[LI_CONTROLLER_F] == LF_law.size and ci == LI_law.size
    return LF, LI


@njit(cache=True)
def period_begin(MF, MI, LF, LI, xs, desired, mem, noise):
    """A period up to the law (compiled once for every law): the encoders or the observer,
    the payload estimator, the model step at the measured state, x and V. Returns (status,
    phi, phidot, y, new memory, m_hat, radius, U, Gt, Ud, H, I~, N~, I_m, N_m, h_ll, x, V)."""
    n = MI[H_NPHI]
    m = MI[H_TASK]
    nq = MI[H_NQ]
    c = LI[LI_CONTROLLER_F]
    ci = LI[LI_CONTROLLER_I]
    EF = LF[c + CF_EF : c + CF_EF + N_EF]
    SF = LF[c + CF_LIMITS + n : c + CF_LIMITS + n + N_SF]
    OF = LF[c + CF_LIMITS + n + N_SF : c + CF_LIMITS + n + N_SF + N_OF]
    mode = LI[ci + CI_SENSOR]
    so = LI[ci + CI_SENSOR_AT]
    has_estimator = LI[ci + CI_ESTIMATOR] == 1
    phi = np.empty(n)
    phidot = np.empty(n)
    for i in range(n):
        phi[i] = xs[MI[MI[H_I_PHIX] + i]]
        phidot[i] = xs[MI[MI[H_I_PHIDOTX] + i]]
    q_meas = xs[:nq].copy()  # a copy: the measured angles go in below, not into the caller's state
    sensor = np.zeros(0)
    observed_dm, observed_Pmm = 0.0, 0.0
    status = OK
    if not (all_finite(xs) and all_finite(desired) and all_finite(noise)):
        status = NON_FINITE
    elif mode == SENSOR_OBSERVER:
        phi_m = quantize(phi, noise, SF[SF_QUANTUM])
        N = 2 * n + 1
        block = mem[so : so + 2 + 3 * n + N * N]
        seen, phi_o, phidot_o, dm_o, dmc, torque_o = observer_state(OF, block, n)
        if not seen:
            phi, phidot, observed_dm, observed_Pmm, sensor = observer_start(OF, block, phi_m)
        else:
            status, y, qq, v, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll = model_step(
                MF, MI, phi_o, phidot_o, hint_from_q(MF, MI, q_meas))
            if status == OK:
                ok, a, g = observer_model_terms(inertia, bias, I_m, N_m, torque_o, dmc)
                if not ok:
                    status = NOT_POSITIVE_DEFINITE
                else:
                    ok, phi, phidot, observed_dm, observed_Pmm, sensor = observer_correct(
                        OF, SF[SF_PERIOD], block, phi_m, a, g)
                    if not ok:
                        status = NOT_POSITIVE_DEFINITE
    elif mode > 0:
        phi, phidot, sensor = measure_kernel(SF, mode, mem[so : so + 1 + 3 * n], phi, phidot, noise)
    if mode > 0:
        for i in range(n):
            q_meas[MI[MI[H_I_PHIX] + i]] = phi[i]  # the measured angles; passive ones warm-start
    y_hint = hint_from_q(MF, MI, q_meas)
    m_hat, radius = 0.0, 0.0
    new_mem = mem.copy()
    if status == OK and has_estimator and mode == SENSOR_OBSERVER:
        # The observer's payload estimate (SampledMamiController._observer_estimate).
        m_hat = min(max(EF[EF_M_NOMINAL] + observed_dm, EF[EF_M_LOW]), EF[EF_M_HIGH])
        radius = EF[EF_CONFIDENCE] * math.sqrt(max(observed_Pmm, 0.0)) + EF[EF_RADIUS_FLOOR]
        radius = min(radius, EF[EF_DECLARED])
    elif status == OK and has_estimator:
        seen, a, phi_mid, phidot_mid = estimator_midpoint(EF, mem, phi, phidot)
        if seen:
            status, y, qq, v, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll = model_step(
                MF, MI, phi_mid, phidot_mid, y_hint)
        else:
            inertia, bias, I_m, N_m = np.zeros((n, n)), np.zeros(n), np.zeros((n, n)), np.zeros(n)
        if status == OK:
            status, new_mem, m_hat, radius = estimator_update(EF, mem, phi, phidot, a, inertia, bias, I_m, N_m)
    if mode > 0 and status == OK:
        new_mem[so : so + sensor.size] = sensor
    if status != OK:
        # A failed period: the caller reads only the status (placeholders, made on this path only).
        z, zn, zU = np.zeros((n, n)), np.zeros(n), np.zeros(2 * m)
        return (status, phi, phidot, y_hint, new_mem, m_hat, radius, zU, np.zeros((2 * m, n)), zU, zU, z, zn, z, zn,
                np.zeros(m), np.zeros(4 * m), 0.0)
    status, y, q, v, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll = model_step(MF, MI, phi, phidot, y_hint)
    x = augmented(U, Ud, desired, m)
    V = 0.5 * dot(x, mv(law_P(LF, m), x))
    return status, phi, phidot, y, new_mem, m_hat, radius, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll, x, V


@njit(cache=True)
def period_hold(MF, MI, LF, LI, phi, phidot, y, inertia, bias, torque, acc, ahead):
    """The hold compensation's model step at the state predicted for the middle of the hold
    (docs/hold_compensation.md): (status, U, Gt, Ud, H, I~, N~, I_m, N_m, h_ll) there."""
    m = MI[H_TASK]
    if not all_finite(ahead):
        z = np.zeros((inertia.shape[0], inertia.shape[0]))
        return (NON_FINITE, np.zeros(2 * m), np.zeros((2 * m, phi.size)), np.zeros(2 * m), np.zeros(2 * m), z, bias,
                z, bias, np.zeros(m))
    tau = LF[LI[LI_CONTROLLER_F] + CF_TAU]
    if acc.size == 0:
        acc, ok = solve_vec(inertia, torque - bias)
    phi_m = phi + tau * phidot + (0.5 * tau * tau) * acc
    phidot_m = phidot + tau * acc
    status, y2, q2, v2, U2, Gt2, Ud2, H2, I2, N2, Im2, Nm2, hll2 = model_step(MF, MI, phi_m, phidot_m, y)
    return status, U2, Gt2, Ud2, H2, I2, N2, Im2, Nm2, hll2


@njit(cache=True)
def period_end(MI, LF, LI, torque, ldiag, U, x, V, new_mem, actuation, diagnostics, memory):
    """Writes the period's outputs: the actuation (plant order, clipped to the torque limits:
    what the plant receives), the diagnostics (torque, u, u_hat, eps, eps_dot, V, the law's
    own; the torque unclipped) and the new memory, with the torque the plant receives
    (clipped) in the estimator's and the observer's torque slots."""
    n = MI[H_NPHI]
    m = MI[H_TASK]
    c = LI[LI_CONTROLLER_F]
    ci = LI[LI_CONTROLLER_I]
    limits = LF[c + CF_LIMITS : c + CF_LIMITS + n]
    so = LI[ci + CI_SENSOR_AT]
    diagnostics[:n] = torque
    diagnostics[n : n + m] = U[:m]
    diagnostics[n + m : n + 2 * m] = U[m:]
    diagnostics[n + 2 * m : n + 6 * m] = x
    diagnostics[n + 6 * m] = V
    diagnostics[n + 6 * m + 1 :] = ldiag
    amap = MI[MI[H_I_ACT] : MI[H_I_ACT] + n]
    for i in range(n):
        # The saturation, inside the controller (Drake's Saturation: max with the lower
        # limit, then min with the upper; a NaN passes; an infinite limit changes nothing).
        a = torque[amap[i]]
        if a < -limits[amap[i]]:
            a = -limits[amap[i]]
        if a > limits[amap[i]]:
            a = limits[amap[i]]
        actuation[i] = a
    if LI[ci + CI_ESTIMATOR] == 1:
        # Anti-windup: the estimator regresses on the torque the plant receives.
        for i in range(n):
            new_mem[1 + EM_TORQUE_PREV * n + i] = min(max(torque[i], -limits[i]), limits[i])
    if LI[ci + CI_SENSOR] == SENSOR_OBSERVER:
        # The observer's next prediction's torque: what the plant receives.
        at = so + 2 + 2 * n + (2 * n + 1) * (2 * n + 1)
        for i in range(n):
            new_mem[at + i] = min(max(torque[i], -limits[i]), limits[i])
    memory[:] = new_mem


def control_period_into(MF, MI, LF, LI, t, xs, desired, ahead, noise, actuation, diagnostics, memory):
    """One control period in one call (the template; LAW: the law's kernel, bound per law by
    :func:`compiled_period`): :func:`period_begin`, the law, with hold compensation
    :func:`period_hold` and the law again, then :func:`period_end`, which writes the actuation
    (plant order), the diagnostics and the new memory into the given arrays (the controller's
    discrete state, so a period costs no copy in Python; the actuation clipped to the torque
    limits). ``noise``: the encoders' noise sample
    (n) [rad]. Returns the status; nothing is written when it is not OK.

    The law's part is small on purpose: numba compiles this once per law (the rest once)."""
    (status, phi, phidot, y, new_mem, m_hat, radius, U, Gt, Ud, H, inertia, bias, I_m, N_m, h_ll, x,
     V) = period_begin(MF, MI, LF, LI, xs, desired, memory, noise)
    if status != OK:
        return status
    status, torque, ldiag, acc, info = LAW(  # noqa: F821 - bound by specialize()
        LF, LI, Gt, U, Ud, H, inertia, bias, I_m, N_m, h_ll, desired, m_hat, radius)
    if status != OK:
        return status
    if LI[LI[LI_CONTROLLER_I] + CI_HOLD] == 1:
        status, U2, Gt2, Ud2, H2, I2, N2, Im2, Nm2, hll2 = period_hold(
            MF, MI, LF, LI, phi, phidot, y, inertia, bias, torque, acc, ahead)
        if status != OK:
            return status
        status, torque, ldiag, acc, info = LAW(  # noqa: F821
            LF, LI, Gt2, U2, Ud2, H2, I2, N2, Im2, Nm2, hll2, ahead, m_hat, radius)
        if status != OK:
            return status
    period_end(MI, LF, LI, torque, ldiag, U, x, V, new_mem, actuation, diagnostics, memory)
    return OK


_COMPILED: dict = {}


def compiled_period(settings_class):
    """``control_period_into`` compiled for the law of ``settings_class`` (from its
    ``kernel``), made once per process and cached on disk by numba under the law's name."""
    got = _COMPILED.get(settings_class)
    if got is None:
        got = specialize(control_period_into, settings_class.name, LAW=settings_class.kernel.function)
        _COMPILED[settings_class] = got
    return got


def diagnostics_size(MI, LI) -> int:
    """The diagnostics' size: torque, u, u_hat, eps, eps_dot, V, the law's own."""
    n, m = int(MI[H_NPHI]), int(MI[H_TASK])
    return 6 * m + n + 1 + int(LI[LI_NDIAG])


def control_period(period_into, MF, MI, LF, LI, t, xs, desired, ahead, memory, noise):
    """(status, actuation, diagnostics, new memory) of one period by ``period_into`` (compiled
    or interpreted), on fresh arrays; ``memory`` is not modified."""
    n = int(MI[H_NPHI])
    actuation, diagnostics, new = np.zeros(n), np.zeros(diagnostics_size(MI, LI)), np.array(memory, dtype=float)
    status = period_into(MF, MI, LF, LI, float(t), xs, desired, ahead, noise, actuation, diagnostics, new)
    return status, actuation, diagnostics, new
