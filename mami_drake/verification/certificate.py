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
    PLAN_RATE_FACTOR,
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
    """The nominal model's G~, I*, N, I_m, N_m at each logged (phi, phidot), batched (N, ...).

    Uses the compiled model step where the mechanism has one (the compiled step is checked
    against the mechanism's own at build), else the mechanism's :meth:`step`.
    """
    n = phi.shape[0]
    names = ("G_tilde", "inertia", "bias", "I_m", "N_m")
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
            for name, val in zip(names, (st.G_tilde, st.inertia, st.bias, I_m, N_m), strict=True):
                out[name].append(np.asarray(val, dtype=float))
    return {k: np.array(v) for k, v in out.items()}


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

    @property
    def verdict(self) -> str:
        if not self.applicable:
            return f"not applicable ({self.reason})"
        word = "holds" if self.holds else "violated"
        return word if self.interval_holds else f"{word} ({self.reason})"

    def as_dict(self) -> dict:
        out = {}
        for k in ("law", "applicable", "reason", "holds", "margin", "peak_envelope", "peak_measured",
                  "peak_envelope_after", "peak_measured_after", "ratio_after", "decisive", "l1_gain",
                  "l1_gain_error", "ellipsoid_gain", "input_bound_peak", "hold_remainder", "interval_holds",
                  "continuous_envelope_after", "continuous_ratio_after", "sampled_theorem1_after"):
            v = getattr(self, k)
            out[k] = float(v) if isinstance(v, float | np.floating) else v
        out["verdict"] = self.verdict
        return out


def _ratio(num: float | None, den: float | None) -> float | None:
    """num / den, None when either is missing (a run shorter than AFTER) or den is 0."""
    return None if num is None or den is None or not den > 0 else num / den


def _not_applicable(law: str, reason: str) -> CertificateCheck:
    return CertificateCheck(law=law, applicable=False, reason=reason, holds=None)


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
    for name in ("t", "eps", "eps_dot", "phi", "phidot", "torque", "torque_robust"):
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
    # Hold j = [t_j, t_(j+1)], j = 0..n-2, torque of row j; evaluate p at both ends.
    j = np.arange(n - 1)
    start = {k: v[j] for k, v in terms.items()}
    end = {k: v[j + 1] for k, v in terms.items()}
    m_true = float(m_true_at[0]) if oracle else None
    P0 = payload_bounds(start, T_s[j], T_r[j], m_nom, m_hat[j], radius[j], m_true)
    P1 = payload_bounds(end, T_s[j], T_r[j], m_nom, m_hat[j], radius[j], m_true)
    P = np.maximum(P0, P1) * (1.0 + SMOOTH_MARGIN)
    jerk, snap = plan_rates(settings.amplitude, settings.frequency, settings.direction)
    jerk_w, snap_w = PLAN_RATE_FACTOR * jerk, PLAN_RATE_FACTOR * snap
    H = hold_remainder_bound(lambdas_xy=settings.lambdas_xy, h=h, compensated=settings.compensated,
                             jerk=jerk_w, snap=snap_w)
    c_pred = prediction_factor(settings.lambdas_xy, h, settings.compensated)
    R = np.maximum(robust_term_effect(start, T_r[j], m_nom, m_hat[j]),
                   robust_term_effect(end, T_r[j], m_nom, m_hat[j])) * (1.0 + SMOOTH_MARGIN)
    W = P * (1.0 + c_pred) + c_pred * R + H
    # Spread: sup |w - wbar| <= h sup |w'|, w' = (the held-torque motion's rate) - K x'.
    lam = max(settings.lambdas_xy)
    e_n = np.linalg.norm(eps[:, :2], axis=1)
    ed_n = np.linalg.norm(eps_dot[:, :2], axis=1)
    e_max, ed_max = np.maximum(e_n[j], e_n[j + 1]), np.maximum(ed_n[j], ed_n[j + 1])
    edd = W + lam**2 * e_max + 2.0 * lam * ed_max
    D = h * (jerk_w + lam**2 * ed_max + 2.0 * lam * edd)
    inputs = InputBounds(P=P, H=H, W=W, R=R, D=D, jerk_bound=jerk_w, snap_bound=snap_w, prediction_factor=c_pred)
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
    env_thm1 = thm1 = thm1_inputs = None
    if sampled_theorem1 and law in ("robust_interval", "robust_oracle"):
        thm1, env_thm1, thm1_inputs = _sampled_theorem1_envelope(
            settings, law, h, terms, T_s, T_r, m_nom, m_hat, radius, m_true, eps, eps_dot, jerk_w, snap_w)
        if env_thm1 is not None:
            env = np.minimum(env, env_thm1)
    measured = np.linalg.norm(eps[:, :2], axis=1)
    after = t >= AFTER - 1e-12
    k_peak = int(np.flatnonzero(after)[np.argmax(env[after])]) if after.any() else int(np.argmax(env))
    candidates = {"L1": env_l1, "ellipsoid": env_ell, "sampled Theorem 1": env_thm1}
    decisive = min((k for k, v in candidates.items() if v is not None), key=lambda k: candidates[k][k_peak])
    pe_after = float(env[after].max()) if after.any() else None
    pm_after = float(measured[after].max()) if after.any() else None
    holds = bool(np.all(measured <= env))
    # Theorem 1 on e_xy, continuous time (reported beside the sampled certificate, not in the
    # verdict: the hold is outside its proof). The refined constant is the interval law's.
    c_star = interval_robust_constant(settings.relative_mass_uncertainty) if law == "robust_interval" else 0.25
    cont = continuous_envelopes(t, eps, eps_dot, settings.lambdas, settings.q_scale, c_star)
    ce_after = float(cont["theorem1_xy"][after].max()) if after.any() else None
    return CertificateCheck(
        law=law, applicable=True, reason=None if inside else "the true payload left the admitted interval",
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
        continuous=cont,
    )


