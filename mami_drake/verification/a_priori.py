"""The a-priori certificate: a bound on ||e_xy(t_k)|| from the scenario alone, before any run.

The a-posteriori certificate (:mod:`mami_drake.verification.certificate`) bounds a run's error with that run's logged
torques and states. This one needs only what is known before the motion (docs/certificate.md
§10): the plan (Eqs. (117-119)), the declared payload set (or, with oracle bounds, the true payload
the oracle law is given), the law's gains and the hold. It is Theorem 1 under the hold
(:mod:`.sampled_theorem1`, the same verified SDP) with every input bound taken from the plan
instead of the log:

- the model at the plan's states: the inverse kinematics of u_d with the small joints at nominal,
  the rates from u_d_dot, u_d_ddot (:func:`~mami_drake.trajectories.planned_torque`'s construction),
  and the stabilizing acceleration Sigma = the plan's joint acceleration, displaced by the feedback
  G~^-1 K x of the initial offset's free response (exact) and a declared tube beyond it (Eq. (74));
- the robust term by its bound instead of its logged value: ||L~^-1 T^r|| = beta ||sat(z)|| <=
  beta min(1, ||z||), beta at the plan (Eq. (79) / the weighted law's interval beta) and
  ||z|| <= alpha beta ||L~^-1 G~^T|| ||B^T P x||, with ||B^T P x|| <= (s / t) sqrt(2 V_k max_i X_i,vv)
  from the certificate's own V at the sample (B^T X = (t / s) B^T P, docs/certificate.md §9.1):
  the recursion bounds V_k before it uses it, so the argument is an induction over the samples;
- the payload residual over the admitted masses, U_g,k = sup_m ||[G~ I(m)^-1 (T^r - (m - m~) v)]_g||
  <= sup_m ||[G~ I(m)^-1 L~]_g|| ||L~^-1 T^r|| + sup_m |m - m~| ||[G~ I(m)^-1 v]_g||, per group of
  components, on the pieces of the mass interval of :mod:`.inputs`;
- the hold remainder from the plan's rates and the model's drift along the plan
  (:func:`~.inputs.hold_remainder_bound`), the motion of p over a hold from the plan's rate of
  G~ I^-1, and the initial state from the scenario's initial offset (at rest, the small joints
  at nominal: eps(0) = (offset, offset), eps_dot(0) = 0).

Its hypotheses (:class:`APrioriSettings`) are not proven here and are checked on a run instead
(:func:`check_a_priori_on_run`, on every sample): the run's error stays in the tube, its beta
stays inside the a-priori bound, and the model terms at the run's states are within
``model_margin`` of the plan's (the input bounds at the run's own states, which the a-posteriori
certificate computes, never exceed the a-priori ones).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mami_drake.verification.certificate import (
    AFTER,
    INTEGRATOR_ERROR_BOUND,
    THM1_SPREAD_FACTOR,
    _bucket,
    design_relay_constant,
    first_order_feedback_term,
    held_torque_drift,
    interval_robust_constant_at,
    model_terms,
    payload_share,
    settings_from_scenario,
)
from mami_drake.verification.inputs import PIECE_HALF_WIDTH, SUBINTERVALS, hold_remainder_bound, plan_rates

__all__ = ["APriori", "APrioriSettings", "a_priori_certificate", "a_priori_lines", "check_a_priori_on_run",
           "window_ratio"]

LAWS = ("robust_interval", "robust_oracle")


@dataclass(frozen=True)
class APrioriSettings:
    """What the a-priori certificate assumes beyond the scenario (module docstring)."""

    tube_error: float = 0.02
    """E [m]: |eps| (all six components, Euclidean) stays below this on the run; it widens Sigma by
    ||G~^-1|| lambda^2 E. Checked against the a-priori envelope's own bound on ||eps||."""
    tube_rate: float = 0.05
    """E' [m/s]: |eps_dot| stays below this; it widens Sigma by ||G~^-1|| 2 lambda E'. Checked
    likewise."""
    sigma_tube: float = 0.5
    """[rad/s^2] ||Sigma_run - Sigma_plan|| at the samples beyond the initial offset's free response
    (whose share G~^-1 K x_free is computed exactly): the stabilizing acceleration's feedback part
    G~^-1 K x (Eq. (74)), which widens v = I_m Sigma + N_m. A bound through the certificate's own
    ellipsoid is 10^3 x too loose (X is weak along e_bar's rates, and ||G~^-1|| ~ 40 through the
    small joints), so it is a hypothesis, checked on the run through its consequence: the run's
    own input bounds inside the a-priori ones (:func:`check_a_priori_on_run`)."""
    beta_tube_interval: float = 0.5
    """beta_run <= (beta_plan + (gamma / alpha) ||G~^-1 K x_free|| + the rise of beta at the plan
    displaced by the initial offset's free response) (1 + model_margin) + this, interval bounds (beta
    of Eq. (79) / the weighted interval beta grows with ||Sigma||, and the oracle's delta with the
    rates); checked on the run against the logged beta."""
    beta_tube_oracle: float = 2.5
    """The same for oracle bounds (beta grows with ||Sigma|| and, through delta, with the rates)."""
    model_margin: float = 0.05
    """Relative raise of every model-derived bound for the run's states being off the plan's (the
    small joints deflect by up to 4e-3 rad on the paper's runs, the plate by the error). Checked on
    runs by :func:`check_a_priori_on_run`."""


