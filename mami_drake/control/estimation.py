"""On-line estimation of the payload mass from the measured motion and the applied torques.

The reduced dynamics are affine in the payload mass m (the mechanism's payload
sensitivity): I*(m) = I~ + (m - m~) I_m, N(m) = N~ + (m - m~) N_m, with I~, N~ the model at the
nominal m~. Over one control period [t_{k-1}, t_k] the torque T_{k-1} is held, so at the
period's midpoint

    T_{k-1} - I~ a - N~ = (m - m~) (I_m a + N_m) + O(h^2),   a = (phidot_k - phidot_{k-1}) / h,

n_phi equations in the one unknown dm = m - m~. They are weighted by L^-1 (I~ = L L^T), which
puts every joint's equation in the same units, whatever the ratio of the macro and micro
inertias, and accumulated by least squares with exponential forgetting (recursive least
squares on a scalar):

    S_k = lam S_{k-1} + |L^-1 phi_k|^2,   R_k = lam R_{k-1} + (L^-1 phi_k) . (L^-1 y_k),
    dm_hat = R_k / S_k,   E_k = lam E_{k-1} + |L^-1 (y_k - dm_hat phi_k)|^2.

The estimate is projected onto the declared set [m~ (1 - r), m~ (1 + r)]. Its radius, the
uncertainty the robust term must still cover, is the declared one, r m~, until the motion has
excited the regressor (S_k >= ``min_excitation``), and then the least-squares standard error
times ``confidence``, confidence sqrt(E_k / (n_eff n_phi) / S_k), plus a floor, never more than the
declared set allows (docs/adaptive.md).

A payload picked up or dropped mid-run would take the forgetting time (1 s) to forget. A change
test catches it instead: the newest residual |L^-1 (y_k - dm_hat phi_k)|^2 over its running
mean E_{k-1} / n_eff is about chi^2 with n_phi degrees of freedom while the payload is the
one fitted; its exponential average (time constant ``change_time``) has mean n_phi and
standard deviation sqrt(2 n_phi (1 - c) / (1 + c)), c = exp(-h / change_time). Above
``change_sigmas`` (100) of those, the regression restarts from the newest sample; the test resumes
once the regression holds the average's window again, 1 / (1 - c) samples (measured: the
paper's motion on the exact plant with a 20 % step detects it at the first period after, and
it never fires without one, on the exact plant or on SAP at 1 ms and 0.1 ms; on SAP a step is
caught only where it stands out of the model's mismatch, see ``change_sigmas``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem, ValueProducer

from mami_drake.kernels.jit import NOT_POSITIVE_DEFINITE, OK, njit
from mami_drake.kernels.linalg import cholesky, dot, lower_solve_vec, mv
from mami_drake.mechanisms.base import ClosureError, MacroMicroMechanism

__all__ = [
    "EstimatorSettings", "PayloadEstimator", "ESTIMATE_SIZE", "change_test", "estimator_constants",
    "estimator_memory_size", "estimator_torque_slot", "estimator_endpoint_slot", "estimator_midpoint",
    "estimator_update", "REGRESSIONS", "RADIUS_NOISE",
]

# The estimator's constants (estimator_constants), by name.
EF_FORGETTING, EF_MIN_EXCITATION, EF_CONFIDENCE, EF_RADIUS_FLOOR, EF_M_LOW, EF_M_HIGH = 0, 1, 2, 3, 4, 5
EF_DECLARED, EF_PERIOD, EF_CHANGE_C, EF_CHANGE_THRESHOLD, EF_M_NOMINAL = 6, 7, 8, 9, 10
EF_ENDPOINT, EF_FILTER, EF_CORRELATION = 11, 12, 13
EF_BLOCK, EF_MIN_BLOCKS = 14, 15
N_EF = 16
# Its memory: [seen, phi_prev (n), phidot_prev (n), torque_prev (n), S, R, E, n_eff, change]:
# the vectors start at 1 + k n (k below), the sums at 1 + 3 n + (their index below). With the
# "endpoint" regression it goes on (from 6 + 3 n) with the end-point loop's sample (4 n + 1,
# written by the caller: a, torque, phi, phidot, valid) and the low-pass's two sections
# (phi_w, y_w each: 4 n), then the radius's batch means (EB_*: N_EB).
EM_SEEN = 0
EM_PHI_PREV, EM_PHIDOT_PREV, EM_TORQUE_PREV = 0, 1, 2
EM_S, EM_R, EM_E, EM_NEFF, EM_CHANGE = 0, 1, 2, 3, 4
REGRESSIONS = ("auto", "encoders", "endpoint")
RADIUS_NOISE = ("batch", "filter")
# The "endpoint" regression's batch means of the score phi_w . r_w (radius_noise "batch"): the
# open block's score sum, regressor energy and sample count, then the closed blocks' sum of
# squared score sums, their regressor energy and their count.
EB_SCORE, EB_ENERGY, EB_SAMPLES, EB_SQUARES, EB_ENERGY_CLOSED, EB_BLOCKS = 0, 1, 2, 3, 4, 5
N_EB = 6


def estimator_memory_size(n: int, endpoint: bool = False) -> int:
    """Size of the estimator's memory for n_phi = n (``endpoint``: with the "endpoint" regression)."""
    return 6 + 3 * n + ((4 * n + 1) + 4 * n + N_EB if endpoint else 0)


