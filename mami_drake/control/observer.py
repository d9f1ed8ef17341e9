"""The joint velocity and payload observer: what a controller reading encoders needs.

An encoder gives angles, not rates. Differencing 2^20-count angles at 1 kHz leaves a rate noise
of one count per period, 6e-3 rad/s, and the payload estimator of the adaptive law, which
regresses the torque on the acceleration, would difference it again. This observer instead
estimates the state x = (phi, phidot, dm) (dm = m - m~, the payload's offset from the model's)
with an extended Kalman filter whose prediction is the controller's own model, Eq. 1 with its
payload terms (I* = I~ + dm I_m, N = N~ + dm N_m), under the torque the plant received over the
period, and whose measurement is the encoders' phi_m:

    a = (I~ + dm I_m)^-1 (T - N~ - dm N_m),   g = da/d(dm) = -(I~ + dm I_m)^-1 (I_m a + N_m),
    phi- = phi + h phidot + h^2/2 a,   phidot- = phidot + h a,   dm- = dm,
    F = [[1, h, h^2/2 g], [0, 1, h g], [0, 0, 1]],   P- = F P F^T + Q,
    r = phi_m - phi-,   S = P-_pp + R_enc,   K = P- C^T S^-1,   x = x- + K r,
    P = (1 - K C) P- (1 - K C)^T + K R_enc K^T   (Joseph form).

The covariance propagation keeps only the double integrator and the payload column of the
Jacobian (the acceleration's dependence on phi and phidot over one millisecond is far below
what the process noise covers). The process noise is white acceleration noise of spectral
density q per joint (Q_pp = q h^3/3, Q_pv = q h^2/2, Q_vv = q h), set by the observer's
bandwidth omega_o as q = R_enc h omega_o^4 (the bandwidth of the continuous double-integrator
filter with these noises), and a payload random walk. R_enc is an encoder count's uniform
quantization variance, quantum^2 / 12, plus the angle noise's variance, floored at
``angle_std_floor``^2.

A payload that changes (picked up or dropped) is followed through the payload's random walk
(``payload_drift``). An innovation test (reset the payload's variance when the normalized
innovations grow) was tried and left out: on the exact plant a 20 % step moved its average
only to 15-18 (threshold 14.7), while on SAP at 0.1 ms, whose contact dynamics the model does
not have, it reached 589 with no change at all.

The adaptive law reads m_hat = m~ + dm projected on its declared set, with the radius
confidence sqrt(P_mm) + floor (its estimator's settings), never more than the declared radius.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["ObserverSettings", "observer_constants", "observer_memory_size", "observer_torque_slot", "observe"]


MAX_RATE = 1e3
"""Bound of the observer's rate prior [rad/s] and payload drift [1 / sqrt(s)]: beyond it the
filter's variances would overflow, and no manipulator joint turns at 1000 rad/s."""


MAX_ANGLE_FLOOR = 1e-2
"""Bound of ``angle_std_floor`` [rad] (0.6 degrees: coarser than any encoder)."""


@dataclass(frozen=True)
class ObserverSettings:
    """The velocity and payload observer's settings (sensors.velocity = "observer")."""

    bandwidth: float = 300.0
    """omega_o [rad/s]: sets the acceleration process noise q = R_enc h omega_o^4; below the
    Nyquist rate pi / h. Lower: less encoder noise in the rate, more lag on what the model misses."""
    initial_velocity_std: float = 0.01
    """Standard deviation of the rate at the first sample [rad/s] (the estimate starts at 0)."""
    payload_uncertainty: float = 0.2
    """The payload's prior: uniform on m~ (1 +- this) (section 3.4: 20 %), so its standard
    deviation is this m~ / sqrt(3); the prediction's payload is kept in that set."""
    angle_std_floor: float = 1e-7
    """The smallest angle standard deviation [rad] the filter assumes, whatever the encoders:
    R_enc = max(quantum^2 / 12 + noise^2, this^2). Finer encoders make the filter trust its
    model more (q scales with R_enc); on SAP at 1 ms, whose dynamics the model does not have
    exactly, angles of 1e-9 rad noise gave 911 um against 8 um at 1e-7 (the exact plant: 17.5
    and 18.6 um). Also lets the observer run on perfect angles."""
    payload_drift: float = 0.3
    """The payload's random walk, relative to m~ per sqrt(second) [1 / sqrt(s)]: lets the filter
    follow a payload picked up or dropped within a few periods (a 20 % step is 0.3 sqrt(h) = 1 %
    of m~ per 1 ms period away: reached in ~20 periods); the cost is a steady radius of ~1.7 kg."""

    def __post_init__(self):
        for name in ("bandwidth", "initial_velocity_std", "angle_std_floor", "payload_uncertainty",
                     "payload_drift"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"sensors.observer.{name} must be a positive finite number, got {v!r}")
        if self.initial_velocity_std > MAX_RATE:
            raise ValueError(f"sensors.observer.initial_velocity_std {self.initial_velocity_std:g} rad/s is above "
                             f"{MAX_RATE:g} rad/s (no joint of a manipulator turns that fast)")
        if self.angle_std_floor > MAX_ANGLE_FLOOR:
            raise ValueError(f"sensors.observer.angle_std_floor {self.angle_std_floor:g} rad is above "
                             f"{MAX_ANGLE_FLOOR:g} rad (the filter would ignore any encoder)")
        if self.payload_drift > MAX_RATE:
            raise ValueError(f"sensors.observer.payload_drift {self.payload_drift:g} / sqrt(s) is above {MAX_RATE:g} "
                             "(a payload changing by its own mass many times a millisecond)")
        if self.payload_uncertainty >= 1.0:
            raise ValueError(f"sensors.observer.payload_uncertainty must be below 1 (a payload of "
                             f"zero mass or less), got {self.payload_uncertainty!r}")