@dataclass(frozen=True)
class APriori:
    """The a-priori certificate of a scenario (module docstring).

    Attributes:
        law: the law certified; t: the sample times [s]; envelope: the bound on ||e_xy(t_k)||;
        eps_bound, eps_dot_bound: the bounds the same V gives on ||eps||, ||eps_dot|| (the tube's
            check); tube_holds: both stay inside the tube at every sample;
        U_groups, u2, c_star: the input bounds per hold (per group of components; the rest; the
            relay constant); peak_after: max of the envelope after AFTER; ultimate: the
            certificate's ultimate bound at its reference levels; tier: "a priori".
    """

    law: str
    t: np.ndarray = field(repr=False)
    envelope: np.ndarray = field(repr=False)
    eps_bound: np.ndarray = field(repr=False)
    eps_dot_bound: np.ndarray = field(repr=False)
    U_groups: np.ndarray = field(repr=False)
    u2: np.ndarray = field(repr=False)
    beta_bound: np.ndarray = field(repr=False)
    c_star: np.ndarray = field(repr=False)
    tube_holds: bool
    peak_after: float
    ultimate: float
    settings: APrioriSettings
    certificate: object = field(default=None, repr=False)
    """The verified :class:`~.sampled_theorem1.SampledTheorem1` the envelope uses."""
    tier: str = "a priori"

    def as_dict(self) -> dict:
        return {"tier": self.tier, "law": self.law, "peak_after": self.peak_after, "peak": float(self.envelope.max()),
                "tube_holds": self.tube_holds, "ultimate": self.ultimate,
                "tube_error": self.settings.tube_error, "tube_rate": self.settings.tube_rate,
                "model_margin": self.settings.model_margin}


def plan_states(model, settings, n: int, h: float, times=None):
    """(t, phi, phidot, phiddot, u_d, u_d_dot, u_d_ddot) at the n control samples t_k = k h of the
    plan (or at ``times``, increasing), the small joints at nominal (the inverse kinematics of u_d;
    u_dot = G_l phidot_l, u_ddot = G_l phiddot_l + Gdot phidot, Eqs. (2-3))."""
    t = np.arange(n) * h if times is None else np.asarray(times, dtype=float)
    n = t.size
    w = 2.0 * math.pi * settings.frequency
    d = np.asarray(settings.direction, dtype=float)
    A = settings.amplitude
    u0 = np.asarray(model.home_pose, dtype=float)
    ud = u0 + A * d * (1.0 - np.cos(w * t))[:, None]
    ud1 = A * w * d * np.sin(w * t)[:, None]
    ud2 = A * w * w * d * np.cos(w * t)[:, None]
    nm, nphi = model.n_macro, model.n_phi
    phi, phid, phidd = (np.zeros((n, nphi)) for _ in range(3))
    hint = None
    zero = np.zeros(nphi)
    for k in range(n):
        hint = model.inverse(ud[k], hint=hint)
        G_l = model.step(hint.phi, zero, hint).actual.G_l
        phi[k] = hint.phi
        phid[k, :nm] = np.linalg.solve(G_l, ud1[k])
        st = model.step(hint.phi, phid[k], hint)
        phidd[k, :nm] = np.linalg.solve(G_l, ud2[k] - st.actual.Gdot_phidot)
    return t, phi, phid, phidd, ud, ud1, ud2