def estimator_endpoint_slot(n: int) -> slice:
    """Where the caller writes the end-point loop's regression sample (its ``payload_regression``,
    4 n + 1) in the estimator's memory ("endpoint" regression only)."""
    return slice(6 + 3 * n, 6 + 7 * n + 1)


def estimator_torque_slot(n: int) -> slice:
    """Where the caller writes the torque held over the next period in the estimator's memory."""
    return slice(1 + EM_TORQUE_PREV * n, 1 + (EM_TORQUE_PREV + 1) * n)

ESTIMATE_SIZE = 2
"""The estimator's output: (m_hat [kg], radius [kg])."""


@dataclass  # mutable: a scenario config, loaded by yaml_load_typed (mami_drake/scenario.py)
class EstimatorSettings:
    """Settings of the payload estimator (docs/adaptive.md)."""

    forgetting_time: float = 1.0
    """Time constant of the exponential forgetting [s]: lam = exp(-h / this)."""
    min_excitation: float = 1e-2
    """Below this weighted regressor energy S_k (a sum of |L^-1 (I_m a + N_m)|^2, in
    (rad/s^2)^2 per kg), the data do not yet determine m, and the radius stays the declared one."""
    confidence: float = 3.0
    """Multiple of the least-squares standard error taken as the radius (three sigma)."""
    radius_floor: float = 1e-3
    """Smallest radius, relative to m~ (0.1 %): what the O(h^2) regression error can hide."""
    change_time: float = 0.005
    """Time constant of the change test's exponential average of the normalized residual [s]."""
    change_sigmas: float = 100.0
    """The change test's threshold in standard deviations of that average (see the module):
    the residuals are not Gaussian (on SAP at 0.1 ms the average reached 17.9, 11 standard
    deviations, with no change), while a 20 % payload step on the exact plant drives it to
    4e4 - 1e11; 100 standard deviations (a threshold of 115 for six joints at 1 kHz) lies 6x
    above the largest excursion seen without a change. On SAP the residual is the model's
    mismatch more than the payload's: a step at 1 s reached 4e4 (caught), one at 0.5 s only 57
    at 1 ms and 12 at 0.1 ms (not caught: the forgetting follows it)."""
    change_detection: bool = True
    """Whether the change test runs at all (false: the regression only forgets, with its
    ``forgetting_time``; ``change_time`` and ``change_sigmas`` are then unused)."""
    regression: str = "encoders"
    """Where the regression's motion and torque come from (docs/adaptive.md section 6):

    - "encoders" (the default): the law's measured (phi, phidot) at its samples, and the torque
      held over the period (or the end-point loop's ``period_torque``): the regression above;
    - "endpoint": the end-point loop's ``payload_regression`` (control/micro_loop.py, step 7): the
      link angles its sensor shows (the encoders' plus the deflection, transmission error and
      ringing they miss), their acceleration and the torque the plant received over the same
      span, both sides low-passed at ``endpoint_filter``. Needs the controller wired to an
      end-point loop (SampledMamiController's ``endpoint_regression`` input);
    - "auto": "endpoint" where the sampled controller takes an end-point loop's torque
      (``applied_torque_input``, the end-point stage with a loop), else "encoders".

    On a compliant macro the encoders' acceleration misses the gears' deflection dynamics, as
    large as the motion's own (2.9 against 2.3 rad/s^2 RMS on the shoulder in the micro-stage
    study's (b)), and the "encoders" regression ends at the declared set's edge (24 kg against the
    true 36 kg at +20 %); the "endpoint" one ends within 0.02 %. It is not the default, which
    keeps every run without an end-point loop as it was; the shipped macro-micro scenarios set it.
    Its radius is ``radius_noise``'s: with "filter" it stayed at the declared 6 kg all run, and the
    robust term at the declared set cost (b) on plants it was not tuned to (friction doubled:
    2.18 um against 1.42 with "batch"; docs/adaptive.md section 6)."""
    endpoint_filter: float = 10.0
    """The "endpoint" regression's low-pass corner [Hz]: two first-order sections, each
    y += b (x - y), b = 1 - exp(-2 pi f h), applied to both sides of the weighted regression
    equation (linear, so the fit is unchanged by it). The reading's noise differenced twice is
    white in the acceleration at sigma_u sqrt(6) / T^2 (2.4 m/s^2 at 1 um over a 1 ms period, as
    large as the motion's); through the filter it is about sigma_u (2 pi f)^2 (4 mm/s^2 at 10 Hz).
    Unfiltered the fit ends 300 % off; 2-10 Hz end within 0.1 % (offline on the study's logs;
    10 Hz converges first)."""
    radius_noise: str = "batch"
    """How the "endpoint" regression's radius counts the residual's correlation:

    - "batch": from the data, by batch means of the score z_k = phi_w,k . r_w,k (the filtered
      regressor times the fit's residual): the estimate's error is sum z / S, and its variance
      is the long-run variance of z, estimated as kappa S with kappa = (sum over closed blocks
      of (sum z)^2) / (sum over them of |phi_w|^2), blocks of ``radius_block``; until
      ``radius_min_blocks`` blocks have closed, "filter" below. The residual is mostly the
      reading's noise differenced twice, whose spectrum vanishes at zero frequency: it averages
      out of the regression far faster than white noise would, and "filter" overstates the
      radius about tenfold (3 sigma 8-13 kg where the estimate is within 0.8 kg, the
      micro-stage study's (b) with friction doubled), which keeps the robust term at the
      declared radius all run;
    - "filter": the residual taken as white before the low-pass: its variance E / (n_eff n)
      times the filter's integrated autocorrelation time (64 samples at 10 Hz).

    The radius is a statistical claim either way; every run checks it against the true mass
    (metrics.json ``estimate_check.interval_holds``)."""
    radius_block: float = 0.2
    """The batch means' block [s] ("batch"): long against the low-pass's correlation (its
    integrated autocorrelation time is 64 samples at 10 Hz), so the blocks' score sums are
    nearly independent and each holds nearly all of its share of the long-run variance. For a
    residual white before the filter, a block of 0.2 s holds 88 % of it (the radius 94 %), 0.1 s
    only 76 %."""
    radius_min_blocks: int = 3
    """Closed blocks before the batch-means radius is used ("batch"); "filter"'s until then."""

    def __post_init__(self):
        if not isinstance(self.change_detection, bool):
            raise ValueError(f"EstimatorSettings.change_detection must be true or false, got {self.change_detection!r}")
        if self.regression not in REGRESSIONS:
            raise ValueError(f"EstimatorSettings.regression must be one of {REGRESSIONS}, got {self.regression!r}")
        if self.radius_noise not in RADIUS_NOISE:
            raise ValueError(f"EstimatorSettings.radius_noise must be one of {RADIUS_NOISE}, got {self.radius_noise!r}")
        b = self.radius_min_blocks
        if isinstance(b, bool) or not isinstance(b, int) or b < 2:
            raise ValueError(f"EstimatorSettings.radius_min_blocks must be a whole number >= 2, got {b!r}")
        for name in ("forgetting_time", "min_excitation", "confidence", "radius_floor", "change_time",
                     "change_sigmas", "endpoint_filter", "radius_block"):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"EstimatorSettings.{name} must be a positive finite number, got {v!r}")