def observer_memory_size(n: int) -> int:
    """[seen, phi (n), phidot (n), dm, P ((2n+1)^2), the torque held (n)]."""
    return 2 + 3 * n + (2 * n + 1) ** 2


def observer_torque_slot(n: int) -> slice:
    """Where the caller writes the torque held over the next period in the observer's memory."""
    at = 2 + 2 * n + (2 * n + 1) ** 2
    return slice(at, at + n)


def observer_constants(settings: ObserverSettings, quantum: float, noise: float, period: float,
                       m_nominal: float, n: int) -> np.ndarray:
    """The filter's constants, as the kernel reads them: [R_enc [rad^2], q [rad^2/s^3], the rate's
    prior variance, the payload's prior variance, the payload bound |dm|, the payload's variance
    rate].

    Raises:
        ValueError: a bandwidth at or above the Nyquist rate pi / h (the poles would alias).
    """
    R = max(quantum**2 / 12.0 + noise**2, settings.angle_std_floor**2)
    h = float(period)
    if settings.bandwidth * h >= math.pi:
        raise ValueError(f"sensors.observer.bandwidth {settings.bandwidth:g} rad/s is at or above the "
                         f"Nyquist rate pi / h = {math.pi / h:.4g} rad/s of the {h:g} s control period")
    bound = settings.payload_uncertainty * m_nominal
    return np.array([R, R * h * settings.bandwidth**4, settings.initial_velocity_std**2, bound**2 / 3.0, bound,
                     (settings.payload_drift * m_nominal) ** 2])


def observe(constants, period: float, memory, phi_m, model_terms):
    """One sample: (phi_hat, phidot_hat, dm_hat, P_mm, new memory).

    ``constants``: :func:`observer_constants`. ``model_terms(phi, phidot, torque, dm)`` returns
    (a, g) of the controller's model (see the module). The torque slot of the new memory is
    left for the caller (the torque the plant receives over the next period, written once
    known). The first sample starts the filter at (phi_m, 0, 0) with the prior covariance."""
    R, q, v0, prior_mm, bound, drift = (float(v) for v in constants)
    n = len(phi_m)
    N = 2 * n + 1
    h = float(period)
    mem = np.asarray(memory, dtype=float)
    new = mem.copy()
    at_P = 2 + 2 * n
    at_T = at_P + N * N
    if mem[0] < 0.5:
        P = np.zeros((N, N))
        P[np.arange(n), np.arange(n)] = R
        P[np.arange(n, 2 * n), np.arange(n, 2 * n)] = v0
        P[2 * n, 2 * n] = prior_mm
        new[0] = 1.0
        new[1 : 1 + n] = phi_m
        new[1 + n : 1 + 2 * n] = 0.0
        new[1 + 2 * n] = 0.0
        new[at_P:at_T] = P.ravel()
        return np.array(phi_m, dtype=float), np.zeros(n), 0.0, prior_mm, new
    phi, phidot, dm = mem[1 : 1 + n], mem[1 + n : 1 + 2 * n], mem[1 + 2 * n]
    P = mem[at_P:at_T].reshape(N, N)
    torque = mem[at_T : at_T + n]
    a, g = model_terms(phi, phidot, torque, min(max(dm, -bound), bound))
    a = np.asarray(a, dtype=float)
    g = np.asarray(g, dtype=float)
    x = np.concatenate([phi + h * phidot + (0.5 * h * h) * a, phidot + h * a, [dm]])
    F = np.eye(N)
    F[np.arange(n), np.arange(n, 2 * n)] = h
    F[:n, 2 * n] = (0.5 * h * h) * g
    F[n : 2 * n, 2 * n] = h * g
    P = F @ P @ F.T
    i, v = np.arange(n), np.arange(n, 2 * n)
    P[i, i] += q * h**3 / 3.0
    P[i, v] += q * h * h / 2.0
    P[v, i] += q * h * h / 2.0
    P[v, v] += q * h
    P[2 * n, 2 * n] += drift * h
    r = np.asarray(phi_m, dtype=float) - x[:n]
    S = P[:n, :n] + R * np.eye(n)
    L = np.linalg.cholesky(S)
    K = np.linalg.solve(L.T, np.linalg.solve(L, P[:n, :])).T  # P C^T S^-1
    x = x + K @ r
    A = np.eye(N)
    A[:, :n] -= K
    P = A @ P @ A.T + R * (K @ K.T)
    new[1 : 1 + N] = x
    new[at_P:at_T] = P.ravel()
    return x[:n].copy(), x[n : 2 * n].copy(), float(x[2 * n]), float(P[2 * n, 2 * n]), new
