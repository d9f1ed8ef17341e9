"""The certificate of one logged run: a bound on ||e_xy(t_k)|| at every sample, and its verdict.

Envelope_k = min(L1 envelope, ellipsoid envelope) (docs/certificate.md §3):

- L1: ||free response|| + sum_j g_(k-1-j) W_j + (intra-hold terms) + integrator term, with g
  the sampled impulse response (:class:`~.channel.SampledChannel`), whose L1 norm is the exact
  worst-case peak gain of the channel;
- ellipsoid: sqrt(gamma V_k), V_(k+1) = (1 - a) V_k + a W_k^2 from the verified SDP certificate
  (:mod:`.sdp`), plus the same intra-hold and integrator terms.

W_j bounds the hold-mean input (:mod:`.inputs`): the payload residual within the interval the
estimator (or the declared set, or the oracle) states, the robust term the controller applied,
and the hold's remainder a priori. The verdict ``holds`` is ||e_xy(t_k)|| <= envelope_k at every
sample; it is evaluated where its assumptions hold (the exact plant, the state known to the
controller, no torque saturation, the true payload inside the admitted interval at every sample).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from mami_drake.verification.channel import sampled_channel
from mami_drake.verification.inputs import (
    SMOOTH_MARGIN,
    SUBINTERVALS,
    InputBounds,
    hold_remainder_bound,
    payload_bounds,
    plan_rates,
    prediction_factor,
    robust_term_effect,
)

__all__ = [
    "CertificateCheck",
    "CertificateSettings",
    "INTEGRATOR_ERROR_BOUND",
    "check_certificate_log",
    "model_terms",
    "settings_from_metrics",
    "settings_from_scenario",
]

INTEGRATOR_ERROR_BOUND = 1e-9
"""[m] added to the envelope for the exact plant's integration error (error-controlled RK3,
accuracy 1e-8). With the exact model under continuous control the logged error of the paper's
run is 3e-11 m (docs/hold_compensation.md §3): all of it integration error; 1e-9 is 30x that."""

AFTER = 0.2
"""The targets compare peaks after this time [s] (after the first hold's transient)."""

LAWS = ("adaptive", "robust_interval", "robust_oracle")


@dataclass(frozen=True)
class CertificateSettings:
    """What the certificate reads of a run's scenario."""

    law: str
    """"adaptive", "robust_interval", "robust_oracle", or another law's name (not certified)."""
    lambdas: tuple[float, ...]
    period: float
    compensated: bool
    relative_mass_uncertainty: float | None
    """r of the law's interval payload set (the adaptive and robust laws); None: the law has none."""
    amplitude: float
    frequency: float
    direction: tuple[float, float, float]
    plant: str
    sampled: bool
    mechanism: str = "parallel"
    nominal_payload_mass: float | None = None
    q_scale: float = 2e4

    @property
    def lambdas_xy(self) -> tuple[float, float]:
        return (float(self.lambdas[0]), float(self.lambdas[1]))


def _law_key(controller_name: str, bounds: str | None, form: str | None) -> str:
    if controller_name == "adaptive":
        return "adaptive"
    if controller_name == "robust" and form == "weighted":
        return "robust_interval" if bounds == "interval" else "robust_oracle"
    return controller_name if form is None else f"{controller_name}_{form}"


def settings_from_scenario(s) -> CertificateSettings:
    """The certificate's settings of a :class:`~mami_drake.simulation.Scenario`."""
    from mami_drake.mechanisms import PLANAR_TASK_DIM

    c, m = s.control.law, s.motion
    gains = c.feedback_gains(PLANAR_TASK_DIM)
    r = c.relative_mass_uncertainty
    return CertificateSettings(
        law=_law_key(c.name, c.bounds, c.form),
        lambdas=tuple(float(v) for v in gains.lambdas), period=float(s.control.period),
        compensated=bool(s.compensates_hold),
        relative_mass_uncertainty=None if r is None else float(r),
        amplitude=float(m.amplitude), frequency=float(m.frequency),
        direction=tuple(float(v) for v in m.path_direction), plant=str(s.plant.kind),
        sampled=bool(s.held), mechanism=str(s.mechanism), nominal_payload_mass=s.payload.nominal_mass,
        q_scale=float(gains.q_scale),
    )


def settings_from_metrics(scenario: Mapping) -> CertificateSettings:
    """The same from the ``scenario`` record of a run's metrics.json (``Scenario.to_dict``); a
    group or field it lacks has its default."""
    from mami_drake.simulation import Scenario

    base = Scenario().to_dict()
    control = {**base["control"], **scenario.get("control", {})}
    motion = {**base["motion"], **scenario.get("motion", {})}
    c = control["law"]
    hold = control.get("hold_compensation")
    if hold is None:
        hold = c.get("law") == "adaptive"
    plant = scenario.get("plant", {}).get("kind", "sap")
    held = plant == "sap" or control.get("sampling", "sampled") == "sampled"
    return CertificateSettings(
        law=_law_key(c.get("law", ""), c.get("bounds"), c.get("form")),
        lambdas=tuple(float(v) for v in c.get("lambdas", (10.0, 10.0))),
        period=float(control["period"]),
        compensated=bool(hold) and held,
        relative_mass_uncertainty=float(c.get("relative_mass_uncertainty", 0.2)),
        amplitude=float(motion["amplitude"]),
        frequency=float(motion["frequency"]),
        direction=tuple(float(v) for v in motion["path_direction"]),
        plant=str(plant), sampled=bool(held), mechanism=str(scenario.get("mechanism", "parallel")),
        nominal_payload_mass=scenario.get("payload", {}).get("nominal_mass"), q_scale=float(c.get("q_scale", 2e4)),
    )


def interval_robust_constant_at(r: float, kappa) -> np.ndarray:
    """The interval law's relay constant at a state, with kappa = lambda_max(m~ L^-1 I_m L^-T) in
    [0, 1] the state's payload share of the inertia (docs/certificate.md §9.5; docs/theorem1.md
    §6.1: eig(E) lies between 0 and kappa delta, not delta):

        c*(kappa) = max((1 - r)^2 / (4 (1 + r) (1 - kappa r)^2), (1 - r)^2 (1 + kappa r) / (4 (1 + r))),

    the two ends of the set (delta = -r: ||S|| <= 1 / (1 - kappa r), lambda_min(S) >= 1; delta = r:
    ||S|| <= 1, lambda_min(S) >= 1 / (1 + kappa r)), each a^2 / (4 b) growing with |delta|. kappa = 1
    gives :func:`interval_robust_constant`."""
    k = np.clip(np.asarray(kappa, dtype=float), 0.0, 1.0)
    lo = (1.0 - r) ** 2 / (4.0 * (1.0 + r) * (1.0 - k * r) ** 2)
    hi = (1.0 - r) ** 2 * (1.0 + k * r) / (4.0 * (1.0 + r))
    return np.minimum(np.maximum(lo, hi), interval_robust_constant(r))


def payload_share(terms: dict, m_nominal: float) -> np.ndarray:
    """kappa_k = lambda_max(m~ L^-1 I_m L^-T) at each state (I~ = L L^T the nominal inertia), raised
    by KAPPA_ROUNDING for its floating-point evaluation; <= 1 because I_0 = I~ - m~ I_m >= 0."""
    L = np.linalg.cholesky(terms["inertia"])
    A = np.linalg.solve(L, terms["I_m"])
    B = np.linalg.solve(L, np.swapaxes(A, -1, -2))  # L^-1 I_m L^-T
    k = m_nominal * np.linalg.eigvalsh((B + np.swapaxes(B, -1, -2)) / 2.0)[:, -1]
    return k * (1.0 + KAPPA_ROUNDING) + KAPPA_ROUNDING


KAPPA_ROUNDING = 1e-9
"""Relative and absolute raise of the computed kappa (a Cholesky, two solves and an eigenvalue of
a 6x6, each ~1e-15 relative at the model's conditioning)."""


def interval_robust_constant(r: float) -> float:
    """c* = 1 / (4 (1 + r)): the constant of dV/dt <= -x^T Q x / 2 + c* for the weighted robust
    term with interval bounds of relative radius r, in place of Eq. (161)'s 1/4
    (docs/certificate.md §4). With a = ||L^T Omega|| / (alpha_o beta) and b = lambda_min(S) / alpha_o,
    Eq. (160) reads dV/dt <= -x^T Q x / 2 + a ||z|| - b ||z||^2 (<= a^2 / (4 b) for ||z|| <= 1; <= 0
    beyond, as a <= b). For a true mass m~ (1 + delta): delta < 0 gives a <= |delta| (1 - r) /
    (r (1 + delta)) and b >= 1 + r; delta > 0 gives a <= delta (1 - r) / r and b >= (1 + r) / (1 + delta).
    a^2 / (4 b) grows with |delta| on both sides; its largest value, at delta = -r, is 1 / (4 (1 + r))."""
    return 0.25 / (1.0 + r)


def continuous_envelopes(t, eps, eps_dot, lambdas, q_scale: float, c: float) -> dict:
    """Theorem 1's envelopes of a run, continuous time (the hold outside the proof):

    - ``corollary1``: Corollary 1 as checked today, ||eps|| <= sqrt(2 V_b / lambda_min(P)) with
      V_b from Eq. (94) and Eq. (161)'s 1/4;
    - ``theorem1_xy``: ||e_xy|| <= sqrt(2 V_b' lambda_max(C_xy P^-1 C_xy^T)), V_b' from Eq. (94) with
      1/4 replaced by ``c`` (:func:`interval_robust_constant`): the largest ||e_xy|| on the
      ellipsoid {V <= V_b'}.
    """
    from mami_drake.analysis import lyapunov_constants, v_bound
    from mami_drake.control.gains import FeedbackGains

    k = lyapunov_constants(FeedbackGains(tuple(lambdas), q_scale))
    x = np.hstack([eps, eps_dot])
    v0 = float(0.5 * x[0] @ k.P @ x[0])
    vb = v_bound(t, v0, float(t[0]), k.delta_m)
    dm = k.delta_m
    vb_c = c / dm + (v0 - c / dm) * np.exp(-dm * (np.asarray(t) - t[0]))
    n = eps.shape[1]
    C = np.zeros((2, 2 * n))
    C[0, 0] = C[1, 1] = 1.0
    gain_xy = float(np.max(np.linalg.eigvalsh(C @ np.linalg.solve(k.P, C.T))))
    return {
        "corollary1": np.sqrt(np.maximum(vb, 0.0) / (0.5 * k.lambda_min_P)),
        "theorem1_xy": np.sqrt(2.0 * np.maximum(vb_c, 0.0) * gain_xy),
    }


def model_terms(model, phi: np.ndarray, phidot: np.ndarray, q: np.ndarray | None = None) -> dict:
    """The nominal model's G~, I*, N, I_m, N_m and the poses U = (u, u_hat), U_dot at each logged
    (phi, phidot), batched (N, ...).

    Uses the compiled model step where the mechanism has one (the compiled step is checked
    against the mechanism's own at build), else the mechanism's :meth:`step`.
    """
    n = phi.shape[0]
    names = ("G_tilde", "inertia", "bias", "I_m", "N_m", "U", "U_dot", "H_tilde_phidot")
    out = {k: [] for k in names}
    kernel = None
    try:
        kernel = model.compiled_kernel()
    except Exception:  # noqa: BLE001 - no kernel for this mechanism: the reference step below
        kernel = None
    y = None
    if kernel is not None:
        y = kernel.hint_from_positions(q[0]) if q is not None else kernel.home_hint()
    for k in range(n):
        done = False
        if kernel is not None:
            r = kernel.step(phi[k], phidot[k], y)
            if int(r["status"]) == 0:
                for name in names:
                    out[name].append(np.asarray(r[name], dtype=float))
                y = r["y"]
                done = True
        if not done:
            st = model.step(phi[k], phidot[k])
            I_m, N_m = model.payload_sensitivity(st)
            U = np.concatenate([st.actual.u, st.virtual.u])
            U_dot = np.concatenate([st.actual.u_dot, st.virtual.u_dot])
            for name, val in zip(names, (st.G_tilde, st.inertia, st.bias, I_m, N_m, U, U_dot, st.H_tilde_phidot),
                                 strict=True):
                out[name].append(np.asarray(val, dtype=float))
    return {k: np.array(v) for k, v in out.items()}


PLAN_TOLERANCE = 1e-9
"""[m] The logged u_d against the plan of the run's scenario, u_d(0) + A d (1 - cos 2 pi f t)
(Eqs. (117-119)): the diagram's source evaluates that formula (its sine differs from NumPy's in the
last bit, ~1e-17 m at A = 0.15 m), so 1e-9 m is 1e8 ulps of room and ~1e-8 of the amplitude: a
plan whose rates differ by more than ~1e-8 relative from the scenario's is caught."""

STATE_TOLERANCE = 1e-9
"""[m, m/s] The logged eps, eps_dot against the model's pose at the logged joint state minus the
plan (eps = (f(phi) - u_d, f(phi_l, phi_s0) - u_d), Eqs. 33, 35): the same closure solve the
controller ran, to its tolerance (~1e-13 m measured on the paper's runs); 1e-9 m is the
certificate's own integrator term (INTEGRATOR_ERROR_BOUND), and a log whose error was rescaled
by even 1e-6 of a micrometre-scale error fails it."""

RELAY_ROUNDING = 1e-9
"""Relative raise of c*_k when it is compared with y_k^T u1_k on the log (the product of a 12x12
P with x and of the model's terms, each ~1e-15 relative)."""

INTER_SAMPLE_NOTE = ("certified at the samples t_k = k h only; the motion between samples is "
                     "not bounded by this certificate")
"""What every printed certificate says of the time between samples (docs/certificate.md §5)."""


def design_relay_constant(law: str, r: float | None) -> float:
    """The relay constant the law's design gives (Eq. (161) refined, docs/certificate.md §4):
    1 / (4 (1 + r)) with interval bounds of radius r, 1/4 with oracle bounds."""
    if law == "robust_interval":
        if r is None or not (math.isfinite(r) and 0 < r < 1):
            raise ValueError(f"the interval law's relative mass uncertainty must be in (0, 1), got {r!r}")
        return interval_robust_constant(r)
    if law == "robust_oracle":
        return 0.25
    raise ValueError(f"no relay constant for the {law} law (the robust weighted laws have one)")


def check_relay_constant(cert, law: str, r: float | None) -> None:
    """Refuses (:class:`~.sdp.CertificateRefused`) a sampled Theorem 1 certificate whose c* is below
    the design's (:func:`design_relay_constant`): its envelope would charge the relay less than the
    law's inequality y^T u1 <= c* allows (a c* x 0.5 is refused)."""
    from mami_drake.verification.sdp import CertificateRefused

    design = design_relay_constant(law, r)
    if not cert.c_star >= design * (1.0 - 1e-15):
        raise CertificateRefused(f"the certificate's relay constant c* = {cert.c_star:.6g} is below the design's "
                                 f"{design:.6g} ({law}, r = {r})")


def plan_of(settings: CertificateSettings, t: np.ndarray, origin: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(u_d, u_d_dot) of the settings' plan at the times t (Eqs. (117-119)): u_d = origin + A d (1 - cos w t)."""
    w = 2.0 * math.pi * settings.frequency
    d = np.asarray(settings.direction, dtype=float)
    t = np.asarray(t, dtype=float)[:, None]
    return (np.asarray(origin, dtype=float) + settings.amplitude * d * (1.0 - np.cos(w * t)),
            settings.amplitude * w * d * np.sin(w * t))


def log_consistency(log: Mapping, settings: CertificateSettings, terms: dict) -> tuple[str | None, dict]:
    """The log's internal consistency (docs/certificate.md §5): (None or the first failure, the
    deviations). Checked:

    - the plan: the logged u_d is the plan of the run's scenario (the amplitude, frequency and
      direction the hold-remainder bound's rates are computed from), within PLAN_TOLERANCE;
    - eps against the state: eps = (f(phi) - u_d, f(phi_l, phi_s0) - u_d) and eps_dot likewise
      (Eqs. (33, 35)), with f the model's pose at the logged joint state (``terms["U"]``,
      ``terms["U_dot"]``), within STATE_TOLERANCE.
    """
    t = np.asarray(log["t"], dtype=float)
    u_d = np.asarray(log["u_d"], dtype=float)
    eps = np.asarray(log["eps"], dtype=float)
    eps_dot = np.asarray(log["eps_dot"], dtype=float)
    m = u_d.shape[1]
    if eps.shape[1] != 2 * m or terms["U"].shape != eps.shape:
        raise ValueError(f"log fields eps {eps.shape}, u_d {u_d.shape} do not fit the model's task ({m})")
    plan, plan_dot = plan_of(settings, t, u_d[0])
    dev = {"plan": float(np.max(np.abs(u_d - plan)))}
    ud2 = np.hstack([u_d, u_d])
    ud2_dot = np.hstack([plan_dot, plan_dot])
    dev["eps"] = float(np.max(np.abs(eps - (terms["U"] - ud2))))
    dev["eps_dot"] = float(np.max(np.abs(eps_dot - (terms["U_dot"] - ud2_dot))))
    if not dev["plan"] <= PLAN_TOLERANCE:
        k = int(np.argmax(np.max(np.abs(u_d - plan), axis=1)))
        return (f"the logged u_d is not the scenario's plan (A = {settings.amplitude:g} m, f = "
                f"{settings.frequency:g} Hz): off by {dev['plan']:.3g} m at t = {t[k]:.4g} s"), dev
    for name in ("eps", "eps_dot"):
        if not dev[name] <= STATE_TOLERANCE:
            ref = eps if name == "eps" else eps_dot
            k = int(np.argmax(np.max(np.abs(ref - ((terms["U"] - ud2) if name == "eps" else
                                                   (terms["U_dot"] - ud2_dot))), axis=1)))
            return (f"the logged {name} is not the model's pose at the logged joint state minus the plan: off by "
                    f"{dev[name]:.3g} at t = {t[k]:.4g} s"), dev
    return None, dev


def relay_on_log(settings: CertificateSettings, terms: dict, T_s, T_r, m_nom: float, m_true: float,
                 eps, eps_dot) -> np.ndarray:
    """y_k^T u1_k at the true mass on every hold of a robust run (y = B^T P x_k with the law's P,
    Eq. (85); u1_k = p(m_true; t_k), docs/certificate.md §9.1): the Appendix's inequality the
    sampled Theorem 1 rests on, y^T u1 <= c*, checked on the log."""
    from mami_drake.analysis import lyapunov_P
    from mami_drake.control.gains import FeedbackGains
    from mami_drake.verification.inputs import payload_input

    n = eps.shape[0]
    j = np.arange(n - 1)
    start = {k: v[j] for k, v in terms.items()}
    u1 = payload_input(start, T_s[j], T_r[j], m_nom, np.full(n - 1, m_nom), m_true)
    P = np.asarray(lyapunov_P(FeedbackGains(tuple(settings.lambdas), settings.q_scale)))
    x = np.hstack([eps, eps_dot])[j]
    y = (x @ P.T)[:, u1.shape[1]:]
    return np.einsum("ki,ki->k", y, u1)


@dataclass(frozen=True)
class CertificateCheck:
    """The certificate of one run against its measured ||e_xy|| at the samples.

    Attributes:
        law, applicable, reason: the law certified; whether the certificate's assumptions hold
            for this run (else ``reason`` says which fails, and ``holds`` is None).
        holds: ||e_xy(t_k)|| <= envelope_k at every sample.
        margin: min_k (envelope_k - ||e_xy,k||) [m].
        peak_envelope, peak_measured: over the whole run; peak_envelope_after,
            peak_measured_after, ratio_after: after AFTER seconds (what the targets compare).
        decisive: "L1", "ellipsoid" or "sampled Theorem 1": the envelope that is lowest at the
            peak after AFTER.
        l1_gain, l1_gain_error, ellipsoid_gain: the channel's exact peak gain (1/lambda^2) with
            its error bound, and the verified ellipsoid's (>= the L1, by definition).
        input_bound_peak, hold_remainder: max_j W_j and the a-priori H [m/s^2].
        interval_holds: whether the true mass was inside the admitted interval at every sample.
        consistent, inconsistency, deviations: whether the log is internally consistent
            (:func:`log_consistency`), the first failure, and the deviations measured.
        relay_holds, relay_use: for the robust laws, whether y_k^T u1_k <= c*_k at the true mass
            on every hold (:func:`relay_on_log`), and the largest ratio.
        margin_tight, margin_t, margin_k: the tightest margin after t = 0 and where it is (at t = 0 the envelope is
            the measured error plus INTEGRATOR_ERROR_BOUND by construction).
        min_ratio, min_ratio_t: the smallest envelope / measured after t = 0 and where.
        tier: "a posteriori": the envelope is built from this run's logged torques and states.
    """

    law: str
    applicable: bool
    reason: str | None
    holds: bool | None
    margin: float | None = None
    peak_envelope: float | None = None
    peak_measured: float | None = None
    peak_envelope_after: float | None = None
    peak_measured_after: float | None = None
    ratio_after: float | None = None
    decisive: str | None = None
    l1_gain: float | None = None
    l1_gain_error: float | None = None
    ellipsoid_gain: float | None = None
    input_bound_peak: float | None = None
    hold_remainder: float | None = None
    interval_holds: bool | None = None
    continuous_envelope_after: float | None = None
    continuous_ratio_after: float | None = None
    t: np.ndarray | None = field(default=None, repr=False)
    envelope: np.ndarray | None = field(default=None, repr=False)
    envelope_l1: np.ndarray | None = field(default=None, repr=False)
    envelope_ellipsoid: np.ndarray | None = field(default=None, repr=False)
    envelope_sampled_theorem1: np.ndarray | None = field(default=None, repr=False)
    sampled_theorem1: object | None = field(default=None, repr=False)
    sampled_theorem1_inputs: dict | None = field(default=None, repr=False)
    sampled_theorem1_after: float | None = None
    measured: np.ndarray | None = field(default=None, repr=False)
    inputs: InputBounds | None = field(default=None, repr=False)
    continuous: dict | None = field(default=None, repr=False)
    consistent: bool | None = None
    inconsistency: str | None = None
    deviations: dict | None = None
    relay_holds: bool | None = None
    relay_use: float | None = None
    margin_tight: float | None = None
    margin_t: float | None = None
    margin_k: int | None = None
    min_ratio: float | None = None
    min_ratio_t: float | None = None
    sampled_theorem1_refused: str | None = None
    tier: str = "a posteriori"

    @property
    def status(self) -> str:
        """"not applicable", "log inconsistent", "hypothesis failed" (the true payload left the
        admitted interval, or the relay inequality failed on the log), "violated" or "holds"."""
        if not self.applicable:
            return "not applicable"
        if self.consistent is False:
            return "log inconsistent"
        if self.interval_holds is False or self.relay_holds is False:
            return "hypothesis failed"
        return "holds" if self.holds else "violated"

    @property
    def verdict(self) -> str:
        st = self.status
        if st == "not applicable":
            return f"not applicable ({self.reason})"
        if st == "log inconsistent":
            return f"log inconsistent ({self.inconsistency}): not certified"
        if st == "hypothesis failed":
            what = self.reason or "a hypothesis of the certificate failed"
            seen = "exceeded" if not self.holds else "not exceeded"
            return f"hypothesis failed ({what}): not certified (the claimed envelope is {seen})"
        return st

    def as_dict(self) -> dict:
        out = {}
        for k in ("law", "applicable", "reason", "holds", "margin", "peak_envelope", "peak_measured",
                  "peak_envelope_after", "peak_measured_after", "ratio_after", "decisive", "l1_gain",
                  "l1_gain_error", "ellipsoid_gain", "input_bound_peak", "hold_remainder", "interval_holds",
                  "continuous_envelope_after", "continuous_ratio_after", "sampled_theorem1_after",
                  "consistent", "inconsistency", "deviations", "relay_holds", "relay_use", "margin_tight",
                  "margin_t", "margin_k", "min_ratio", "min_ratio_t", "sampled_theorem1_refused", "tier"):
            v = getattr(self, k)
            out[k] = float(v) if isinstance(v, float | np.floating) else v
        out["status"] = self.status
        out["verdict"] = self.verdict
        return out


def _ratio(num: float | None, den: float | None) -> float | None:
    """num / den, None when either is missing (a run shorter than AFTER) or den is 0."""
    return None if num is None or den is None or not den > 0 else num / den


def _not_applicable(law: str, reason: str) -> CertificateCheck:
    return CertificateCheck(law=law, applicable=False, reason=reason, holds=None)


def first_order_feedback_term(W0, lam: float, h: float, e_max, ed_max):
    """The feedback's share of an uncompensated hold's first-order remainder (docs/certificate.md
    §2.2). The law is evaluated at t_j, where the remainder r = u''_held - u_d'' - K x vanishes; over
    the hold r' = (drift) - u_d^(3) + 2 lambda e'' + lambda^2 e', so its mean carries
    (2 lambda |e''| + lambda^2 |e'|) h / 2 beside the plan's jerk h / 2. With |e''| <= W + lambda^2 |e| +
    2 lambda |e'| and W = W0 + this term, solved exactly: (lambda^2 e' + 2 lambda (W0 + lambda^2 e +
    2 lambda e')) (h / 2) / (1 - lambda h)."""
    return (lam**2 * ed_max + 2.0 * lam * (W0 + lam**2 * e_max + 2.0 * lam * ed_max)) * (h / 2.0) / (1.0 - lam * h)


DRIFT_MARGIN = 1e-2
"""Relative raise of the held-torque drift's largest hold mean for its supremum within a hold: the
drift moves at the plan's rates (2 pi f ~ 3 /s, 3e-3 per 1 ms hold); 1e-2 is 3x that."""


def held_torque_drift(start: dict, end: dict, T_s: np.ndarray, m_nom: float, m_hat: np.ndarray, h: float,
                      rows=slice(0, 2)) -> tuple[float, float]:
    """(sup ||u^(3)_held||, sup ||u^(4)_held||) on ``rows``: how fast the task acceleration the held
    stabilizing torque gives on the controller's model (at m_hat) drifts over a hold,
    u''_held = G~ I(m_hat)^-1 (T^s_j - N(m_hat)) + H~ phidot, from its values at the hold's two
    ends (the states x_j and x_(j+1), the same torque T^s_j): the hold means, their largest raised
    by DRIFT_MARGIN; the second rate from consecutive holds' means, likewise. This is what a bound
    on e^(3) by the plan's jerk alone misses (docs/certificate.md §2.2)."""
    def acc(st):
        dm = (m_hat - m_nom)[:, None, None]
        I_hat = st["inertia"] + dm * st["I_m"]
        N_hat = st["bias"] + dm[:, :, 0] * st["N_m"]
        a = np.linalg.solve(I_hat, (T_s - N_hat)[..., None])[..., 0]
        return np.einsum("kij,kj->ki", st["G_tilde"], a)[:, rows] + st["H_tilde_phidot"][:, rows]

    rate = (acc(end) - acc(start)) / h
    d1 = float(np.max(np.linalg.norm(rate, axis=1))) * (1.0 + DRIFT_MARGIN)
    d2 = 0.0
    if len(rate) > 1:
        d2 = float(np.max(np.linalg.norm(np.diff(rate, axis=0), axis=1)) / h) * (1.0 + DRIFT_MARGIN)
    return d1, d2


def plate_error_system(ch):
    """The x and y channels of ``ch`` as one system of the plate position error: (Phi, Gamma, C)
    with the state (e_x, e_x', e_y, e_y'), the input w_xy and the output e_xy."""
    phi = np.zeros((4, 4))
    phi[:2, :2], phi[2:, 2:] = ch.phi
    G = np.zeros((4, 2))
    G[:2, 0], G[2:, 1] = ch.gamma
    C = np.zeros((2, 4))
    C[0, 0] = C[1, 2] = 1.0
    return phi, G, C


def _ellipsoid_for(ch):
    from mami_drake.verification.sdp import best_ellipsoid

    return best_ellipsoid(*plate_error_system(ch))


def check_certificate_log(log: Mapping, settings: CertificateSettings, model=None, *,
                          ellipsoid: bool = True, sampled_theorem1: bool = True) -> CertificateCheck:
    """The certificate of a logged run (docs/certificate.md).

    Args:
        log: the run's named arrays (``t``, ``eps``, ``eps_dot``, ``phi``, ``phidot``, ``q``,
            ``torque``, ``torque_robust``; the adaptive law's ``m_hat``, ``radius``;
            ``payload_mass_nominal``, ``payload_mass_true_at``).
        settings: :func:`settings_from_scenario` or :func:`settings_from_metrics`.
        model: the controller's (nominal) mechanism; built from the settings when None.
        ellipsoid: also compute the SDP envelope (cached on disk after the first time).
        sampled_theorem1: for the robust laws, also Theorem 1 under the hold
            (:mod:`.sampled_theorem1`, cached likewise).

    Raises:
        ValueError: a needed log field is missing or misshapen, or the samples are not one per
            control period.
    """
    law = settings.law
    if law not in LAWS:
        return _not_applicable(law, f"no certificate for the {law} law (the adaptive and robust weighted laws)")
    if settings.plant != "exact":
        return _not_applicable(law, f"the {settings.plant} plant: the certificate is of the exact dynamics")
    if not settings.sampled:
        return _not_applicable(law, "continuous control: the certificate is of the sampled loop")
    if "state_from_sensors" in log and bool(np.asarray(log["state_from_sensors"])):
        return _not_applicable(law, "the controller read sensors, not the state")
    if "saturated" in log and np.any(np.asarray(log["saturated"], dtype=bool)):
        return _not_applicable(law, "the torque saturated")
    if "compliant_joints" in log and np.asarray(log["compliant_joints"]).size > 0:
        # The law then reads the encoders corrected for the deflection, not the logged link
        # state, and the plant is not Eq. (1): eps is no function of the logged phi.
        return _not_applicable(law, "compliant gears: the certificate is of the rigid exact dynamics (the "
                                    "disturbed Theorem 1 and the (b) a-priori certificate apply)")
    for name in ("t", "eps", "eps_dot", "phi", "phidot", "torque", "torque_robust", "u_d"):
        if name not in log:
            raise ValueError(f"log has no field {name!r} (the certificate needs it)")
    t = np.asarray(log["t"], dtype=float)
    n = t.size
    h = settings.period
    if n < 3 or not np.allclose(np.diff(t), h, rtol=1e-9, atol=1e-12):
        raise ValueError(f"the certificate needs one log sample per control period ({h:g} s) from t = 0")
    eps = np.asarray(log["eps"], dtype=float)
    eps_dot = np.asarray(log["eps_dot"], dtype=float)
    phi = np.asarray(log["phi"], dtype=float)
    phidot = np.asarray(log["phidot"], dtype=float)
    torque = np.asarray(log["torque"], dtype=float)
    T_r = np.asarray(log["torque_robust"], dtype=float)
    T_s = torque - T_r
    m_nom = float(np.asarray(log["payload_mass_nominal"]))
    m_true_at = (np.asarray(log["payload_mass_true_at"], dtype=float) if "payload_mass_true_at" in log
                 else np.full(n, float(np.asarray(log["payload_mass_true"]))))
    if law == "adaptive":
        m_hat = np.asarray(log["m_hat"], dtype=float)
        radius = np.asarray(log["radius"], dtype=float)
    else:
        m_hat = np.full(n, m_nom)
        radius = np.full(n, settings.relative_mass_uncertainty * m_nom)
    oracle = law == "robust_oracle"
    # The hypothesis: the true mass inside the admitted interval at every sample. When it fails
    # the envelope is still computed from the interval the run claimed, and the measured error
    # may then exceed it: the check reports both (the counter-test of tests/test_certificate.py).
    inside = bool(np.all(np.abs(m_true_at - m_hat) <= radius + 1e-9 * m_true_at)) if not oracle else True
    if oracle and np.ptp(m_true_at) > 0:
        return _not_applicable(law, "the payload changed during the run (the oracle's bounds are of one mass)")
    if model is None:
        from mami_drake.simulation import Scenario

        model = Scenario(mechanism=settings.mechanism,
                         payload={"nominal_mass": settings.nominal_payload_mass}).models()[0]
    terms = model_terms(model, phi, phidot, np.asarray(log["q"], dtype=float) if "q" in log else None)
    inconsistency, deviations = log_consistency(log, settings, terms)
    # Hold j = [t_j, t_(j+1)], j = 0..n-2, torque of row j; evaluate p at both ends.
    j = np.arange(n - 1)
    start = {k: v[j] for k, v in terms.items()}
    end = {k: v[j + 1] for k, v in terms.items()}
    m_true = float(m_true_at[0]) if oracle else None
    P0 = payload_bounds(start, T_s[j], T_r[j], m_nom, m_hat[j], radius[j], m_true)
    P1 = payload_bounds(end, T_s[j], T_r[j], m_nom, m_hat[j], radius[j], m_true)
    P = np.maximum(P0, P1) * (1.0 + SMOOTH_MARGIN)
    jerk, snap = plan_rates(settings.amplitude, settings.frequency, settings.direction)
    # The rates of e under a held torque (docs/certificate.md §2.2, derived): e^(3) = u^(3)_held -
    # u_d^(3), so |e^(3)| <= the plan's jerk + the model's drift under the held T^s, and likewise
    # one order up.
    drift, drift_rate = held_torque_drift(start, end, T_s[j], m_nom, m_hat[j], h)
    jerk_w, snap_w = jerk + drift, snap + drift_rate
    c_pred = prediction_factor(settings.lambdas_xy, h, settings.compensated)
    R = np.maximum(robust_term_effect(start, T_r[j], m_nom, m_hat[j]),
                   robust_term_effect(end, T_r[j], m_nom, m_hat[j])) * (1.0 + SMOOTH_MARGIN)
    lam = max(settings.lambdas_xy)
    e_n = np.linalg.norm(eps[:, :2], axis=1)
    ed_n = np.linalg.norm(eps_dot[:, :2], axis=1)
    e_max, ed_max = np.maximum(e_n[j], e_n[j + 1]), np.maximum(ed_n[j], ed_n[j + 1])
    # sup |e''| over the run's holds, for the hold-mean's midpoint term (lambda^2 e'' in w''):
    # e'' = w + K x with |w| <= W, and W contains that term, hence the division (exact solve).
    H0 = hold_remainder_bound(lambdas_xy=settings.lambdas_xy, h=h, compensated=settings.compensated,
                              jerk=jerk_w, snap=snap_w)
    accel = float(np.max(P * (1.0 + c_pred) + c_pred * R + H0 + lam**2 * e_max + 2.0 * lam * ed_max)) / \
        (1.0 - lam**2 * h * h / 24.0)
    H = hold_remainder_bound(lambdas_xy=settings.lambdas_xy, h=h, compensated=settings.compensated,
                             jerk=jerk_w, snap=snap_w, accel=accel)
    W = P * (1.0 + c_pred) + c_pred * R + H
    if not settings.compensated:
        W = W + first_order_feedback_term(W, lam, h, e_max, ed_max)
    # Spread: sup |w - wbar| <= h sup |w'|, w' = (the held-torque motion's rate) - K x'.
    edd = W + lam**2 * e_max + 2.0 * lam * ed_max
    D = h * (jerk_w + lam**2 * ed_max + 2.0 * lam * edd)
    inputs = InputBounds(P=P, H=H, W=W, R=R, D=D, jerk_bound=jerk_w, snap_bound=snap_w, prediction_factor=c_pred,
                         accel_bound=accel, drift=drift)
    ch = sampled_channel(settings.lambdas_xy, h, n)
    xi0x = np.array([eps[0, 0], eps_dot[0, 0]])
    xi0y = np.array([eps[0, 1], eps_dot[0, 1]])
    env_l1 = ch.envelope(xi0x, xi0y, W, D, additive=INTEGRATOR_ERROR_BOUND)
    env = env_l1
    env_ell = None
    ell_gain = None
    if ellipsoid:
        ell = _ellipsoid_for(ch)
        ell_gain = ell.gain
        kick_part = ch.envelope(np.zeros(2), np.zeros(2), np.zeros(n - 1), D)
        env_ell = ell.envelope(np.array([eps[0, 0], eps_dot[0, 0], eps[0, 1], eps_dot[0, 1]]), W)
        env_ell = env_ell + kick_part + INTEGRATOR_ERROR_BOUND
        env = np.minimum(env_l1, env_ell)
    env_thm1 = thm1 = thm1_inputs = refused = None
    relay_ok = relay_use = None
    if sampled_theorem1 and law in ("robust_interval", "robust_oracle"):
        thm1, env_thm1, thm1_inputs, refused = _sampled_theorem1_envelope(
            settings, law, h, terms, T_s, T_r, m_nom, m_hat, radius, m_true, eps, eps_dot)
        if env_thm1 is not None:
            env = np.minimum(env, env_thm1)
            # Its hypothesis on this run: y_k^T u1_k <= c*_k at the true mass, every hold.
            c_k = thm1_inputs.get("c_star", np.full(n - 1, thm1.c_star))
            yu = relay_on_log(settings, terms, T_s, T_r, m_nom, float(m_true_at[0]), eps, eps_dot)
            relay_use = float(np.max(yu / c_k))
            relay_ok = bool(np.all(yu <= c_k * (1.0 + RELAY_ROUNDING)))
    measured = np.linalg.norm(eps[:, :2], axis=1)
    after = t >= AFTER - 1e-12
    k_peak = int(np.flatnonzero(after)[np.argmax(env[after])]) if after.any() else int(np.argmax(env))
    candidates = {"L1": env_l1, "ellipsoid": env_ell, "sampled Theorem 1": env_thm1}
    decisive = min((k for k, v in candidates.items() if v is not None), key=lambda k: candidates[k][k_peak])
    pe_after = float(env[after].max()) if after.any() else None
    pm_after = float(measured[after].max()) if after.any() else None
    holds = bool(np.all(measured <= env))
    # The tightest margin after t = 0 (at t = 0 the envelope is the measured error plus the
    # integrator term by construction) and the smallest envelope / measured ratio, with where.
    gap = env[1:] - measured[1:]
    k_m = 1 + int(np.argmin(gap))
    with np.errstate(divide="ignore"):
        ratio = np.where(measured[1:] > 0, env[1:] / np.maximum(measured[1:], 1e-300), np.inf)
    k_r = 1 + int(np.argmin(ratio))
    reason = None
    if not inside:
        reason = "the true payload left the admitted interval"
    elif relay_ok is False:
        reason = f"the relay inequality y^T u1 <= c* fails on the log (largest ratio {relay_use:.4g})"
    # Theorem 1 on e_xy, continuous time (reported beside the sampled certificate, not in the
    # verdict: the hold is outside its proof). The refined constant is the interval law's.
    c_star = interval_robust_constant(settings.relative_mass_uncertainty) if law == "robust_interval" else 0.25
    cont = continuous_envelopes(t, eps, eps_dot, settings.lambdas, settings.q_scale, c_star)
    ce_after = float(cont["theorem1_xy"][after].max()) if after.any() else None
    return CertificateCheck(
        law=law, applicable=True, reason=reason,
        holds=holds, margin=float(np.min(env - measured)),
        peak_envelope=float(env.max()), peak_measured=float(measured.max()), peak_envelope_after=pe_after,
        peak_measured_after=pm_after, ratio_after=_ratio(pe_after, pm_after),
        decisive=decisive, l1_gain=ch.l1, l1_gain_error=ch.l1_error, ellipsoid_gain=ell_gain,
        input_bound_peak=float(W.max()), hold_remainder=float(H), interval_holds=inside, t=t, envelope=env,
        envelope_l1=env_l1, envelope_ellipsoid=env_ell, envelope_sampled_theorem1=env_thm1,
        sampled_theorem1=thm1, sampled_theorem1_inputs=thm1_inputs,
        sampled_theorem1_after=float(env_thm1[after].max()) if env_thm1 is not None and after.any() else None,
        measured=measured, inputs=inputs,
        continuous_envelope_after=ce_after, continuous_ratio_after=_ratio(ce_after, pm_after),
        continuous=cont, consistent=inconsistency is None, inconsistency=inconsistency, deviations=deviations,
        relay_holds=relay_ok, relay_use=relay_use, margin_tight=float(gap[k_m - 1]), margin_t=float(t[k_m]),
        margin_k=k_m, min_ratio=float(ratio[k_r - 1]), min_ratio_t=float(t[k_r]), sampled_theorem1_refused=refused,
    )


THM1_SPREAD_FACTOR = math.sqrt(6.0)
"""||rho_k||_2 over the six components <= sqrt(6) (rho_e^2 + rho_v^2)^(1/2) D_k: each component's
intra-hold remainder is bounded by rho_e, rho_v times its own spread, which D_k bounds."""


def _bucket(x: float) -> float:
    """x rounded to a quarter power of two (the SDP's reference levels: runs share cache entries)."""
    return 2.0 ** (round(4.0 * math.log2(x)) / 4.0) if x > 0 else 0.0


def _sampled_theorem1_envelope(settings, law, h, terms, T_s, T_r, m_nom, m_hat, radius, m_true, eps, eps_dot):
    """Theorem 1 under the hold (:mod:`.sampled_theorem1`) for a logged robust run: the
    certificate and its envelope on ||e_xy|| (docs/certificate.md §9)."""
    from mami_drake.verification.inputs import payload_input
    from mami_drake.verification.sampled_theorem1 import component_groups, sampled_theorem1

    n = eps.shape[0]
    j = np.arange(n - 1)
    start = {k: v[j] for k, v in terms.items()}
    end = {k: v[j + 1] for k, v in terms.items()}
    lams = tuple(float(v) for v in settings.lambdas)
    lam = max(lams)
    every = slice(None)
    # U_k: sup over the admitted masses of ||p(m; t_k)||, all components, at the sample; and per
    # group of components with equal gains (the SDP's mu1 is one per group, §9.5).
    U = payload_bounds(start, T_s[j], T_r[j], m_nom, m_hat[j], radius[j], m_true, rows=every)
    groups = component_groups(lams)
    U_g = np.array([payload_bounds(start, T_s[j], T_r[j], m_nom, m_hat[j], radius[j], m_true, rows=list(g))
                    for g in groups])
    # Delta_k: how far the hold-mean of p moves from its value at the sample: the change over the
    # hold on the masses of the pieces' ends (SUBINTERVALS pieces) (p is smooth in m and t), plus SMOOTH_MARGIN of U for
    # the masses between them and the curvature within the hold.
    masses = [m_true] if m_true is not None else list(np.linspace(m_nom * (1 - settings.relative_mass_uncertainty),
                                                                   m_nom * (1 + settings.relative_mass_uncertainty),
                                                                   SUBINTERVALS + 1))
    delta = np.zeros(n - 1)
    for m in masses:
        d = payload_input(end, T_s[j], T_r[j], m_nom, m_hat[j], float(m)) - \
            payload_input(start, T_s[j], T_r[j], m_nom, m_hat[j], float(m))
        delta = np.maximum(delta, np.linalg.norm(d, axis=1))
    delta = delta + SMOOTH_MARGIN * U
    # The hold remainder on all six components: e and e_bar both track u_d, so the plan's rates
    # are sqrt(2) those of u_d (all of it: (x, y, theta)), plus the model's drift under the held T^s
    # on all six components (docs/certificate.md §2.2).
    jerk, snap = plan_rates(settings.amplitude, settings.frequency, settings.direction)
    dxy = math.hypot(float(settings.direction[0]), float(settings.direction[1]))
    full = float(np.linalg.norm(settings.direction)) / dxy if dxy > 0 else 1.0
    d1, d2 = held_torque_drift(start, end, T_s[j], m_nom, m_hat[j], h, rows=every)
    jerk_w = math.sqrt(2.0) * full * jerk + d1
    snap_w = math.sqrt(2.0) * full * snap + d2
    e_n, ed_n = np.linalg.norm(eps, axis=1), np.linalg.norm(eps_dot, axis=1)
    e_max, ed_max = np.maximum(e_n[j], e_n[j + 1]), np.maximum(ed_n[j], ed_n[j + 1])
    H6_0 = hold_remainder_bound(lambdas_xy=(lam, lam), h=h, compensated=settings.compensated, jerk=jerk_w,
                                snap=snap_w)
    accel6 = float(np.max(U + H6_0 + delta + lam**2 * e_max + 2.0 * lam * ed_max)) / (1.0 - lam**2 * h * h / 24.0)
    H6 = hold_remainder_bound(lambdas_xy=(lam, lam), h=h, compensated=settings.compensated, jerk=jerk_w,
                              snap=snap_w, accel=accel6)
    u2 = H6 + delta
    if not settings.compensated:
        u2 = u2 + first_order_feedback_term(U + u2, lam, h, e_max, ed_max)
    edd = U + u2 + lam**2 * e_max + 2.0 * lam * ed_max
    D = h * (jerk_w + lam**2 * ed_max + 2.0 * lam * edd)
    ch = sampled_channel((lam, min(lams)), h, 1)
    rho = THM1_SPREAD_FACTOR * math.hypot(ch.rho_e, ch.rho_v) * D
    c_star = interval_robust_constant(settings.relative_mass_uncertainty) if law == "robust_interval" else 0.25
    inputs = {"U": U, "u2": u2, "rho": rho, "H": H6}
    inputs["U_groups"] = U_g
    from mami_drake.verification.sdp import CertificateRefused

    try:
        cert = sampled_theorem1(lams, settings.q_scale, h, c_star, [_bucket(float(np.median(u))) for u in U_g],
                                _bucket(float(np.median(u2))))
        check_relay_constant(cert, law, settings.relative_mass_uncertainty)
    except CertificateRefused as exc:
        # No verified point, or one whose c* is not the design's: the run keeps its L1 and
        # ellipsoid envelopes (a refused certificate is never used; docs/certificate.md §9.1).
        return None, None, inputs, str(exc)
    # The relay constant at each sample's state (interval bounds; the oracle keeps 1/4).
    c_k = None
    if law == "robust_interval":
        c_k = interval_robust_constant_at(settings.relative_mass_uncertainty, payload_share(start, m_nom))
        inputs["c_star"] = c_k
    x0 = np.concatenate([eps[0], eps_dot[0]])
    return cert, cert.envelope(x0, U_g, u2, rho, c_k) + INTEGRATOR_ERROR_BOUND, inputs, None


def certificate_record(log: Mapping, scenario, model=None) -> dict:
    """The ``certificate`` entry of a run's metrics.json: :meth:`CertificateCheck.as_dict`, or a
    verdict "not computed (...)" naming a log that lacks what the certificate reads."""
    if not hasattr(scenario.motion, "amplitude"):  # a planned kind (mami_drake.motions)
        return {"applicable": False, "holds": None,
                "verdict": f"not computed (the certificate's plan rates are the paper's motion's; this run's is "
                           f"!{type(scenario.motion).__name__})"}
    try:
        return check_certificate_log(log, settings_from_scenario(scenario), model).as_dict()
    except ValueError as exc:
        return {"applicable": False, "holds": None, "verdict": f"not computed ({exc})"}


def certificate_for_log_file(log: Mapping, metrics: Mapping | None) -> dict | None:
    """The certificate of a log read from disk, its scenario from the metrics.json beside it
    (None when there is none: the certificate needs the run's law, plan and period)."""
    if not metrics or "scenario" not in metrics:
        return None
    try:
        return check_certificate_log(log, settings_from_metrics(metrics["scenario"])).as_dict()
    except (ValueError, KeyError, TypeError) as exc:
        return {"applicable": False, "holds": None, "verdict": f"not computed ({exc})"}


def certificate_lines(d: dict | None) -> list[str]:
    """What ``mami-drake check`` prints of an a-posteriori certificate record."""
    if d is None:
        return ["  certificate (a posteriori): not computed (no metrics.json with the run's scenario beside the log)"]
    if not d.get("applicable"):
        return [f"  certificate (a posteriori): {d['verdict']}"]
    lines = [
        f"  certificate (a posteriori: from this run's logged torques and states; {d['law']}, {d['decisive']}): "
        f"envelope peak {d['peak_envelope']:.4g} m vs measured {d['peak_measured']:.4g} m"
        + (f"; after {AFTER:g} s {d['peak_envelope_after']:.4g} vs {d['peak_measured_after']:.4g} m "
           f"({d['ratio_after']:.3g}x)" if d.get("ratio_after") is not None else ""),
    ]
    if d.get("margin_t") is not None:
        lines.append(f"  certificate: tightest margin {d['margin_tight']:.3g} m at t = {d['margin_t']:.6g} s "
                     f"(sample {d['margin_k']}; at t = 0 it is {INTEGRATOR_ERROR_BOUND:g} m by construction); "
                     f"smallest envelope / measured {d['min_ratio']:.4g} at t = {d['min_ratio_t']:.6g} s")
    if d.get("relay_use") is not None:
        lines.append(f"  certificate: relay inequality y^T u1 <= c* on the log: "
                     f"{'holds' if d['relay_holds'] else 'FAILS'}, largest ratio {d['relay_use']:.4g}")
    if d.get("sampled_theorem1_refused"):
        lines.append(f"  certificate: sampled Theorem 1 refused ({d['sampled_theorem1_refused']})")
    lines.append(f"  certificate: {INTER_SAMPLE_NOTE}")
    status = d.get("status", "holds" if d.get("holds") else "violated")
    verdict = d["verdict"]
    if status != "holds" and verdict.startswith(status):  # the status word shouts, the reason reads
        verdict = status.upper() + verdict[len(status):]
    lines.append(f"  certificate: {verdict}")
    return lines


CHECK_EXIT = {"holds": 0, "not applicable": 0, "violated": 3, "hypothesis failed": 4, "log inconsistent": 4}
"""Exit code of ``mami-drake check`` per certificate status: a failed hypothesis or an inconsistent
log is not a certified run (4), a violated envelope 3."""


def certificate_exit(d: dict | None) -> int:
    """The exit code of a certificate record (:data:`CHECK_EXIT`; 0 for no record)."""
    if d is None:
        return 0
    if "status" not in d:  # a "not computed" record
        return 0 if d.get("holds") is not False else 3
    return CHECK_EXIT[d["status"]]