def change_test(settings: EstimatorSettings, period: float, n: int) -> tuple[float, float]:
    """(c, threshold) of the change test: the average's coefficient exp(-h / change_time) and
    n + change_sigmas sd, sd = sqrt(2 n (1 - c) / (1 + c)) the standard deviation of an
    exponential average of chi^2(n) samples. With ``change_detection`` off the threshold is
    infinite: the test never fires."""
    c = math.exp(-period / settings.change_time)
    if not settings.change_detection:
        return c, math.inf
    return c, n + settings.change_sigmas * math.sqrt(2.0 * n * (1.0 - c) / (1.0 + c))


def estimator_constants(settings: EstimatorSettings, period: float, n: int, m_nominal: float,
                        relative_mass_uncertainty: float) -> np.ndarray:
    """The estimator's constants as :func:`estimator_update` reads them (``EF_*`` order)."""
    r, m_nom = relative_mass_uncertainty, float(m_nominal)
    EF = np.zeros(N_EF)
    EF[EF_FORGETTING] = math.exp(-period / settings.forgetting_time)
    EF[EF_MIN_EXCITATION] = settings.min_excitation
    EF[EF_CONFIDENCE] = settings.confidence
    EF[EF_RADIUS_FLOOR] = settings.radius_floor * m_nom
    EF[EF_M_LOW], EF[EF_M_HIGH] = m_nom * (1.0 - r), m_nom * (1.0 + r)
    EF[EF_DECLARED] = r * m_nom
    EF[EF_PERIOD] = period
    EF[EF_CHANGE_C], EF[EF_CHANGE_THRESHOLD] = change_test(settings, period, n)
    EF[EF_M_NOMINAL] = m_nom
    if settings.regression == "endpoint":
        b = 1.0 - math.exp(-2.0 * math.pi * settings.endpoint_filter * period)
        EF[EF_ENDPOINT], EF[EF_FILTER] = 1.0, b
        EF[EF_CORRELATION] = filter_correlation_time(b)
        if settings.radius_noise == "batch":
            block = settings.radius_block / period
            if block < 1.0 or abs(block - round(block)) > 1e-9 * block:
                raise ValueError(f"EstimatorSettings.radius_block {settings.radius_block:g} s must be a whole "
                                 f"number of control periods ({period:g} s)")
            EF[EF_BLOCK], EF[EF_MIN_BLOCKS] = float(round(block)), float(settings.radius_min_blocks)
    elif settings.regression != "encoders":
        raise ValueError(f"the estimator's regression {settings.regression!r} must be resolved to 'encoders' or "
                         "'endpoint' where it is wired (SampledMamiController resolves 'auto')")
    return EF


