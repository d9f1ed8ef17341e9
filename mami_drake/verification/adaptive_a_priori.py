"""The adaptive law's a-priori certificate: a bound on ||e_xy(t_k)|| from the scenario alone.

The a-posteriori certificate of an adaptive run (:mod:`mami_drake.verification.certificate`)
admits the masses within the radius the estimator claims (a 3-sigma statement, floored at 0.1 %
of m~), and reads the robust term the law applied from the log. This one needs neither (docs/certificate.md §12). It
bounds the estimator's error from the plan's excitation and the estimator's own gains:

- **the regression's residual.** Over a period [t_(k-1), t_k] with the torque T held, the
  estimator (:mod:`mami_drake.control.estimation`) forms, at the period's midpoint state,
  y_w - dm phi_w = L~^-1 (T - I(m) a - N(m)) =: eta_k, a = (phidot_k - phidot_(k-1)) / h: the
  midpoint rule's error, O(h^2). It is computed on the plan (:func:`regression_residual_on_plan`):
  one hold of the true model (at both ends of the declared set) from the plan's state under the
  torque that gives the plan's acceleration at the hold's middle, integrated by RK4, then the
  estimator's own formula;
- **the excitation.** phi_w,k = L~^-1 (I_m a + N_m) at the plan's midpoints, within a band of
  relative half-width ``regressor_margin`` on the run;
- **the error.** With forgetting lam = exp(-h / T_f), dm_hat_k - dm = sum_i lam^(k-i) phi_w,i .
  eta_i / S_k (recursive least squares on a scalar, exactly), so

      |m_hat_k - m| <= rho_k = sum_i lam^(k-i) |phi_w,i|_hi |eta_i|_hi / sum_i lam^(k-i) |phi_w,i|_lo^2

  once S_lo,k >= ``min_excitation`` (before, m_hat = m~ and |m_hat - m| <= r m~); the projection
  onto the declared set only moves m_hat closer to m. This is the derived rate: it falls as the
  plan's excitation accumulates, and floors at the midpoint rule's error over the excitation;
- **the radius the estimator claims** (which sizes the robust term): confidence x the standard
  error sqrt(E_k / (S_k n_eff n)) + the floor, with E_k <= sum_i lam^(k-i) (|eta_i|_hi + rho_i
  |phi_w,i|_hi)^2; and the robust term's beta, radius ||L_hat^-1 (I_m Sigma + N_m)|| (1 + r') / (1 - r')
  (the weighted interval bounds about m_hat, docs/theorem1.md §6.1);
- **the robust term.** ||L~^-1 T^r|| <= sqrt(1 + r) beta min(1, ||z||), ||z|| <= alpha beta
  ||L_hat^-1 G~^T B^T P x||, with ||x|| bounded at each sample by the certificate's own
  component envelopes (an induction over the samples: x_k is bounded from the inputs of holds
  before k, which bound T^r at k).

Each of the six components of eps obeys eps_i'' + 2 lambda_i eps_i' + lambda_i^2 eps_i = w_i
(§1), so each has the exact sampled channel of §1 and an L1 envelope on eps_i and eps_i'. The
inputs are §2's: the payload residual G~ I(m)^-1 (T^r - (m - m_hat) v) over the masses with
|m - m_hat| <= rho_k in the declared set, the prediction factor, the hold remainder (from the
plan's rates and the model's drift under the held plan torque, §2.2), the spread within a hold.
The plate's envelope is the L1 envelope of e_xy with the xy input bound.

Its hypotheses (:class:`AdaptiveAPrioriSettings`) are checked on a run
(:func:`check_adaptive_a_priori_on_run`): the regressor inside its band and the residual
inside its bound, the estimate and the claimed radius inside theirs (the consequences), the
law's beta inside its bound, and the run's own payload input at the true mass inside the a-priori
one (the model at the run's states within ``model_margin`` of the plan's).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from mami_drake.verification.certificate import (
    AFTER,
    INTEGRATOR_ERROR_BOUND,
    STATE_TOLERANCE,
    held_torque_drift,
    model_terms,
    settings_from_scenario,
)
from mami_drake.verification.inputs import SMOOTH_MARGIN, hold_remainder_bound, plan_rates, prediction_factor

__all__ = ["AdaptiveAPriori", "AdaptiveAPrioriSettings", "adaptive_a_priori_certificate",
           "adaptive_a_priori_lines", "check_adaptive_a_priori_on_run", "regression_residual_on_plan",
           "run_regression", "adaptive_a_priori_for_log"]


@dataclass(frozen=True)
class AdaptiveAPrioriSettings:
    """What the adaptive a-priori certificate assumes beyond the scenario (module docstring);
    each is checked on a run by :func:`check_adaptive_a_priori_on_run`."""

    model_margin: float = 0.05
    """Relative raise of every model-derived bound for the run's states being off the plan's
    (the error is micrometres; the small joints deflect by up to 4e-4 rad on the paper's runs)."""
    regressor_margin: float = 0.05
    """The run's weighted regressor |phi_w,k| stays within (1 +- this) x the plan's."""
    residual_margin: float = 1.0
    """The run's regression residual |eta_k| at the true mass stays within (1 + this) x the
    largest of the plan's one-hold residuals over the neighbouring ``residual_every`` holds."""
    residual_every: int = 10
    """The one-hold residual is integrated on every this-many-th hold of the plan (and taken as the
    largest of the two neighbouring points in between: it moves at the plan's rates, a grid, not a
    proof between its points; the run's residual is checked at every hold)."""
    residual_floor: float = 1e-9
    """[rad/s^2] Added to the residual's bound: the regression's floating-point floor (the
    torque minus I a, ~1e-13 relative of 100 N m through L~^-1)."""
    sigma_tube: float = 0.5
    """[rad/s^2] ||Sigma_run - Sigma_plan|| beyond the initial offset's free response (the
    stabilizing acceleration's feedback part G~^-1 K x, Eq. (74)); checked through the law's
    logged beta, which grows with ||Sigma||."""
    accel_guess: float = 1.0
    """[m/s^2] The first guess of sup |e''| for the hold remainder's midpoint term; the bound is
    recomputed with the induction's own value until it covers it."""


@dataclass(frozen=True)
class AdaptiveAPriori:
    """The adaptive law's a-priori certificate of a scenario (module docstring).

    Attributes:
        t: the law's sample times [s]; envelope: the bound on ||e_xy(t_k)||; x_bound: (12, n)
            bounds on |eps_i|, |eps_dot_i|; estimate_bound: rho_k >= |m_hat_k - m| [kg];
            radius_bound: the claimed radius's bound [kg]; beta_bound, z_bound: the robust
            term's; W: (n - 1,) the xy input bound per hold; P_xy: its payload part;
            H: the hold remainder (xy); phi_lo, phi_hi, eta_hi: the regressor's band and the
            residual's bound per period (index k: the period ending at t_k); peak_after: max of
            the envelope after AFTER; tier: "a priori".
    """

    t: np.ndarray = field(repr=False)
    envelope: np.ndarray = field(repr=False)
    x_bound: np.ndarray = field(repr=False)
    estimate_bound: np.ndarray = field(repr=False)
    radius_bound: np.ndarray = field(repr=False)
    beta_bound: np.ndarray = field(repr=False)
    z_bound: np.ndarray = field(repr=False)
    W: np.ndarray = field(repr=False)
    P_xy: np.ndarray = field(repr=False)
    H: float
    phi_lo: np.ndarray = field(repr=False)
    phi_hi: np.ndarray = field(repr=False)
    eta_hi: np.ndarray = field(repr=False)
    peak_after: float
    m_nominal: float
    settings: AdaptiveAPrioriSettings
    law: str = "adaptive"
    tier: str = "a priori"

    def as_dict(self) -> dict:
        after = self.t >= AFTER - 1e-12
        return {"tier": self.tier, "law": self.law, "peak": float(self.envelope.max()), "peak_after": self.peak_after,
                "estimate_bound_after": float(self.estimate_bound[after].max()),
                "radius_bound_after": float(self.radius_bound[after].max()), "hold_remainder": self.H}


def _stepper(model):
    """model_step(phi, phidot) -> (inertia, bias, I_m, N_m) at one state, the closure warm-started
    from the previous call (the compiled kernel; the mechanism's step where it has none)."""
    try:
        kernel = model.compiled_kernel()
    except Exception:  # noqa: BLE001 - no kernel for this mechanism: the reference step
        kernel = None
    state = {"y": kernel.home_hint() if kernel is not None else None}

    def at(phi, phidot):
        if kernel is not None:
            r = kernel.step(phi, phidot, state["y"])
            if int(r["status"]) == 0:
                state["y"] = r["y"]
                return r["inertia"], r["bias"], r["I_m"], r["N_m"]
        st = model.step(phi, phidot)
        I_m, N_m = model.payload_sensitivity(st)
        return st.inertia, st.bias, I_m, N_m

    return at


def run_regression(model, phi, phidot, torque, m: float, h: float):
    """(|phi_w,k|, |eta_k|), k = 1..n-1: the estimator's weighted regressor and its residual at
    the mass m (module docstring) for the periods ending at the samples of a motion (phi, phidot
    at the samples, torque[k - 1] held over period k), the model at each period's midpoint (the
    average of its two samples, as :func:`~mami_drake.control.estimation.estimator_midpoint`)."""
    phi, phidot, torque = (np.asarray(v, dtype=float) for v in (phi, phidot, torque))
    n = phi.shape[0]
    terms = model_terms(model, 0.5 * (phi[1:] + phi[:-1]), 0.5 * (phidot[1:] + phidot[:-1]))
    dm = m - float(model.payload_mass)
    a = (phidot[1:] - phidot[:-1]) / h
    L = np.linalg.cholesky(terms["inertia"])
    reg = np.einsum("kij,kj->ki", terms["I_m"], a) + terms["N_m"]
    res = torque[: n - 1] - np.einsum("kij,kj->ki", terms["inertia"] + dm * terms["I_m"], a) - \
        (terms["bias"] + dm * terms["N_m"])
    phi_w = np.linalg.solve(L, reg[..., None])[..., 0]
    eta = np.linalg.solve(L, res[..., None])[..., 0]
    return np.linalg.norm(phi_w, axis=1), np.linalg.norm(eta, axis=1)


RK_SUBSTEPS = 4
"""RK4 steps per hold for the one-hold residual: the motion under a held torque is smooth on
the plan's time scale (0.5 Hz), and RK4's error at h / 4 is ~(h / 4)^5 |phi^(5)| (1e-20 rad),
against the residual's h^2 |phi^(4)| / 24 (~1e-9 rad/s^2)."""


def regression_residual_on_plan(model, phi, phid, mid_phi, mid_phid, mid_phidd, h: float, masses,
                                every: int) -> np.ndarray:
    """|eta| of the estimator's regression over the holds k = 0, every, 2 every, .. of the plan
    (module docstring; ``mid_*``: the plan at those holds' middles): for each true mass in
    ``masses``, one hold of that model from the plan's state at t_k under the torque that gives
    the plan's acceleration at the hold's middle (I(m) phiddot_mid + N(m) at the plan's middle
    state: what the compensated law holds), integrated by RK4 (:data:`RK_SUBSTEPS`), then the
    estimator's own formula. The largest over the masses; (count,) at the holds taken."""
    at = _stepper(model)
    m_nom = float(model.payload_mass)
    ks = np.arange(0, phi.shape[0] - 1, every)
    if mid_phi.shape[0] != ks.size:
        raise ValueError(f"the middle states must be those of the {ks.size} holds taken, got {mid_phi.shape[0]}")
    out = np.zeros(ks.size)
    dt = h / RK_SUBSTEPS
    for i, k in enumerate(ks):
        for m in masses:
            dm = m - m_nom
            I0, N0, I_m, N_m = at(mid_phi[i], mid_phid[i])
            T = (I0 + dm * I_m) @ mid_phidd[i] + N0 + dm * N_m

            def f(q, v, T=T, dm=dm):
                I1, N1, Im1, Nm1 = at(q, v)
                return v, np.linalg.solve(I1 + dm * Im1, T - N1 - dm * Nm1)

            q, v = phi[k].copy(), phid[k].copy()
            for _ in range(RK_SUBSTEPS):
                k1 = f(q, v)
                k2 = f(q + 0.5 * dt * k1[0], v + 0.5 * dt * k1[1])
                k3 = f(q + 0.5 * dt * k2[0], v + 0.5 * dt * k2[1])
                k4 = f(q + dt * k3[0], v + dt * k3[1])
                q = q + dt / 6.0 * (k1[0] + 2.0 * k2[0] + 2.0 * k3[0] + k4[0])
                v = v + dt / 6.0 * (k1[1] + 2.0 * k2[1] + 2.0 * k3[1] + k4[1])
            _, eta = run_regression(model, np.stack([phi[k], q]), np.stack([phid[k], v]), T[None, :], m, h)
            out[i] = max(out[i], float(eta[0]))
    return out


def _component_channel(lam: float, h: float, n: int) -> dict:
    """The exact sampled channel of one component (docs/certificate.md §1), its responses for
    n holds: the position and rate rows' response to a unit hold-mean input (g_e, g_v, absolute:
    the rate's changes sign) and to unit kicks of the state's position and rate (for the
    intra-hold remainder rho_k), and rho_e, rho_v."""
    from mami_drake.verification.channel import _phi_gamma, expm_channel, sampled_channel

    phi, gamma = _phi_gamma(lam, h)
    ch = sampled_channel((lam, lam), h, 1)
    out = {k: np.empty(n) for k in ("g_e", "g_v", "ke_e", "kv_e", "ke_v", "kv_v")}
    xi, pe, pv = gamma.copy(), np.array([1.0, 0.0]), np.array([0.0, 1.0])
    for i in range(n):
        out["g_e"][i], out["g_v"][i] = abs(xi[0]), abs(xi[1])
        out["ke_e"][i], out["ke_v"][i] = abs(pe[0]), abs(pe[1])
        out["kv_e"][i], out["kv_v"][i] = abs(pv[0]), abs(pv[1])
        xi, pe, pv = phi @ xi, phi @ pe, phi @ pv
    # The intra-hold remainder rho_k = int_0^h K(s) (w(s) - wbar) ds, K(s) = (e^(A (h - s)) -
    # e^(A h/2)) b, with w's Taylor expansion about the hold's middle: w(s) - wbar = w'_m (s - h/2)
    # + rho2(s) - mean(rho2), |rho2(s)| <= sup|w''| (s - h/2)^2 / 2, |mean(rho2)| <= sup|w''| h^2 / 24.
    # So |rho_k| <= |m1| sup|w'| + c2 sup|w''| per row, m1 = int K(s) (s - h/2) ds and
    # c2 = int |K(s)| ((s - h/2)^2 / 2 + h^2 / 24) ds: the linear part exactly, where
    # sup|w - wbar| <= h sup|w'| charged int |K| h (3x more at lambda h = 0.01). K changes sign
    # at s = h/2 only; each half is integrated by Gauss-Legendre (smooth there).
    nodes, weights = np.polynomial.legendre.leggauss(64)
    mid = expm_channel(lam, h / 2.0)[:, 1]
    m1 = np.zeros(2)
    c2 = np.zeros(2)
    for a0, b0 in ((0.0, h / 2.0), (h / 2.0, h)):
        ss = a0 + 0.5 * (b0 - a0) * (nodes + 1.0)
        K = np.array([expm_channel(lam, h - si)[:, 1] - mid for si in ss])  # (nodes, 2)
        wq = 0.5 * (b0 - a0) * weights
        m1 += wq @ (K * (ss - h / 2.0)[:, None])
        c2 += wq @ (np.abs(K) * ((ss - h / 2.0) ** 2 / 2.0 + h * h / 24.0)[:, None])
    out.update(phi=phi, rho_e=ch.rho_e, rho_v=ch.rho_v, m1=np.abs(m1) * (1.0 + 1e-12), c2=c2 * (1.0 + 1e-12))
    return out


def _rows_gain(terms, m_nom, m_lo, m_hi, rows) -> np.ndarray:
    """sup over m in [m_lo, m_hi] of ||[G~ I(m)^-1 L~]_rows|| at each state, on the pieces of
    :func:`~.a_priori._pieces` (||S|| <= 1 / (1 - rel) about each piece's centre)."""
    from mami_drake.verification.a_priori import _pieces

    G, I0, I_m = terms["G_tilde"], terms["inertia"], terms["I_m"]
    Lt = np.linalg.cholesky(I0)
    B = np.zeros(G.shape[0])
    for a_c, b_c in _pieces(m_lo, m_hi):
        m_c = 0.5 * (a_c + b_c)
        rel = 0.5 * (b_c - a_c) / m_c
        L = np.linalg.cholesky(I0 + (m_c - m_nom) * I_m)
        GL = np.swapaxes(np.linalg.solve(L, np.swapaxes(G[:, rows, :], -1, -2)), -1, -2)
        g = np.linalg.norm(GL, ord=2, axis=(1, 2))
        LL = np.linalg.norm(np.linalg.solve(L, Lt), ord=2, axis=(1, 2))
        B = np.maximum(B, g * LL / (1.0 - rel))
    return B


def _ends(v: np.ndarray) -> np.ndarray:
    """max(v_k, v_(k+1)) for the holds k = 0..n-2 (a bound at both ends of each hold)."""
    return np.maximum(v[..., :-1], v[..., 1:])


def adaptive_a_priori_certificate(scenario, settings: AdaptiveAPrioriSettings = AdaptiveAPrioriSettings()
                                  ) -> AdaptiveAPriori:
    """The adaptive law's a-priori certificate of ``scenario`` (module docstring); no simulation.

    Raises:
        ValueError: a law, plant, estimator or loop this certificate does not cover (one line), or
            the true payload outside the declared set.
    """
    from mami_drake.analysis import lyapunov_P
    from mami_drake.control.gains import FeedbackGains
    from mami_drake.verification.a_priori import plan_states
    from mami_drake.verification.channel import expm_channel, sampled_channel

    cs = settings_from_scenario(scenario)
    if cs.law != "adaptive":
        raise ValueError(f"this a-priori certificate is the adaptive law's, not the {cs.law} law's")
    if cs.plant != "exact" or not cs.sampled:
        raise ValueError(f"the a-priori certificate is of the exact plant under a sampled controller, not "
                         f"{cs.plant} / {'sampled' if cs.sampled else 'continuous'}")
    if scenario.plant.actuation not in (None, "ideal") or scenario.endpoint.sensor.enabled:
        raise ValueError("the adaptive law's a-priori certificate is of the rigid exact plant (Eq. (1)) with the "
                         "state known: no actuation file, no end-point stage (the pair's is docs/certificate.md §11)")
    if scenario.payload.step_time is not None or getattr(scenario.sensors, "active", False):
        raise ValueError("the a-priori certificate covers one payload mass and the state known to the controller")
    law = scenario.control.law
    est = law.estimator
    if est.regression == "endpoint":
        raise ValueError("the adaptive law's a-priori certificate bounds the encoders' regression, not the "
                         "end-point one")
    nominal, true_model = scenario.models()
    m_nom, m_true = float(nominal.payload_mass), float(true_model.payload_mass)
    r = float(cs.relative_mass_uncertainty)
    if abs(m_true - m_nom) > r * m_nom * (1.0 + 1e-12):
        raise ValueError(f"the true payload {m_true:g} kg is outside the declared set {m_nom:g} kg +- {r:.0%}: "
                         "the certificate's hypothesis fails before the run")
    s = settings
    mu = s.model_margin
    h = cs.period
    n = int(round(scenario.duration / h)) + 1
    # The plan at the samples and at the middles of the holds whose residual is integrated.
    every = max(1, int(s.residual_every))
    ks = np.arange(0, n - 1, every)
    t_all = np.concatenate([np.arange(n) * h, ks * h + h / 2.0])
    order = np.argsort(t_all, kind="stable")
    t2, phi2, phid2, phidd2, *_ = plan_states(nominal, cs, t_all.size, h, times=t_all[order])
    back = np.empty_like(order)
    back[order] = np.arange(order.size)
    t2, phi2, phid2, phidd2 = t2[back], phi2[back], phid2[back], phidd2[back]  # samples, then middles
    t, phi, phid, phidd = t2[:n], phi2[:n], phid2[:n], phidd2[:n]
    terms = model_terms(nominal, phi, phid)
    m_lo, m_hi = m_nom * (1.0 - r), m_nom * (1.0 + r)
    declared = r * m_nom

    # The excitation and the residual (periods k = 1..n-1, index k - 1), on the plan displaced by
    # the initial offset's free response (exact in each component's channel): the joints move by
    # G~^-1 eps_free, their rates by G~^-1 eps_free' and their accelerations by G~^-1 K x_free
    # (U_dot = G~ phidot; first order in the offset, millimetres against the plan's 0.15 m).
    lams_all = np.asarray(cs.lambdas, dtype=float)
    off = np.asarray(scenario.motion.initial_offset, dtype=float)
    e0 = np.concatenate([off, off])
    G2 = model_terms(nominal, phi2, phid2)["G_tilde"] if np.any(off != 0) else None
    if G2 is not None:
        xf2 = np.array([[expm_channel(float(li), float(tk)) @ np.array([e0[i], 0.0])
                         for i, li in enumerate(lams_all)] for tk in t2])
        Kx2 = -(lams_all**2) * xf2[:, :, 0] - 2.0 * lams_all * xf2[:, :, 1]
        phi_d = phi2 + np.linalg.solve(G2, xf2[:, :, 0][..., None])[..., 0]
        phid_d = phid2 + np.linalg.solve(G2, xf2[:, :, 1][..., None])[..., 0]
        phidd_d = phidd2 + np.linalg.solve(G2, Kx2[..., None])[..., 0]
    else:
        phi_d, phid_d, phidd_d = phi2, phid2, phidd2
    phi_plan, _ = run_regression(nominal, phi_d[:n], phid_d[:n], np.zeros((n, phi.shape[1])), m_nom, h)
    # The first period's torque is computed on m~ (nothing is known yet): its acceleration, and
    # with it the regressor, is off the plan's by up to |m - m~| ||I(m)^-1 I_m|| <= r / (1 - r)
    # relative (kappa <= 1, docs/theorem1.md §6.1); later periods' by the error's feedback only.
    # Beyond the free response the accelerations stay within sigma_tube of the plan's (the
    # hypothesis the law's beta checks), which moves phi_w by ||L~^-1 I_m|| sigma_tube at most.
    margin = np.full(n - 1, s.regressor_margin)
    margin[0] += r / (1.0 - r)
    L_s = np.linalg.cholesky(terms["inertia"])
    tube = _ends(np.linalg.norm(np.linalg.solve(L_s, terms["I_m"]), ord=2, axis=(1, 2))) * s.sigma_tube * (1.0 + mu)
    phi_lo = np.maximum((1.0 - margin) * phi_plan - tube, 0.0)
    phi_hi = (1.0 + margin) * phi_plan + tube
    eta_grid = regression_residual_on_plan(nominal, phi_d[:n], phid_d[:n], phi_d[n:], phid_d[n:],
                                           phidd_d[n:], h, (m_lo, m_nom, m_hi), every)
    idx = np.arange(n - 1) // every
    eta_hi = np.maximum(eta_grid[np.minimum(idx, eta_grid.size - 1)], eta_grid[np.minimum(idx + 1, eta_grid.size - 1)])
    eta_hi = eta_hi * (1.0 + s.residual_margin) + s.residual_floor

    # The estimator's error and its claimed radius (module docstring).
    lam = math.exp(-h / est.forgetting_time)
    n_phi = nominal.n_phi
    rho = np.empty(n)
    radius = np.empty(n)
    rho[0], radius[0] = declared, declared
    S = num = E = n_eff = 0.0
    for k in range(1, n):
        i = k - 1
        S = lam * S + phi_lo[i] ** 2
        num = lam * num + phi_hi[i] * eta_hi[i]
        n_eff = lam * n_eff + 1.0
        bound = min(num / S, 2.0 * declared) if S > 0 else 2.0 * declared
        excited = S >= est.min_excitation
        rho[k] = bound if excited else max(declared, bound)
        E = lam * E + (eta_hi[i] + rho[k] * phi_hi[i]) ** 2
        if excited:
            radius[k] = min(declared, est.confidence * math.sqrt(E / (S * max(n_eff, 1.0) * n_phi))
                            + est.radius_floor * m_nom)
        else:
            radius[k] = declared
    rho = rho * (1.0 + 1e-9)  # the recursion's rounding (sums of 2000 positive terms)

    # The input's factors at the plan's samples.
    lams = lams_all
    m = lams.size
    xf = np.array([[expm_channel(float(li), float(tk)) @ np.array([e0[i], 0.0]) for i, li in enumerate(lams)]
                   for tk in t])
    Kx = -(lams**2) * xf[:, :, 0] - 2.0 * lams * xf[:, :, 1]
    dS = s.sigma_tube + np.linalg.norm(np.linalg.solve(terms["G_tilde"], Kx[..., None])[..., 0], axis=1) * (1.0 + mu)
    Lt = np.linalg.cholesky(terms["inertia"])
    v_plan = np.einsum("kij,kj->ki", terms["I_m"], phidd) + terms["N_m"]
    Lv = np.linalg.norm(np.linalg.solve(Lt, v_plan[..., None])[..., 0], axis=1) * (1.0 + mu) + \
        np.linalg.norm(np.linalg.solve(Lt, terms["I_m"]), ord=2, axis=(1, 2)) * dS
    rows_sets = [[0, 1]] + [[c] for c in range(m)]
    B = np.array([_rows_gain(terms, m_nom, m_lo, m_hi, rows) for rows in rows_sets]) * (1.0 + mu)
    B_h = _ends(B) * (1.0 + SMOOTH_MARGIN)
    Lv_h = _ends(Lv) * (1.0 + SMOOTH_MARGIN)
    P_law = np.asarray(lyapunov_P(FeedbackGains(tuple(lams), cs.q_scale)), dtype=float)
    Mt = np.linalg.solve(Lt, np.einsum("kji,jl->kil", terms["G_tilde"], P_law[m:, :]))  # L~^-1 G~^T B^T P
    col = _ends(np.linalg.norm(Mt, axis=1).T).T * (1.0 + mu) / math.sqrt(1.0 - r)  # (n-1, 2m)
    # The claimed radius's beta at each hold (the larger radius of its two ends: the law reads the
    # estimate at the hold's start; the radius is the one of the sample).
    rad_h = radius[:-1]
    rel = np.minimum(rad_h / (m_nom * (1.0 - r)), 1.0 - 1e-9)
    beta = rad_h * Lv_h / math.sqrt(1.0 - r) * (1.0 + rel) / (1.0 - rel)
    rho_h = rho[:-1]
    # The hold remainder per row set: the plan's rates on the rows plus the model's drift under
    # the held plan torque at the set's masses.
    jerk_p, snap_p = plan_rates(cs.amplitude, cs.frequency, cs.direction)
    d = np.asarray(cs.direction, dtype=float)
    w = 2.0 * math.pi * cs.frequency
    j = np.arange(n - 1)
    start = {k: vv[j] for k, vv in terms.items()}
    end = {k: vv[j + 1] for k, vv in terms.items()}
    jerks, snaps = [], []
    for rows in rows_sets:
        if rows == [0, 1]:
            jp, sp = jerk_p, snap_p
        else:
            dc = abs(float(d[rows[0] % (m // 2)]))
            jp, sp = cs.amplitude * w**3 * dc, cs.amplitude * w**4 * dc
        d1 = d2 = 0.0
        for mass in (m_lo, m_nom, m_hi):
            dm = mass - m_nom
            T_plan = np.einsum("kij,kj->ki", terms["inertia"] + dm * terms["I_m"], phidd) + terms["bias"] + \
                dm * terms["N_m"]
            a1, a2 = held_torque_drift(start, end, T_plan[j], m_nom, np.full(n - 1, mass), h, rows=rows)
            d1, d2 = max(d1, a1), max(d2, a2)
        jerks.append(jp + d1 * (1.0 + mu))
        snaps.append(sp + d2 * (1.0 + mu))
    c_pred = prediction_factor((float(lams[0]), float(lams[1])), h, cs.compensated)
    comps = [_component_channel(float(li), h, n) for li in lams]
    ch_xy = sampled_channel((float(lams[0]), float(lams[1])), h, n)
    accel = np.full(len(rows_sets), s.accel_guess)
    for _ in range(4):
        res = _induction(n, h, lams, comps, B_h, beta, col, rho_h, Lv_h, r, c_pred, cs.compensated, jerks, snaps,
                         accel, e0)
        if np.all(res["accel"] <= accel):
            break
        accel = np.maximum(accel, res["accel"] * 1.05)
    else:
        raise ValueError("the adaptive a-priori certificate's bound on |e''| did not close (the induction diverges)")
    # The xy channel's intra-hold term is rho_e D, rho_v D: the spread that gives the tighter kicks.
    W = res["W"][0]
    D = np.maximum(res["KE"][0] / ch_xy.rho_e, res["KV"][0] / ch_xy.rho_v)
    # The initial state's tolerance on both axes, position and rate: |c Phi^k e_1| <= 1 and
    # |c Phi^k e_2| <= 1 / (lambda e) < 1, so at most 2 sqrt(2) STATE_TOLERANCE.
    env = ch_xy.envelope(np.array([e0[0], 0.0]), np.array([e0[1], 0.0]), W, D,
                         additive=INTEGRATOR_ERROR_BOUND + 2.0 * math.sqrt(2.0) * STATE_TOLERANCE)
    env = np.minimum(env, np.hypot(res["X"][0], res["X"][1]) + INTEGRATOR_ERROR_BOUND)
    after = t >= AFTER - 1e-12
    return AdaptiveAPriori(t=t, envelope=env, x_bound=np.vstack([res["X"], res["Xd"]]), estimate_bound=rho,
                           radius_bound=radius, beta_bound=beta, z_bound=res["z"], W=W, P_xy=res["P"][0],
                           H=float(res["H"][0]), phi_lo=phi_lo, phi_hi=phi_hi, eta_hi=eta_hi,
                           peak_after=float(env[after].max()), m_nominal=m_nom, settings=s)


def _induction(n, h, lams, comps, B_h, beta, col, rho_h, Lv_h, r, c_pred, compensated, jerks, snaps, accel, e0):
    """The samples in order: the component bounds X_k (|eps_i|), Xd_k (|eps_i'|) from the
    inputs of the holds before k, then the robust term's bound at k from them, then hold k's
    inputs W and spreads D per row set (xy, then each component)."""
    from mami_drake.verification.certificate import first_order_feedback_term

    m = lams.size
    nr = B_h.shape[0]
    lam_r = np.array([max(lams[0], lams[1])] + list(lams))
    H = np.array([hold_remainder_bound(lambdas_xy=(lam_r[q], lam_r[q]), h=h, compensated=compensated,
                                       jerk=jerks[q], snap=snaps[q], accel=float(accel[q])) for q in range(nr)])
    shrink = 1.0 - 2.0 * lam_r * h - lam_r**2 * h * h
    W = np.zeros((nr, n - 1))
    D = np.zeros((nr, n - 1))
    KE = np.zeros((nr, n - 1))  # the intra-hold remainder's bound, position and rate rows
    KV = np.zeros((nr, n - 1))
    P = np.zeros((nr, n - 1))
    X = np.zeros((m, n))
    Xd = np.zeros((m, n))
    z = np.zeros(n - 1)
    acc_used = np.zeros(nr)
    # The initial state: the offset, at rest, to the closure's tolerance (the logged eps(0) is the
    # model's pose minus the plan, ~1e-16 m on the paper's runs; STATE_TOLERANCE is 1e-9).
    xi = [np.array([e0[c], 0.0]) for c in range(m)]
    x_tol = STATE_TOLERANCE
    fp = 4.0 * n * np.finfo(float).eps
    for k in range(n):
        for c in range(m):
            ch = comps[c]
            if k > 0:
                gw = W[1 + c, :k][::-1]
                ge, gv = KE[1 + c, :k][::-1], KV[1 + c, :k][::-1]
                pos = ch["g_e"][:k] @ gw + ch["ke_e"][:k] @ ge + ch["kv_e"][:k] @ gv
                vel = ch["g_v"][:k] @ gw + ch["ke_v"][:k] @ ge + ch["kv_v"][:k] @ gv
            else:
                pos = vel = 0.0
            X[c, k] = (abs(xi[c][0]) + pos + x_tol * ch["ke_e"][k] + x_tol * ch["kv_e"][k]) * (1.0 + fp)
            Xd[c, k] = (abs(xi[c][1]) + vel + x_tol * ch["ke_v"][k] + x_tol * ch["kv_v"][k]) * (1.0 + fp)
            xi[c] = ch["phi"] @ xi[c]
        if k == n - 1:
            break
        xs = np.concatenate([X[:, k], Xd[:, k]])
        z[k] = beta[k] * float(col[k] @ xs)
        TR = math.sqrt(1.0 + r) * beta[k] * min(1.0, z[k])
        for q in range(nr):
            lq = lam_r[q]
            if q == 0:
                eb, edb = math.hypot(X[0, k], X[1, k]), math.hypot(Xd[0, k], Xd[1, k])
            else:
                eb, edb = X[q - 1, k], Xd[q - 1, k]
            P[q, k] = B_h[q, k] * (TR + rho_h[k] * Lv_h[k])
            R = B_h[q, k] * TR
            w0 = P[q, k] * (1.0 + c_pred) + c_pred * R + H[q]
            ed_sup = (edb + h * (w0 + lq**2 * eb)) / shrink[q]
            e_sup = eb + h * ed_sup
            if not compensated:
                w0 = w0 + first_order_feedback_term(w0, lq, h, e_sup, ed_sup)
                ed_sup = (edb + h * (w0 + lq**2 * eb)) / shrink[q]
                e_sup = eb + h * ed_sup
            W[q, k] = w0
            edd = w0 + lq**2 * e_sup + 2.0 * lq * ed_sup
            acc_used[q] = max(acc_used[q], edd)
            w1 = jerks[q] + lq**2 * ed_sup + 2.0 * lq * edd  # sup |w'| over the hold
            w2 = snaps[q] + 2.0 * lq * jerks[q] + lq**2 * edd  # sup |w''|: e^(4) + 2 lambda e^(3) + lambda^2 e''
            D[q, k] = h * w1
            ch = comps[0] if q == 0 else comps[q - 1]
            KE[q, k] = ch["m1"][0] * w1 + ch["c2"][0] * w2
            KV[q, k] = ch["m1"][1] * w1 + ch["c2"][1] * w2
    return {"W": W, "D": D, "KE": KE, "KV": KV, "P": P, "X": X, "Xd": Xd, "z": z, "H": H, "accel": acc_used}


ESTIMATE_ROUNDING = 1e-9
"""Relative slack of the estimate's and the radius's comparisons with their bounds (the
estimator's sums, ~1e-15 relative per step over 2000 steps, and the kg scale of m)."""


def check_adaptive_a_priori_on_run(ap: AdaptiveAPriori, scenario, log) -> dict:
    """The adaptive a-priori certificate against a run: ||e_xy(t_k)|| against the envelope at
    every sample, and each hypothesis (and consequence) with its own verdict: the regressor in
    its band and the residual under its bound (the estimator's formula on the logged states and
    torques at the true mass), the estimate within its bound of the true mass and the claimed
    radius under its bound, the law's beta and ||z|| under theirs, the error's components under
    the induction's bounds, and the run's payload input at the true mass under the a-priori one
    (the model at the run's states within ``model_margin`` of the plan's)."""
    from mami_drake.verification.a_priori import window_ratio
    from mami_drake.verification.inputs import payload_input

    t = np.asarray(log["t"], dtype=float)
    n = min(t.size, ap.t.size)
    eps, eps_dot = np.asarray(log["eps"], dtype=float)[:n], np.asarray(log["eps_dot"], dtype=float)[:n]
    measured = np.linalg.norm(eps[:, :2], axis=1)
    out = {"holds": bool(np.all(measured <= ap.envelope[:n]))}
    gap = ap.envelope[1:n] - measured[1:]
    i = int(np.argmin(gap))
    out["margin"], out["margin_t"] = float(gap[i]), float(t[1 + i])
    t_end = float(t[n - 1])
    t0s = np.round(np.arange(AFTER, min(1.5, t_end - 0.1) + 1e-9, 0.1), 10)  # the windows [t0, t_end] the run has
    out["ratio"], out["ratio_t0"] = (window_ratio(t[:n], ap.envelope[:n], measured, t0s=t0s, t_end=t_end)
                                     if t0s.size else (float("nan"), float("nan")))
    after = t[:n] >= AFTER - 1e-12
    out["peak_measured_after"] = float(measured[after].max()) if after.any() else float("nan")
    m_true = (np.asarray(log["payload_mass_true_at"], dtype=float)[:n] if "payload_mass_true_at" in log
              else np.full(n, float(np.asarray(log["payload_mass_true"]))))
    hyp = {}
    model = scenario.models()[0]
    phi, phidot = np.asarray(log["phi"], dtype=float)[:n], np.asarray(log["phidot"], dtype=float)[:n]
    torque = np.asarray(log["torque"], dtype=float)[:n]
    pw, eta = run_regression(model, phi, phidot, torque, float(m_true[0]), float(ap.t[1] - ap.t[0]))
    lo, hi = ap.phi_lo[: n - 1], ap.phi_hi[: n - 1]
    band = float(np.max(np.maximum(lo - pw, pw - hi) / np.maximum(hi, 1e-300)))
    hyp["the regressor inside its band"] = (bool(np.all((pw >= lo) & (pw <= hi))),
                                            f"largest excess {max(band, 0.0):.3g} of the bound")
    use = float(np.max(eta / ap.eta_hi[: n - 1]))
    hyp["the regression residual inside its bound"] = (bool(use <= 1.0), f"largest use {use:.3g}")
    if "m_hat" in log:
        err = np.abs(np.asarray(log["m_hat"], dtype=float)[:n] - m_true)
        use = float(np.max(err / ap.estimate_bound[:n]))
        hyp["the estimate within its bound of the true mass"] = (
            bool(np.all(err <= ap.estimate_bound[:n] * (1.0 + ESTIMATE_ROUNDING) + ESTIMATE_ROUNDING * m_true)),
            f"largest use {use:.3g}; bound after {AFTER:g} s {ap.estimate_bound[:n][after].max():.3g} kg")
        rad = np.asarray(log["radius"], dtype=float)[:n]
        use = float(np.max(rad / ap.radius_bound[:n]))
        inside = bool(np.all(rad <= ap.radius_bound[:n] * (1.0 + ESTIMATE_ROUNDING)))
        hyp["the claimed radius inside its bound"] = (inside, f"largest use {use:.3g}")
    if "beta" in log:
        beta = np.asarray(log["beta"], dtype=float)[: n - 1]
        use = float(np.max(beta / ap.beta_bound[: n - 1]))
        hyp["beta inside its bound"] = (bool(np.all(beta <= ap.beta_bound[: n - 1])), f"largest use {use:.3g}")
    if "z_norm" in log:
        z = np.asarray(log["z_norm"], dtype=float)[: n - 1]
        zb = np.maximum(ap.z_bound[: n - 1], 1e-300)
        use = float(np.max(np.where(z > 0, z / zb, 0.0)))
        inside = bool(np.all(z <= ap.z_bound[: n - 1] * (1.0 + ESTIMATE_ROUNDING)))
        hyp["||z|| inside its bound"] = (inside, f"largest use {use:.3g}")
    xs = np.abs(np.hstack([eps, eps_dot])).T
    use = float(np.max(xs / np.maximum(ap.x_bound[:, :n], 1e-300)))
    hyp["the error's components inside the induction's bounds"] = (bool(np.all(xs <= ap.x_bound[:, :n])),
                                                                  f"largest use {use:.3g}")
    if "torque_robust" in log:
        terms = model_terms(model, phi, phidot, np.asarray(log["q"], dtype=float)[:n] if "q" in log else None)
        j = np.arange(n - 1)
        start = {k: v[j] for k, v in terms.items()}
        T_r = np.asarray(log["torque_robust"], dtype=float)[:n]
        m_hat = np.asarray(log["m_hat"], dtype=float)[:n] if "m_hat" in log else np.full(n, ap.m_nominal)
        p = payload_input(start, (torque - T_r)[j], T_r[j], ap.m_nominal, m_hat[j], float(m_true[0]))
        pxy = np.linalg.norm(p[:, :2], axis=1)
        use = float(np.max(pxy / np.maximum(ap.P_xy[: n - 1], 1e-300)))
        hyp["the run's payload input inside the a-priori one"] = (bool(use <= 1.0), f"largest use {use:.3g}")
    out["hypotheses"] = {k: {"holds": v[0], "detail": v[1]} for k, v in hyp.items()}
    out["hypotheses_hold"] = all(v[0] for v in hyp.values())
    return out


def adaptive_a_priori_lines(ap: AdaptiveAPriori) -> list[str]:
    """What ``mami-drake certify`` prints for the adaptive law."""
    s = ap.settings
    after = ap.t >= AFTER - 1e-12
    return [
        f"certificate (a priori: from the scenario alone, before any run; adaptive, L1 with the estimator's derived "
        f"convergence): envelope peak {ap.envelope.max():.4g} m, after {AFTER:g} s {ap.peak_after:.4g} m, at the end "
        f"{ap.envelope[-1]:.4g} m",
        f"  the estimate: |m_hat - m| <= {ap.estimate_bound[1]:.3g} kg from the first period, "
        f"<= {ap.estimate_bound[after].max():.3g} kg after {AFTER:g} s (the plan's excitation and the estimator's "
        f"forgetting; the regression's residual at most {ap.eta_hi.max():.3g}); the claimed radius <= "
        f"{ap.radius_bound[after].max():.3g} kg",
        f"  hypotheses (checked on a run by `mami-drake check`): the regressor within {s.regressor_margin:.0%} of "
        f"the plan's, the residual within {1 + s.residual_margin:g}x the plan's one-hold residual, the model at the "
        f"run's states within {s.model_margin:.0%} of the plan's, Sigma within {s.sigma_tube:g} rad/s^2 of the "
        "plan's beyond the initial offset's response, one payload mass",
        "  certified at the samples t_k = k h only; the motion between samples is not bounded",
    ]


def adaptive_a_priori_for_log(log, scenario) -> list[str]:
    """``mami-drake check``'s adaptive a-priori lines for a run of ``scenario``."""
    try:
        ap = adaptive_a_priori_certificate(scenario)
        r = check_adaptive_a_priori_on_run(ap, scenario, log)
    except (ValueError, KeyError, TypeError) as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        return [f"  certificate (a priori): not computed ({msg})"]
    hyp = r["hypotheses_hold"]
    word = ("holds" if r["holds"] else "VIOLATED") if hyp else "HYPOTHESIS FAILED"
    lines = [f"  certificate (a priori: from the scenario alone; adaptive): envelope after {AFTER:g} s "
             f"{ap.peak_after:.4g} m, measured {r['peak_measured_after']:.4g} m; smallest margin {r['margin']:.3g} m "
             f"at t = {r['margin_t']:.4g} s; largest window ratio {r['ratio']:.3g}x (t0 = {r['ratio_t0']:g} s)"]
    for name, v in r["hypotheses"].items():
        lines.append(f"  certificate (a priori): hypothesis: {name}: {'held' if v['holds'] else 'FAILED'}"
                     + (f" ({v['detail']})" if v["detail"] else ""))
    lines.append(f"  certificate (a priori): {word}"
                 + ("" if hyp else " (the a-priori envelope does not apply to this run)"))
    return lines