THM1_SPREAD_FACTOR = math.sqrt(6.0)
"""||rho_k||_2 over the six components <= sqrt(6) (rho_e^2 + rho_v^2)^(1/2) D_k: each component's
intra-hold remainder is bounded by rho_e, rho_v times its own spread, which D_k bounds."""


def _bucket(x: float) -> float:
    """x rounded to a quarter power of two (the SDP's reference levels: runs share cache entries)."""
    return 2.0 ** (round(4.0 * math.log2(x)) / 4.0) if x > 0 else 0.0


def _sampled_theorem1_envelope(settings, law, h, terms, T_s, T_r, m_nom, m_hat, radius, m_true, eps, eps_dot,
                               jerk_w, snap_w):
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
    # The hold remainder on all six components: e and e_bar both track u_d, whose heading is
    # constant on the paper's path, so the plan's rates are sqrt(2) those of the plate's xy.
    H6 = hold_remainder_bound(lambdas_xy=(lam, lam), h=h, compensated=settings.compensated,
                              jerk=math.sqrt(2.0) * jerk_w, snap=math.sqrt(2.0) * snap_w)
    u2 = H6 + delta
    e_n, ed_n = np.linalg.norm(eps, axis=1), np.linalg.norm(eps_dot, axis=1)
    e_max, ed_max = np.maximum(e_n[j], e_n[j + 1]), np.maximum(ed_n[j], ed_n[j + 1])
    edd = U + u2 + lam**2 * e_max + 2.0 * lam * ed_max
    D = h * (math.sqrt(2.0) * jerk_w + lam**2 * ed_max + 2.0 * lam * edd)
    ch = sampled_channel((lam, min(lams)), h, 1)
    rho = THM1_SPREAD_FACTOR * math.hypot(ch.rho_e, ch.rho_v) * D
    c_star = interval_robust_constant(settings.relative_mass_uncertainty) if law == "robust_interval" else 0.25
    inputs = {"U": U, "u2": u2, "rho": rho, "H": H6}
    inputs["U_groups"] = U_g
    from mami_drake.verification.sdp import CertificateRefused

    try:
        cert = sampled_theorem1(lams, settings.q_scale, h, c_star, [_bucket(float(np.median(u))) for u in U_g],
                                _bucket(float(np.median(u2))))
    except CertificateRefused:
        # No verified point: the run keeps its L1 and ellipsoid envelopes (a refused SDP is
        # never used; docs/certificate.md §9.1).
        return None, None, inputs
    # The relay constant at each sample's state (interval bounds; the oracle keeps 1/4).
    c_k = None
    if law == "robust_interval":
        c_k = interval_robust_constant_at(settings.relative_mass_uncertainty, payload_share(start, m_nom))
        inputs["c_star"] = c_k
    x0 = np.concatenate([eps[0], eps_dot[0]])
    return cert, cert.envelope(x0, U_g, u2, rho, c_k) + INTEGRATOR_ERROR_BOUND, inputs


def certificate_record(log: Mapping, scenario, model=None) -> dict:
    """The ``certificate`` entry of a run's metrics.json: :meth:`CertificateCheck.as_dict`, or a
    verdict "not computed (...)" naming a log that lacks what the certificate reads."""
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
    """What ``mami-drake check`` prints of a certificate record."""
    if d is None:
        return ["  certificate:           not computed (no metrics.json with the run's scenario beside the log)"]
    if not d.get("applicable"):
        return [f"  certificate:           {d['verdict']}"]
    return [
        f"  certificate ({d['law']}, {d['decisive']}): envelope peak {d['peak_envelope']:.4g} m vs measured "
        f"{d['peak_measured']:.4g} m"
        + (f"; after {AFTER:g} s {d['peak_envelope_after']:.4g} vs {d['peak_measured_after']:.4g} m "
           f"({d['ratio_after']:.3g}x)" if d.get("ratio_after") is not None else "")
        + f"; margin {d['margin']:.3g} m",
        f"  certificate: {d['verdict'].upper() if not d['holds'] else d['verdict']}",
    ]