def filter_correlation_time(b: float) -> float:
    """The integrated autocorrelation time [samples] of white noise through the "endpoint"
    regression's low-pass (two sections of coefficient b): 1 + 2 sum of its autocorrelation. The
    fit's samples are that much less independent than their count says: the radius widens by its
    square root."""
    c = 1.0 - b
    k = np.arange(int(60.0 / b) + 10)
    g = b * b * (k + 1) * c**k  # the two sections' impulse response
    r = np.correlate(g, g, mode="full")[g.size - 1 :]
    return float(1.0 + 2.0 * r[1:].sum() / r[0])


@njit(cache=True)
def estimator_midpoint(EF, mem, phi, phidot):
    """(seen, a, phi_mid, phidot_mid): the period's mean acceleration and its midpoint state,
    at which the caller evaluates the model for :func:`estimator_update`."""
    n = phi.size
    if EF[EF_ENDPOINT] > 0.5:
        # The end-point loop's sample (written by the caller): its acceleration and midpoint state.
        o = 6 + 3 * n
        return mem[o + 4 * n] > 0.5, mem[o : o + n].copy(), mem[o + 2 * n : o + 3 * n].copy(), \
            mem[o + 3 * n : o + 4 * n].copy()
    h = EF[EF_PERIOD]
    phi_p = mem[1 + EM_PHI_PREV * n : 1 + (EM_PHI_PREV + 1) * n]
    phidot_p = mem[1 + EM_PHIDOT_PREV * n : 1 + (EM_PHIDOT_PREV + 1) * n]
    a = (phidot - phidot_p) / h
    phi_mid = 0.5 * (phi + phi_p)
    phidot_mid = 0.5 * (phidot + phidot_p)
    return mem[EM_SEEN] > 0.5, a, phi_mid, phidot_mid