def _pieces(m_lo: float, m_hi: float) -> list[tuple[float, float]]:
    """The mass interval's pieces, each of relative half-width <= PIECE_HALF_WIDTH (at most
    SUBINTERVALS of them, as :func:`~.inputs.payload_bounds`); one point for an oracle mass."""
    if m_hi <= m_lo:
        return [(m_lo, m_lo)]
    mid = 0.5 * (m_lo + m_hi)
    count = int(np.clip(math.ceil((m_hi - m_lo) / 2.0 / (mid * PIECE_HALF_WIDTH)), 1, SUBINTERVALS))
    edges = np.linspace(m_lo, m_hi, count + 1)
    return list(zip(edges[:-1], edges[1:], strict=True))


def _residual_bounds(terms, v, m_nom, m_lo, m_hi, rows):
    """(B_k, A_k) with sup over m in [m_lo, m_hi] of ||[G~ I(m)^-1 L~ y]_rows|| <= B_k ||y|| and of
    ||[G~ I(m)^-1 (m - m~) v_k]_rows|| <= A_k: on each piece about m_c, I(m)^-1 = L_c^-T S L_c^-1 with
    ||S|| <= 1 / (1 - rel) (docs/theorem1.md §6.1 step 4), so ||[G~ I(m)^-1 x]_rows|| <=
    ||[G~ L_c^-T]_rows|| ||L_c^-1 x|| / (1 - rel)."""
    G, I0, I_m = terms["G_tilde"], terms["inertia"], terms["I_m"]
    Lt = np.linalg.cholesky(I0)
    B = np.zeros(G.shape[0])
    A = np.zeros(G.shape[0])
    for a_c, b_c in _pieces(m_lo, m_hi):
        m_c = 0.5 * (a_c + b_c)
        rel = 0.5 * (b_c - a_c) / m_c
        L = np.linalg.cholesky(I0 + (m_c - m_nom) * I_m)
        GL = np.swapaxes(np.linalg.solve(L, np.swapaxes(G[:, rows, :], -1, -2)), -1, -2)  # [G~ L_c^-T]_rows
        g = np.linalg.norm(GL, ord=2, axis=(1, 2))
        LL = np.linalg.norm(np.linalg.solve(L, Lt), ord=2, axis=(1, 2))  # ||L_c^-1 L~||
        Lv = np.linalg.norm(np.linalg.solve(L, v[..., None])[..., 0], axis=1)
        dm = max(abs(a_c - m_nom), abs(b_c - m_nom))
        B = np.maximum(B, g * LL / (1.0 - rel))
        A = np.maximum(A, g * dm * Lv / (1.0 - rel))
    return B, A


