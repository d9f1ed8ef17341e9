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

from mami_drake.kernels.jit import njit
from mami_drake.kernels.linalg import cholesky, lower_solve_mat, lu_factor, lu_solve_vec, mm, mv, upper_solve_mat

__all__ = [
    "ObserverSettings", "observer_constants", "observer_memory_size", "observer_torque_slot", "observe",
    "observer_start", "observer_state", "observer_model_terms", "observer_correct",
]

# The filter's constants (observer_constants), by name.
OF_R, OF_Q, OF_V0, OF_PRIOR_MM, OF_BOUND, OF_DRIFT = 0, 1, 2, 3, 4, 5
N_OF = 6


MAX_RATE = 1e3
"""Bound of the observer's rate prior [rad/s] and payload drift [1 / sqrt(s)]: beyond it the
filter's variances would overflow, and no manipulator joint turns at 1000 rad/s."""


MAX_ANGLE_FLOOR = 1e-2
"""Bound of ``angle_std_floor`` [rad] (0.6 degrees: coarser than any encoder)."""


@dataclass  # mutable: a scenario config, loaded by yaml_load_typed (mami_drake/scenario.py)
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


@njit(cache=True)
def observer_start(OF, block, phi_m):
    """The first sample: the filter at (phi_m, 0, 0) with the prior covariance; returns
    (phi_hat, phidot_hat, dm_hat, P_mm, new block)."""
    n = phi_m.size
    N = 2 * n + 1
    R, v0, prior_mm = OF[OF_R], OF[OF_V0], OF[OF_PRIOR_MM]
    new = block.copy()
    at_P = 2 + 2 * n
    for i in range(N * N):
        new[at_P + i] = 0.0
    for i in range(n):
        new[at_P + i * N + i] = R
        new[at_P + (n + i) * N + n + i] = v0
        new[1 + i] = phi_m[i]
        new[1 + n + i] = 0.0
    new[at_P + 2 * n * N + 2 * n] = prior_mm
    new[0] = 1.0
    new[1 + 2 * n] = 0.0
    return phi_m.copy(), np.zeros(n), 0.0, prior_mm, new


@njit(cache=True)
def observer_state(OF, block, n):
    """(seen, phi, phidot, dm, dm clipped to the payload's bound, the torque held): the filter's
    estimate, at which the caller evaluates the model for :func:`observer_model_terms`."""
    N = 2 * n + 1
    at_T = 2 + 2 * n + N * N
    phi = block[1 : 1 + n].copy()
    phidot = block[1 + n : 1 + 2 * n].copy()
    dm = block[1 + 2 * n]
    bound = OF[OF_BOUND]
    return block[0] > 0.5, phi, phidot, dm, min(max(dm, -bound), bound), block[at_T : at_T + n].copy()


@njit(cache=True)
def observer_model_terms(inertia, bias, I_m, N_m, torque, dm):
    """(ok, a, g): a = (I~ + dm I_m)^-1 (T - N~ - dm N_m), g = da/d(dm) = -(I~ + dm I_m)^-1 (I_m a + N_m)."""
    LU, perm, ok = lu_factor(inertia + dm * I_m)
    if not ok:
        return False, np.zeros(torque.size), np.zeros(torque.size)
    a = lu_solve_vec(LU, perm, torque - bias - dm * N_m)
    g = -lu_solve_vec(LU, perm, mv(I_m, a) + N_m)
    return True, a, g


@njit(cache=True)
def observer_correct(OF, h, block, phi_m, a, g):
    """The prediction under (a, g) and the correction by phi_m (see the module): (ok, phi_hat,
    phidot_hat, dm_hat, P_mm, new block (torque slot kept))."""
    n = phi_m.size
    N = 2 * n + 1
    R, q, drift = OF[OF_R], OF[OF_Q], OF[OF_DRIFT]
    at_P = 2 + 2 * n
    at_T = at_P + N * N
    new = block.copy()
    phi = block[1 : 1 + n]
    phidot = block[1 + n : 1 + 2 * n]
    dm = block[1 + 2 * n]
    P = block[at_P:at_T].copy().reshape((N, N))
    x = np.empty(N)
    for i in range(n):
        x[i] = phi[i] + h * phidot[i] + (0.5 * h * h) * a[i]
        x[n + i] = phidot[i] + h * a[i]
    x[2 * n] = dm
    F = np.eye(N)
    for i in range(n):
        F[i, n + i] = h
        F[i, 2 * n] = (0.5 * h * h) * g[i]
        F[n + i, 2 * n] = h * g[i]
    P = mm(mm(F, P), F.T.copy())
    for i in range(n):
        P[i, i] += q * h**3 / 3.0
        P[i, n + i] += q * h * h / 2.0
        P[n + i, i] += q * h * h / 2.0
        P[n + i, n + i] += q * h
    P[2 * n, 2 * n] += drift * h
    r = phi_m - x[:n]
    S = P[:n, :n].copy()
    for i in range(n):
        S[i, i] += R
    L, ok = cholesky(S)
    if not ok:
        return False, phi.copy(), phidot.copy(), dm, 0.0, new
    K = upper_solve_mat(L, lower_solve_mat(L, P[:n, :].copy())).T.copy()  # P C^T S^-1
    x = x + mv(K, r)
    A = np.eye(N)
    for i in range(N):
        for j in range(n):
            A[i, j] -= K[i, j]
    P = mm(mm(A, P), A.T.copy()) + R * mm(K, K.T.copy())
    for i in range(2 * n + 1):
        new[1 + i] = x[i]
    new[at_P:at_T] = P.ravel()
    return True, x[:n].copy(), x[n : 2 * n].copy(), x[2 * n], P[2 * n, 2 * n], new


def observe(constants, period: float, memory, phi_m, model_terms):
    """One sample: (phi_hat, phidot_hat, dm_hat, P_mm, new memory).

    ``constants``: :func:`observer_constants`. ``model_terms(phi, phidot, torque, dm)`` returns
    (a, g) of the controller's model (see the module; :func:`observer_model_terms` computes them
    from the model's I~, N~, I_m, N_m). The torque slot of the new memory is left for the caller
    (the torque the plant receives over the next period, written once known). The first sample
    starts the filter at (phi_m, 0, 0) with the prior covariance."""
    OF = np.ascontiguousarray(constants, dtype=float)
    block = np.ascontiguousarray(memory, dtype=float)
    phi_m = np.ascontiguousarray(phi_m, dtype=float)
    n = phi_m.size
    seen, phi, phidot, dm, dmc, torque = observer_state(OF, block, n)
    if not seen:
        return observer_start(OF, block, phi_m)
    a, g = model_terms(phi, phidot, torque, dmc)
    ok, phi_hat, phidot_hat, dm_hat, P_mm, new = observer_correct(
        OF, float(period), block, phi_m, np.ascontiguousarray(a, dtype=float), np.ascontiguousarray(g, dtype=float))
    if not ok:
        raise ValueError("velocity observer: the innovation covariance is not positive definite")
    return phi_hat, phidot_hat, float(dm_hat), float(P_mm), new