@njit(cache=True)
def estimator_update(EF, mem, phi, phidot, a, inertia, bias, I_m, N_m):
    """One sample (see the module): (status, new memory (torque slot kept), m_hat, radius).

    ``a`` and the model at the period's midpoint (I~, N~, I_m, N_m) come from
    :func:`estimator_midpoint`; at the first sample (nothing seen) they are not read. With the
    "endpoint" regression the torque is the end-point loop's sample's, both sides of the weighted
    equation are low-passed before they enter the sums, a sample the loop flags invalid leaves
    the sums as they are (the estimate stands), and the radius counts the filtered samples as
    ``EF_CORRELATION`` times fewer."""
    n = phi.size
    if EF[EF_ENDPOINT] > 0.5:
        return _endpoint_update(EF, mem, a, inertia, bias, I_m, N_m)
    lam = EF[EF_FORGETTING]
    min_exc = EF[EF_MIN_EXCITATION]
    conf = EF[EF_CONFIDENCE]
    floor = EF[EF_RADIUS_FLOOR]
    m_low, m_high = EF[EF_M_LOW], EF[EF_M_HIGH]
    declared = EF[EF_DECLARED]
    m_nom = EF[EF_M_NOMINAL]
    new = mem.copy()
    o = 1 + 3 * n
    S, R, E, n_eff, change = mem[o + EM_S], mem[o + EM_R], mem[o + EM_E], mem[o + EM_NEFF], mem[o + EM_CHANGE]
    c, threshold = EF[EF_CHANGE_C], EF[EF_CHANGE_THRESHOLD]
    m_hat, radius = m_nom, declared
    if mem[EM_SEEN] > 0.5:
        torque_p = mem[1 + EM_TORQUE_PREV * n : 1 + (EM_TORQUE_PREV + 1) * n]
        L, ok = cholesky(inertia)
        if not ok:
            return NOT_POSITIVE_DEFINITE, new, m_hat, radius
        phi_w = lower_solve_vec(L, mv(I_m, a) + N_m)  # regressor, weighted by L^-1
        y_w = lower_solve_vec(L, torque_p - mv(inertia, a) - bias)
        S = lam * S + dot(phi_w, phi_w)
        R = lam * R + dot(phi_w, y_w)
        n_eff = lam * n_eff + 1.0
        if S >= min_exc:
            dm = R / S
            res = y_w - dm * phi_w
            residual = dot(res, res)
            if E > 0.0 and n_eff * (1.0 - c) >= 1.0:
                # The change test: |residual|^2 over its running mean E / n_eff is ~chi^2(n)
                # (tested once the regression holds the average's window, change_time / h).
                change = c * change + (1.0 - c) * (residual * n_eff / E)
                if change > threshold:
                    # The payload changed: restart the regression from this sample.
                    S, R, E, n_eff = dot(phi_w, phi_w), dot(phi_w, y_w), 0.0, 1.0
                    dm = R / S
                    res = y_w - dm * phi_w
                    residual = dot(res, res)
                    change = 0.0
            E = lam * E + residual
            m_hat = min(max(m_nom + dm, m_low), m_high)
            stderr = math.sqrt(E / (S * max(n_eff, 1.0) * n))  # sigma^2 = E / (n_eff n)
            radius = conf * stderr + floor
            radius = min(radius, declared)
    new[EM_SEEN] = 1.0
    new[1 + EM_PHI_PREV * n : 1 + (EM_PHI_PREV + 1) * n] = phi
    new[1 + EM_PHIDOT_PREV * n : 1 + (EM_PHIDOT_PREV + 1) * n] = phidot
    new[o + EM_S], new[o + EM_R], new[o + EM_E], new[o + EM_NEFF], new[o + EM_CHANGE] = S, R, E, n_eff, change
    return OK, new, m_hat, radius