def _recursion(cert, terms, scenario, n, h, lam, mu, dS_k, beta_bound, alpha_k, P, Ag, Bg, Cg, A6, B6, C6,
               H6, move, c_k, rho, settings):
    """The a-priori V recursion of :func:`a_priori_certificate` for one verified certificate:
    (v, U_groups, u2, max (X^-1)_00, max (X^-1)_11)."""
    X = cert.blocks()
    m = len(X)
    lam_max = max(float(np.linalg.eigvalsh(Xi)[-1]) for Xi in X)
    inv00 = max(float(np.linalg.inv(Xi)[0, 0]) for Xi in X)
    inv11 = max(float(np.linalg.inv(Xi)[1, 1]) for Xi in X)
    # On the ellipsoid {x^T X x <= 2 V}: ||M x|| <= sqrt(lambda_max(M X^-1 M^T)) sqrt(2 V), for
    # M = L~^-1 G~^T B^T P (the robust term's argument z / (alpha beta)), at each plan state.
    Xinv = np.zeros((2 * m, 2 * m))
    for i in range(m):
        idx = [i, m + i]
        Xinv[np.ix_(idx, idx)] = np.linalg.inv(X[i])
    z_gain = np.zeros(n)
    for k in range(n):
        L = np.linalg.cholesky(terms["inertia"][k])
        M2 = np.linalg.solve(L, terms["G_tilde"][k].T @ P[m:, :])
        z_gain[k] = math.sqrt(float(np.linalg.eigvalsh(M2 @ Xinv @ M2.T)[-1]) * 2.0)
    off = np.asarray(scenario.motion.initial_offset, dtype=float)
    x_init = np.concatenate([off, off, np.zeros(2 * len(off))])
    v = np.empty(n)  # V_k's bound (the recursion of sampled_theorem1.SampledTheorem1.envelope)
    v[0] = sum(float(np.array([x_init[i], x_init[m + i]]) @ X[i] @ np.array([x_init[i], x_init[m + i]]))
               for i in range(m)) / 2.0
    kick = np.full(n - 1, math.sqrt(lam_max / 2.0) * rho)
    Ug = np.zeros((Ag.shape[0], n - 1))
    u2 = np.zeros(n - 1)
    shrink = 1.0 - 2.0 * lam * h - lam**2 * h * h
    for k in range(n - 1):
        eb = min(settings.tube_error, math.sqrt(2.0 * v[k] * inv00))
        edb = min(settings.tube_rate, math.sqrt(2.0 * v[k] * inv11))
        dS = dS_k[k]
        b_k = beta_bound[k]
        tr_k = b_k * min(1.0, alpha_k[k] * b_k * z_gain[k] * (1.0 + mu) * math.sqrt(v[k]))
        Ug[:, k] = Ag[:, k] + Cg[:, k] * dS + Bg[:, k] * tr_k
        U6 = A6[k] + C6[k] * dS + B6[k] * tr_k
        base = H6 + move[k] * U6
        # The uncompensated hold's feedback term (certificate.first_order_feedback_term) with the
        # error's sup over the hold from V_k: sup|e'| <= (|e'_k| + h (W + lambda^2 |e_k|)) / shrink,
        # sup|e| <= |e_k| + h sup|e'| (e'' <= W + lambda^2 |e| + 2 lambda |e'| within the hold).
        a_sup = (edb + h * (U6 + base + lam**2 * eb)) / shrink
        u2[k] = base + first_order_feedback_term(U6 + base, lam, h, eb + h * a_sup, a_sup)
        c = float(cert.constant(Ug[:, k:k + 1], np.array([u2[k]]), np.array([c_k[k]]))[0])
        v[k + 1] = (math.sqrt((1.0 - cert.a) * v[k] + c) + kick[k]) ** 2
    return v, Ug, u2, inv00, inv11


