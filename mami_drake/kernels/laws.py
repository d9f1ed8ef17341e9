"""A law's settings packed for the compiled kernel: ``LF`` (floats) and ``LI`` (integers).

The layout is the one :mod:`mami_drake.kernels.compiled` reads (its ``L_*`` header and
``LF`` comment). A law the kernel does not implement (a plug-in registered by a user) is
refused with :class:`~mami_drake.kernels.mechanism.KernelUnavailable`; its controller then
runs the Python path.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.math import RealContinuousLyapunovEquation

from mami_drake.control.laws import (
    Adaptive,
    MamiDecomposition,
    MinimumTorque,
    ResolvedAcceleration,
    Robust,
    Stabilizing,
)
from mami_drake.kernels import compiled as K
from mami_drake.kernels.mechanism import KernelUnavailable

__all__ = ["pack_law", "LAW_IDS"]

LAW_IDS = {
    Stabilizing: K.LAW_STABILIZING,
    Robust: K.LAW_ROBUST,
    Adaptive: K.LAW_ADAPTIVE,
    ResolvedAcceleration: K.LAW_RESOLVED,
    MinimumTorque: K.LAW_MINTORQUE,
    MamiDecomposition: K.LAW_DECOMPOSITION,
}
"""Settings class -> the kernel's law id."""

_LAW_DIAGNOSTICS = {
    K.LAW_ROBUST: ("torque_robust", "alpha", "beta", "gamma", "delta", "z_norm"),
    K.LAW_ADAPTIVE: ("torque_robust", "m_hat", "radius", "alpha", "beta", "z_norm"),
}


def pack_law(
    settings, model, *, true_model=None, law=None, hold: float | None = None, period: float, torque_limits=None,
    sensors=None, sensor_at: int = 0,
):
    """(LF, LI) of ``settings`` on ``model`` (the controller's), with the control period and
    the hold compensation (``hold``: the hold's duration, or None).

    ``law`` is the built Python law (its declared diagnostics are checked against the
    kernel's, so the two paths log the same columns)."""
    lid = LAW_IDS.get(type(settings))
    if lid is None:
        raise KernelUnavailable(f"no compiled kernel for the {settings.name!r} law")
    m = model.task_dim
    gains = settings.feedback_gains(m)
    P = RealContinuousLyapunovEquation(gains.A_hat, gains.Q)  # Eq. 85, as MamiController.P
    names = tuple(name for name, _ in getattr(law, "diagnostics", ()))
    expected = _LAW_DIAGNOSTICS.get(lid, ())
    if law is not None and names != expected:
        raise KernelUnavailable(f"the {settings.name!r} law's diagnostics {names} are not the kernel's {expected}")
    ndiag = sum(size for _, size in getattr(law, "diagnostics", ())) if law is not None else 0
    r = getattr(settings, "relative_mass_uncertainty", 0.0)
    m_nom = float(model.payload_mass)
    oracle_dm = 0.0 if true_model is None else float(true_model.payload_mass) - m_nom
    lam_e = getattr(settings, "lambda_e", 0.0)
    lam_v = getattr(settings, "lambda_virtual", 0.0)
    tau = 0.0 if hold is None else 0.5 * hold
    est = np.zeros(10)
    has_estimator = hasattr(settings, "make_estimator")
    if has_estimator:
        from mami_drake.control.estimation import change_test

        e = settings.estimator
        est[:] = (
            math.exp(-period / e.forgetting_time),
            e.min_excitation,
            e.confidence,
            e.radius_floor * m_nom,
            m_nom * (1.0 - r),
            m_nom * (1.0 + r),
            r * m_nom,
            period,
            *change_test(e, period, model.n_phi),
        )
    scalars = np.array([r, m_nom, oracle_dm, lam_e, lam_v, tau, *est])
    assert scalars.size == K.N_LAW_SCALARS
    limits = np.full(model.n_phi, np.inf) if torque_limits is None else np.asarray(torque_limits, dtype=float)
    sensor = np.zeros(K.N_SENSOR)
    mode = 0
    if sensors is not None and sensors.active:
        sensor[:3] = (sensors.quantum, sensors.filter_coefficient(period), period)
        mode = {"plant": K.SENSOR_TRUE_VELOCITY, "difference": K.SENSOR_DIFFERENCE,
                "difference2": K.SENSOR_DIFFERENCE2, "filtered": K.SENSOR_FILTERED,
                "observer": K.SENSOR_OBSERVER}[sensors.velocity]
    if mode == K.SENSOR_OBSERVER:
        from mami_drake.control.observer import observer_constants

        sensor[3:] = observer_constants(sensors.observer, sensors.quantum, sensors.noise, period,
                                        float(model.payload_mass), model.n_phi)
    LF = np.concatenate(
        [np.asarray(gains.lambdas, dtype=float), np.asarray(P, dtype=float).ravel(), scalars, limits, sensor]
    )
    LI = np.zeros(K.LAW_HEADER, dtype=np.int64)
    LI[K.L_ID] = lid
    LI[K.L_FORM] = 0 if getattr(settings, "form", "weighted") == "weighted" else 1
    LI[K.L_BOUNDS] = 0 if getattr(settings, "bounds", "interval") == "oracle" else 1
    LI[K.L_HOLD] = 0 if hold is None else 1
    LI[K.L_ESTIMATOR] = 1 if has_estimator else 0
    LI[K.L_NDIAG] = ndiag
    LI[K.L_SENSOR] = mode
    LI[K.L_SENSOR_AT] = sensor_at
    return LF, LI