@njit(cache=True)
def _endpoint_update(EF, mem, a, inertia, bias, I_m, N_m):
    """:func:`estimator_update` with the "endpoint" regression."""
    n = a.size
    lam = EF[EF_FORGETTING]
    m_low, m_high = EF[EF_M_LOW], EF[EF_M_HIGH]
    declared = EF[EF_DECLARED]
    m_nom = EF[EF_M_NOMINAL]
    b = EF[EF_FILTER]
    new = mem.copy()
    o = 1 + 3 * n
    S, R, E, n_eff, change = mem[o + EM_S], mem[o + EM_R], mem[o + EM_E], mem[o + EM_NEFF], mem[o + EM_CHANGE]
    c, threshold = EF[EF_CHANGE_C], EF[EF_CHANGE_THRESHOLD]
    x = 6 + 3 * n  # the loop's sample
    f = x + 4 * n + 1  # the low-pass: section 1 (phi_w, y_w), section 2 (phi_w, y_w)
    g = f + 4 * n  # the radius's batch means (EB_*)
    if mem[x + 4 * n] > 0.5:
        torque = mem[x + n : x + 2 * n]
        L, ok = cholesky(inertia)
        if not ok:
            return NOT_POSITIVE_DEFINITE, new, m_nom, declared
        phi_w = lower_solve_vec(L, mv(I_m, a) + N_m)
        y_w = lower_solve_vec(L, torque - mv(inertia, a) - bias)
        for sec in range(2):
            at = f + 2 * n * sec
            zp = mem[at : at + n] + b * (phi_w - mem[at : at + n])
            zy = mem[at + n : at + 2 * n] + b * (y_w - mem[at + n : at + 2 * n])
            new[at : at + n] = zp
            new[at + n : at + 2 * n] = zy
            phi_w, y_w = zp, zy
        S = lam * S + dot(phi_w, phi_w)
        R = lam * R + dot(phi_w, y_w)
        n_eff = lam * n_eff + 1.0
        if S >= EF[EF_MIN_EXCITATION]:
            res = y_w - (R / S) * phi_w
            residual = dot(res, res)
            if E > 0.0 and n_eff * (1.0 - c) >= 1.0:
                change = c * change + (1.0 - c) * (residual * n_eff / E)
                if change > threshold:
                    S, R, E, n_eff = dot(phi_w, phi_w), dot(phi_w, y_w), 0.0, 1.0
                    res = y_w - (R / S) * phi_w
                    residual = dot(res, res)
                    change = 0.0
                    for k in range(N_EB):  # the residual before the change says nothing of the one after
                        new[g + k] = 0.0
            E = lam * E + residual
            if EF[EF_BLOCK] > 0.0:
                # The batch means of the score (radius_noise "batch").
                new[g + EB_SCORE] += dot(phi_w, res)
                new[g + EB_ENERGY] += dot(phi_w, phi_w)
                new[g + EB_SAMPLES] += 1.0
                if new[g + EB_SAMPLES] >= EF[EF_BLOCK] - 0.5:
                    new[g + EB_SQUARES] += new[g + EB_SCORE] ** 2
                    new[g + EB_ENERGY_CLOSED] += new[g + EB_ENERGY]
                    new[g + EB_BLOCKS] += 1.0
                    new[g + EB_SCORE], new[g + EB_ENERGY], new[g + EB_SAMPLES] = 0.0, 0.0, 0.0
    m_hat, radius = m_nom, declared
    if S >= EF[EF_MIN_EXCITATION]:
        m_hat = min(max(m_nom + R / S, m_low), m_high)
        if EF[EF_BLOCK] > 0.0 and new[g + EB_BLOCKS] >= EF[EF_MIN_BLOCKS] - 0.5 and new[g + EB_ENERGY_CLOSED] > 0.0:
            kappa = new[g + EB_SQUARES] / new[g + EB_ENERGY_CLOSED]  # the score's long-run variance per unit S
            stderr = math.sqrt(kappa / S)
        else:
            stderr = math.sqrt(E * EF[EF_CORRELATION] / (S * max(n_eff, 1.0) * n))
        radius = min(EF[EF_CONFIDENCE] * stderr + EF[EF_RADIUS_FLOOR], declared)
    new[EM_SEEN] = 1.0
    new[o + EM_S], new[o + EM_R], new[o + EM_E], new[o + EM_NEFF], new[o + EM_CHANGE] = S, R, E, n_eff, change
    return OK, new, m_hat, radius