def a_priori_certificate(scenario, settings: APrioriSettings = APrioriSettings()) -> APriori:
    """The a-priori certificate of ``scenario`` (module docstring); no simulation.

    Raises:
        ValueError: a law, plant or loop this certificate does not cover (one line).
        CertificateRefused: no verified sampled Theorem 1 point for the reference levels.
    """
    from mami_drake.analysis import lyapunov_P
    from mami_drake.control.gains import FeedbackGains
    from mami_drake.control.laws.robust import robust_term
    from mami_drake.verification.channel import sampled_channel
    from mami_drake.verification.sampled_theorem1 import component_groups, sampled_theorem1

    cs = settings_from_scenario(scenario)
    if cs.law not in LAWS:
        raise ValueError(f"no a-priori certificate of this construction for the {cs.law} law (the robust weighted "
                         "law, oracle or interval bounds; the adaptive law's is adaptive_a_priori)")
    if cs.plant != "exact" or not cs.sampled:
        raise ValueError(f"the a-priori certificate is of the exact plant under a sampled controller, not "
                         f"{cs.plant} / {'sampled' if cs.sampled else 'continuous'}")
    if cs.compensated:
        raise ValueError("the a-priori certificate bounds the robust term at the sample's state: hold "
                         "compensation (which evaluates it at a predicted state) is not covered")
    if scenario.payload.step_time is not None or getattr(scenario.sensors, "active", False):
        raise ValueError("the a-priori certificate covers one payload mass and the state known to the controller")
    nominal, true_model = scenario.models()
    m_nom, m_true = float(nominal.payload_mass), float(true_model.payload_mass)
    r = cs.relative_mass_uncertainty
    oracle = cs.law == "robust_oracle"
    if not oracle and abs(m_true - m_nom) > r * m_nom * (1.0 + 1e-12):
        raise ValueError(f"the true payload {m_true:g} kg is outside the declared set {m_nom:g} kg +- {r:.0%}: "
                         "the certificate's hypothesis fails before the run")
    h = cs.period
    n = int(round(scenario.duration / h)) + 1
    t, phi, phid, phidd, *_ = plan_states(nominal, cs, n, h)
    terms = model_terms(nominal, phi, phid)
    lams = tuple(float(v) for v in cs.lambdas)
    lam = max(lams)
    mu = settings.model_margin
    gains = FeedbackGains(lams, cs.q_scale)
    P = np.asarray(lyapunov_P(gains), dtype=float)
    # Sigma: the plan's joint acceleration; its feedback part G~^-1 K x is within sigma_tube
    # (APrioriSettings), beta within beta_tube of the plan's.
    # beta at the plan (the law's own function, Eq. (79) / the weighted interval beta) and its slope
    # gamma / alpha in ||Sigma||; the robust term's direction factors at the plan.
    beta, slope, alpha_k = np.zeros(n), np.zeros(n), np.zeros(n)
    x0 = np.zeros(2 * len(lams))
    for k in range(n):
        I0, N0 = terms["inertia"][k], terms["bias"][k]
        I_t = I0 + (m_true - m_nom) * terms["I_m"][k]
        N_t = N0 + (m_true - m_nom) * terms["N_m"][k]
        out = robust_term(I0, N0, terms["G_tilde"][k], P, x0, phidd[k], 0, 0 if oracle else 1, float(r), m_nom,
                          I_t, N_t, terms["I_m"][k], terms["N_m"][k])
        if int(out[0]) != 0:
            raise ValueError(f"the robust term's bounds fail on the plan at t = {t[k]:.4g} s (status {int(out[0])})")
        alpha, b, gam = float(out[2]), float(out[3]), float(out[4])
        beta[k], slope[k], alpha_k[k] = b, gam / alpha, alpha
    # The payload residual's factors per group, on the admitted masses (oracle: the true one):
    # U_g <= (A_g + C_g dSigma) + B_g ||L~^-1 T^r||, with C_g = B_g dm_max ||L~^-1 I_m|| (v = I_m Sigma + N_m).
    m_lo, m_hi = (m_true, m_true) if oracle else (m_nom * (1.0 - r), m_nom * (1.0 + r))
    v = np.einsum("kij,kj->ki", terms["I_m"], phidd) + terms["N_m"]
    Lt = np.linalg.cholesky(terms["inertia"])
    LIm = np.linalg.norm(np.linalg.solve(Lt, terms["I_m"]), ord=2, axis=(1, 2))
    groups = component_groups(lams)
    dm_max = max(abs(m_lo - m_nom), abs(m_hi - m_nom))
    BA = [_residual_bounds(terms, v, m_nom, m_lo, m_hi, list(g)) for g in groups]
    B_all, A_all = _residual_bounds(terms, v, m_nom, m_lo, m_hi, slice(None))
    Bg = np.array([b for b, _ in BA]) * (1.0 + mu)
    Ag = np.array([a for _, a in BA]) * (1.0 + mu)
    Cg = Bg * dm_max * LIm
    B6, A6, C6 = B_all * (1.0 + mu), A_all * (1.0 + mu), B_all * (1.0 + mu) * dm_max * LIm
    beta_tube = settings.beta_tube_oracle if oracle else settings.beta_tube_interval
    # The initial offset's free response (exact in the linear channel, Phi^k xi_0 per component)
    # through the feedback: its part of Sigma's deviation, G~^-1 K x_free, is known a priori; the
    # rest is the declared sigma_tube.
    from mami_drake.verification.channel import expm_channel

    off = np.asarray(scenario.motion.initial_offset, dtype=float)
    e0 = np.concatenate([off, off])
    xf = np.array([[expm_channel(float(li), float(tk)) @ np.array([e0[i], 0.0]) for i, li in enumerate(lams)]
                   for tk in t])  # (n, components, 2)
    Kx = -(np.asarray(lams) ** 2) * xf[:, :, 0] - 2.0 * np.asarray(lams) * xf[:, :, 1]
    dS_free = np.linalg.norm(np.linalg.solve(terms["G_tilde"], Kx[..., None])[..., 0], axis=1)
    dS_k = settings.sigma_tube + dS_free * (1.0 + mu)
    # beta at the plan displaced by the free response: phidot + G~^-1 eps_dot_free (U_dot = G~ phidot)
    # and Sigma + G~^-1 K x_free (the oracle's delta grows with the rates through N_m); the larger of
    # it and the plan's, with the slope gamma / alpha for the rest of Sigma's deviation.
    dphid = np.linalg.solve(terms["G_tilde"], xf[:, :, 1][..., None])[..., 0]
    dsig = np.linalg.solve(terms["G_tilde"], Kx[..., None])[..., 0]
    moved = np.any(np.abs(dphid) > 0)
    beta_free = beta.copy()
    if moved:
        terms_f = model_terms(nominal, phi, phid + dphid)
        for k in range(n):
            I0, N0 = terms_f["inertia"][k], terms_f["bias"][k]
            out = robust_term(I0, N0, terms_f["G_tilde"][k], P, x0, phidd[k] + dsig[k], 0, 0 if oracle else 1,
                              float(r), m_nom, I0 + (m_true - m_nom) * terms_f["I_m"][k],
                              N0 + (m_true - m_nom) * terms_f["N_m"][k], terms_f["I_m"][k], terms_f["N_m"][k])
            if int(out[0]) == 0:
                beta_free[k] = float(out[3])
    beta_bound = (beta + slope * dS_free + np.maximum(beta_free - beta, 0.0)) * (1.0 + mu) + beta_tube
    # The relay constant: the state's payload share along the plan, raised by the margin.
    if oracle:
        c_k = np.full(n - 1, design_relay_constant(cs.law, None))
        c_design = c_k[0]
    else:
        c_design = design_relay_constant(cs.law, r)
        c_k = np.minimum(interval_robust_constant_at(r, payload_share(terms, m_nom)[:-1] * (1.0 + mu)), c_design)
    # The hold remainder (uncompensated: first order) from the plan's rates and the model's drift
    # under the held plan torque; p's motion over a hold from the plan's rate of G~ I^-1.
    jerk, snap = plan_rates(cs.amplitude, cs.frequency, cs.direction)
    dxy = math.hypot(cs.direction[0], cs.direction[1])
    full = float(np.linalg.norm(cs.direction)) / dxy if dxy > 0 else 1.0
    j = np.arange(n - 1)
    start = {k: vv[j] for k, vv in terms.items()}
    end = {k: vv[j + 1] for k, vv in terms.items()}
    T_plan = np.einsum("kij,kj->ki", terms["inertia"], phidd) + terms["bias"]
    d1, d2 = held_torque_drift(start, end, T_plan[j], m_nom, np.full(n - 1, m_nom), h, rows=slice(None))
    jerk6 = math.sqrt(2.0) * full * jerk + d1 * (1.0 + mu)
    snap6 = math.sqrt(2.0) * full * snap + d2 * (1.0 + mu)
    GI = np.einsum("kij,kjl->kil", terms["G_tilde"], np.linalg.inv(terms["inertia"]))
    GIn = np.linalg.norm(GI, ord=2, axis=(1, 2))
    move = np.linalg.norm(GI[1:] - GI[:-1], ord=2, axis=(1, 2)) / GIn[:-1]  # relative change per hold
    move = np.maximum(move, np.concatenate([move[1:], move[-1:]])) * (1.0 + mu) + 1e-3  # + SMOOTH_MARGIN
    accel6 = float(np.max((A6 + C6 * dS_k + B6 * beta_bound)[:-1])) + \
        lam**2 * settings.tube_error + 2.0 * lam * settings.tube_rate
    H6 = hold_remainder_bound(lambdas_xy=(lam, lam), h=h, compensated=False, jerk=jerk6, snap=snap6, accel=accel6)
    D = h * (jerk6 + lam**2 * settings.tube_rate + 2.0 * lam * accel6)
    ch = sampled_channel((lam, min(lams)), h, 1)
    rho = THM1_SPREAD_FACTOR * math.hypot(ch.rho_e, ch.rho_v) * D
    # The certificate (the same verified SDP as a posteriori), at reference levels of the
    # saturated bound's median (the state-dependent bound below is lower).
    Ug_sat = Ag + Bg * beta * (1.0 + mu)
    U6_sat = A6 + B6 * beta * (1.0 + mu)
    u2_sat = H6 + move * U6_sat[:-1]
    levels = ([_bucket(float(np.median(u))) for u in Ug_sat], _bucket(float(np.median(u2_sat))))
    best = None
    for _ in range(2):  # the SDP at reference levels, then again at the recursion's own medians
        cert = sampled_theorem1(lams, cs.q_scale, h, c_design, *levels)
        res = _recursion(cert, terms, scenario, n, h, lam, mu, dS_k, beta_bound, alpha_k, P, Ag, Bg, Cg,
                         A6, B6, C6, H6, move, c_k, rho, settings)
        if best is None or res[0][-1] < best[0][-1] or np.max(res[0]) < np.max(best[0]):
            best = (*res, cert)
        levels = ([_bucket(float(np.median(u))) for u in res[1]], _bucket(float(np.median(res[2]))))
    v, Ug, u2, inv00, inv11, cert = best
    env = np.sqrt(2.0 * v) * (1.0 + 1e-12) + INTEGRATOR_ERROR_BOUND
    eps_b = np.sqrt(2.0 * v * inv00)
    epsd_b = np.sqrt(2.0 * v * inv11)
    tube = bool(np.all(eps_b <= settings.tube_error) and np.all(epsd_b <= settings.tube_rate))
    after = t >= AFTER - 1e-12
    return APriori(law=cs.law, t=t, envelope=env, eps_bound=eps_b, eps_dot_bound=epsd_b, U_groups=Ug, u2=u2,
                   beta_bound=beta_bound,
                   c_star=c_k, tube_holds=tube, peak_after=float(env[after].max()), ultimate=cert.ultimate,
                   settings=settings, certificate=cert)


def window_ratio(t, bound, measured, t0s=None, t_end: float = 2.0) -> tuple[float, float]:
    """(largest ratio, its t0) of max bound / max measured over the windows [t0, t_end], t0 from 0.2 s
    to 1.5 s in 0.1 s steps (so that no single instant carries the figure)."""
    t = np.asarray(t)
    t0s = np.round(np.arange(0.2, 1.5 + 1e-9, 0.1), 10) if t0s is None else t0s
    best = (0.0, float("nan"))
    for t0 in t0s:
        sel = (t >= t0 - 1e-12) & (t <= t_end + 1e-12)
        ratio = float(np.max(bound[sel]) / np.max(measured[sel]))
        if ratio > best[0]:
            best = (ratio, float(t0))
    return best


def check_a_priori_on_run(ap: APriori, log, post=None) -> dict:
    """The a-priori certificate against a run: whether ||e_xy(t_k)|| <= the a-priori envelope at
    every sample, whether the run stayed in the tube, whether the run's own input bounds (the
    a-posteriori certificate's, ``post``: a :class:`~.certificate.CertificateCheck` with its
    sampled Theorem 1 inputs) stayed inside the a-priori ones (the model-margin hypothesis), and
    the window ratios (:func:`window_ratio`) of both tiers."""
    eps, eps_dot = np.asarray(log["eps"]), np.asarray(log["eps_dot"])
    measured = np.linalg.norm(eps[:, :2], axis=1)
    n = min(measured.size, ap.envelope.size)
    out = {"holds": bool(np.all(measured[:n] <= ap.envelope[:n])),
           "margin": float(np.min(ap.envelope[:n] - measured[:n])),
           "in_tube": bool(np.all(np.linalg.norm(eps, axis=1) <= ap.settings.tube_error)
                           and np.all(np.linalg.norm(eps_dot, axis=1) <= ap.settings.tube_rate))}
    out["ratio"], out["ratio_t0"] = window_ratio(ap.t[:n], ap.envelope[:n], measured[:n])
    beta = np.asarray(log["beta"], dtype=float)[:n] if "beta" in log else None
    out["beta_inside"] = bool(beta is None or np.all(beta <= ap.beta_bound[: beta.size]))
    hyp = out["in_tube"] and out["beta_inside"]
    if post is not None and post.sampled_theorem1_inputs is not None:
        U_post = post.sampled_theorem1_inputs["U_groups"]
        u2_post = post.sampled_theorem1_inputs["u2"]
        out["inputs_inside"] = bool(np.all(U_post[:, : n - 1] <= ap.U_groups[:, : n - 1])
                                    and np.all(u2_post[: n - 1] <= ap.u2[: n - 1]))
        out["inputs_use"] = float(max(np.max(U_post[:, : n - 1] / ap.U_groups[:, : n - 1]),
                                      np.max(u2_post[: n - 1] / ap.u2[: n - 1])))
        out["post_ratio"], out["post_ratio_t0"] = window_ratio(post.t[:n], post.envelope[:n], measured[:n])
        hyp = hyp and out["inputs_inside"]
    out["hypotheses_hold"] = hyp
    return out