class PayloadEstimator(LeafSystem):
    """Recursive least-squares estimate of the payload mass, sampled at the control period.

    .. pydrake_system::

        name: PayloadEstimator
        input_ports:
        - state
        - torque
        - endpoint_regression ("endpoint" regression only)
        output_ports:
        - payload_estimate

    Ports:
        state: the plant's full state (q, v); only the actuated phi, phidot are read.
        torque: the controller's torque in phi's order at the sample; it is the torque held
            over the next period, so the estimator keeps it (discrete state) for the next update.
        endpoint_regression: an end-point loop's ``payload_regression`` (control/micro_loop.py,
            step 7), with ``settings.regression`` "endpoint" ("auto" is "encoders" here).
        payload_estimate: (m_hat, radius) [kg]: the estimate from the data up to the measured
            state now (the newest period's regression included). Before any excitation, and
            at the first sample, (m~, r m~).

    Everything it remembers is discrete state (the previous sample and torque, the sums S,
    R, E), updated once per period, so a result does not depend on the order of evaluations.
    The model's scratch lives in a cache entry per Context.
    """

    def __init__(
        self,
        *,
        model: MacroMicroMechanism,
        period: float,
        relative_mass_uncertainty: float,
        settings: EstimatorSettings | None = None,
        offset: float = 0.0,
    ):
        super().__init__()
        settings = EstimatorSettings() if settings is None else settings
        if settings.regression == "auto":  # standalone, no end-point loop to read: the encoders'
            settings = replace(settings, regression="encoders")
        if not (math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a positive finite time [s], got {period!r}")
        r = relative_mass_uncertainty
        if not (math.isfinite(r) and 0 < r < 1):
            raise ValueError(f"relative_mass_uncertainty must be in (0, 1), got {r!r}")
        self.model = model
        self.period = float(period)
        self.settings = settings
        self.m_nominal = float(model.payload_mass)
        self.m_low, self.m_high = self.m_nominal * (1.0 - r), self.m_nominal * (1.0 + r)
        self.declared_radius = r * self.m_nominal
        self.forgetting = math.exp(-self.period / settings.forgetting_time)
        n = model.n_phi
        self._n = n
        self.change_coefficient, self.change_threshold = change_test(settings, self.period, n)
        self.constants = estimator_constants(settings, self.period, n, self.m_nominal, r)
        """What :func:`estimator_update` reads."""
        self.endpoint = settings.regression == "endpoint"
        """Whether it regresses on an end-point loop's sample (its ``endpoint_regression`` input)."""
        self._mem = self.DeclareDiscreteState(np.zeros(self.memory_size))
        self.state_input = self.DeclareVectorInputPort("state", model.num_positions + model.num_velocities)
        self.torque_input = self.DeclareVectorInputPort("torque", n)
        self.endpoint_input = None
        if self.endpoint:
            self.endpoint_input = self.DeclareVectorInputPort("endpoint_regression", 4 * n + 1)
        self._scratch = self.DeclareCacheEntry(
            "model_scratch",
            ValueProducer(allocate=lambda: AbstractValue.Make(model.make_scratch()), calc=lambda c, v: None),
            {self.nothing_ticket()},
        )
        # The estimate with the newest sample: a function of the measured state and the
        # memory, not of the torque input (the torque enters the next period's regression),
        # so the controller reading it forms no algebraic loop.
        self._estimate = self.DeclareCacheEntry(
            "estimate",
            ValueProducer(allocate=lambda: AbstractValue.Make(None), calc=self._calc_estimate),
            {self.input_port_ticket(self.state_input.get_index()), self.xd_ticket()}
            | ({self.input_port_ticket(self.endpoint_input.get_index())} if self.endpoint else set()),
        )
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, offset, self._update)
        self.estimate_output = self.DeclareVectorOutputPort(
            "payload_estimate",
            ESTIMATE_SIZE,
            lambda context, output: output.SetFromVector(self._estimate.Eval(context)[1]),
            prerequisites_of_calc={self._estimate.ticket()},
        )

    @property
    def memory_size(self) -> int:
        """Size of the estimator's memory (its discrete state)."""
        return estimator_memory_size(self._n, self.endpoint)

    def sample(self, memory, plant_state, *, t: float = 0.0, scratch=None) -> tuple[np.ndarray, np.ndarray]:
        """One sample of the estimator, as a pure function of its memory and the measured state.

        Returns (the new memory, with the torque slot unchanged; (m_hat, radius)) with the
        newest period's regression included. The torque held over the next period is written
        into the memory by the caller (:meth:`_update`), once it is known.
        """
        mem = np.ascontiguousarray(memory, dtype=float)
        meas = self.model.measured(plant_state)
        phi, phidot = np.ascontiguousarray(meas.phi, dtype=float), np.ascontiguousarray(meas.phidot, dtype=float)
        seen, a, phi_mid, phidot_mid = estimator_midpoint(self.constants, mem, phi, phidot)
        if seen:
            try:
                step = self.model.step(phi_mid, phidot_mid, meas.hint, scratch=scratch)
            except ClosureError as exc:
                raise exc.prefixed(f"payload estimator at t={t:.4g} s: ") from exc
            I_m, N_m = self.model.payload_sensitivity(step)
            terms = (step.inertia, step.bias, I_m, N_m)
        else:
            z = np.zeros((self._n, self._n))
            terms = (z, np.zeros(self._n), z, np.zeros(self._n))
        f = np.ascontiguousarray
        status, new, m_hat, radius = estimator_update(self.constants, mem, phi, phidot, a,
                                                      *(f(v, dtype=float) for v in terms))
        if status != OK:
            raise ValueError(f"payload estimator at t={t:.4g} s: the model's I~ is not positive definite")
        return new, np.array([m_hat, radius])

    def _calc_estimate(self, context, abstract_value) -> None:
        """(new memory but the torque, (m_hat, radius)) with the sample at this time."""
        mem = context.get_discrete_state(self._mem).CopyToVector()
        if self.endpoint:
            mem[estimator_endpoint_slot(self._n)] = self.endpoint_input.Eval(context)
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        abstract_value.set_value(
            self.sample(mem, self.state_input.Eval(context), t=context.get_time(), scratch=scratch)
        )

    def _update(self, context, discrete_state) -> None:
        new, _ = self._estimate.Eval(context)
        new = new.copy()
        # The torque computed at this sample is the one held over the next period.
        new[estimator_torque_slot(self._n)] = np.asarray(self.torque_input.Eval(context), dtype=float)
        discrete_state.set_value(self._mem, new)