def scenario_of_record(d) -> object:
    """The :class:`~mami_drake.scenario.Scenario` of a metrics.json ``scenario`` record
    (``Scenario.to_dict``): its groups on the defaults, the law from its name and settings."""
    import dataclasses

    from mami_drake.scenario import Scenario, law_settings_class

    base = Scenario()
    law = dict(d.get("control", {}).get("law", {}))
    name = law.pop("law", None)
    groups = {}
    for f in dataclasses.fields(base):
        if f.name in d and f.name not in ("control", "simulator"):
            groups[f.name] = d[f.name]
    control = {k: v for k, v in d.get("control", {}).items() if k != "law"}
    s = base.replace(**groups, control=control)
    if name is not None:
        cls = law_settings_class(name)
        default = cls()
        for f in dataclasses.fields(cls):  # a nested settings group (the estimator's) from its record
            sub = getattr(default, f.name)
            if isinstance(law.get(f.name), dict) and dataclasses.is_dataclass(sub):
                law[f.name] = type(sub)(**law[f.name])
        s = s.with_law(cls(**law))
    return s


def a_priori_for_log_file(log, metrics) -> list[str]:
    """``mami-drake check``'s a-priori lines for a log read from disk, its scenario from the
    metrics.json beside it: the a-priori envelope against the run's error at every sample, the
    a-priori hypotheses on the run, and the window ratios of both tiers."""
    from mami_drake.verification.certificate import check_certificate_log, settings_from_metrics
    from mami_drake.verification.sdp import CertificateRefused

    if not metrics or "scenario" not in metrics:
        return ["  certificate (a priori): not computed (no metrics.json with the run's scenario beside the log)"]
    try:
        law = settings_from_metrics(metrics["scenario"]).law
        if law not in LAWS:
            raise ValueError(f"no a-priori certificate of this construction for the {law} law (the robust weighted "
                             "law, oracle or interval bounds; the adaptive law's is adaptive_a_priori)")
        scenario = scenario_of_record(metrics["scenario"])
        ap = a_priori_certificate(scenario)
        post = check_certificate_log(log, settings_from_metrics(metrics["scenario"]))
    except (ValueError, KeyError, TypeError, CertificateRefused) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return [f"  certificate (a priori): not computed ({msg})"]
    r = check_a_priori_on_run(ap, log, post)
    hyp = r["hypotheses_hold"]
    word = ("holds" if r["holds"] else "VIOLATED") if hyp else "HYPOTHESIS FAILED"
    out = [f"  certificate (a priori: from the scenario alone; {ap.law}): envelope after {AFTER:g} s "
           f"{ap.peak_after:.4g} m; largest window ratio {r['ratio']:.3g}x (t0 = {r['ratio_t0']:g} s)"
           + (f", a posteriori {r['post_ratio']:.3g}x" if "post_ratio" in r else ""),
           f"  certificate (a priori): hypotheses on this run: tube {'held' if r['in_tube'] else 'LEFT'}, "
           f"beta {'inside' if r['beta_inside'] else 'OUTSIDE'}, input bounds "
           f"{'inside' if r.get('inputs_inside', True) else 'OUTSIDE'} "
           f"(largest use {r.get('inputs_use', float('nan')):.3g})",
           f"  certificate (a priori): {word}"
           + ("" if hyp else " (the a-priori envelope does not apply to this run)")]
    return out


def a_priori_lines(ap: APriori) -> list[str]:
    """What ``mami-drake certify`` prints."""
    s = ap.settings
    return [
        f"certificate (a priori: from the scenario alone, before any run; {ap.law}, sampled Theorem 1): "
        f"envelope peak {ap.envelope.max():.4g} m, after {AFTER:g} s {ap.peak_after:.4g} m",
        f"  hypotheses: the error stays in the tube |eps| <= {s.tube_error:g} m, |eps_dot| <= {s.tube_rate:g} m/s "
        f"({'confirmed by the envelope itself' if ap.tube_holds else 'NOT confirmed by the envelope'}); the model "
        f"at the run's states within {s.model_margin:.0%} of the plan's (checked on the run by `mami-drake check`)",
        "  certified at the samples t_k = k h only; the motion between samples is not bounded",
    ]
