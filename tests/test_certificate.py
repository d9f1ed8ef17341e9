"""The certificate of the sampled closed loop (docs/certificate.md): the channel, the SDP and its
verification, the input bounds against logged runs, the verdict on the shipped scenario's runs,
and counter-tests that catch real violations."""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import pytest

from mami_drake.scenario import load_scenario, paper_scenario_path
from mami_drake.simulation import simulate
from mami_drake.verification.certificate import (
    check_certificate_log,
    interval_robust_constant,
    settings_from_scenario,
)
from mami_drake.verification.channel import expm_channel, l1_tail, peak_gain_l1, sampled_channel
from mami_drake.verification.sdp import (
    CertificateRefused,
    best_ellipsoid,
    exact_positive_definite,
    verify_ellipsoid,
)

H = 1e-3


# ------------------------------------------------------------------ the channel


@pytest.mark.parametrize("lam", [5.0, 10.0, 23.0])
def test_l1_norm_of_the_sampled_channel_is_one_over_lambda_squared(lam):
    total, err = peak_gain_l1(lam, H)
    # The truncated sum plus its exact tail is 1/lambda^2; the stated error bound covers the rest.
    assert abs(total - 1.0 / lam**2) <= err
    assert err < 1e-11 / lam**2
    # The tail formula against a fine quadrature of s e^(-lambda s) from T to 40/lambda.
    T = 0.3
    s = np.linspace(T, 40.0 / lam, 400001)
    f = s * np.exp(-lam * s)
    quad = float(np.sum((f[1:] + f[:-1]) * np.diff(s)) / 2.0)
    assert l1_tail(lam, T) == pytest.approx(quad, rel=1e-8)  # trapezoid error ~ (ds)^2


def test_closed_form_exponential_solves_the_channel_ode():
    lam, t, dt = 10.0, 0.037, 1e-6
    A = np.array([[0.0, 1.0], [-lam * lam, -2.0 * lam]])
    d = (expm_channel(lam, t + dt) - expm_channel(lam, t - dt)) / (2 * dt)
    np.testing.assert_allclose(d, A @ expm_channel(lam, t), rtol=1e-8, atol=1e-8)
    np.testing.assert_array_equal(expm_channel(lam, 0.0), np.eye(2))


def test_envelope_bounds_the_exact_recursion_and_is_attained_by_the_worst_input():
    """The sampled recursion with a bounded hold-mean input stays under the envelope; the input
    w = W (aligned, constant) attains its L1 part to 1e-12."""
    n = 800
    ch = sampled_channel((10.0, 10.0), H, n)
    rng = np.random.default_rng(7)
    W = np.full(n, 0.3)
    env = ch.envelope(np.zeros(2), np.zeros(2), W, np.zeros(n))
    for trial in range(3):
        xi = [np.array([1e-4, -2e-3]), np.array([0.0, 1e-3])] if trial else [np.zeros(2), np.zeros(2)]
        env0 = ch.envelope(xi[0], xi[1], W, np.zeros(n))
        dirs = rng.normal(size=(n, 2)) if trial < 2 else np.tile([1.0, 0.0], (n, 1))
        w = W[:, None] * dirs / np.linalg.norm(dirs, axis=1)[:, None]
        e = np.empty(n + 1)
        for k in range(n + 1):
            e[k] = math.hypot(xi[0][0], xi[1][0])
            if k < n:
                xi = [ch.phi[a] @ xi[a] + ch.gamma[a] * w[k, a] for a in range(2)]
        assert np.all(e <= env0 * (1 + 1e-12))
    # Constant aligned input from rest: the response is the partial L1 sums, the envelope exactly.
    xi = np.zeros(2)
    for _ in range(n):
        xi = ch.phi[0] @ xi + ch.gamma[0] * 0.3
    assert xi[0] == pytest.approx(env[n], rel=1e-12)


# ------------------------------------------------------------------ the SDP


@pytest.fixture(scope="module")
def plate_channel():
    from mami_drake.verification.certificate import plate_error_system

    ch = sampled_channel((10.0, 10.0), H, 4)
    return (ch, *plate_error_system(ch))


def test_ellipsoid_is_verified_and_no_tighter_than_the_exact_peak_gain(plate_channel, tmp_path, monkeypatch):
    monkeypatch.setenv("MAMI_CERTIFICATE_CACHE", str(tmp_path))
    ch, phi, G, C = plate_channel
    cert = best_ellipsoid(phi, G, C)
    assert cert.verified_exactly and cert.solver == "Clarabel"
    # No quadratic certificate can beat the exact peak gain (1/lambda^2 = 0.01 s^2); measured 1.089x.
    assert ch.l1 <= cert.gain <= 1.2 * ch.l1
    # Cached: the second call reads the file and returns the same certificate.
    files = list(tmp_path.glob("ellipsoid-*.json"))
    assert len(files) == 1
    assert best_ellipsoid(phi, G, C) == cert


def test_a_certificate_that_fails_is_refused(plate_channel):
    _, phi, G, C = plate_channel
    cert = best_ellipsoid(phi, G, C, use_cache=False)
    P = cert.P_array()
    # The same P with a rate a 5x too fast: LMI 1 fails.
    with pytest.raises(CertificateRefused, match="LMI 1"):
        verify_ellipsoid(phi, G, C, P, cert.gamma, min(0.9, 5 * cert.a))
    # gamma 10 % too small: LMI 2 (||e||^2 <= gamma V) fails.
    with pytest.raises(CertificateRefused, match="LMI 2"):
        verify_ellipsoid(phi, G, C, P, 0.9 * cert.gamma, cert.a)


PAPER_LAMBDAS = (10.0, 10.0, 10.0, 5.0, 5.0, 5.0)


def test_sampled_theorem1_is_verified_cached_and_refused_when_tampered(tmp_path, monkeypatch):
    """Theorem 1 under the hold (docs/certificate.md §9): the SDP's point passes the float and
    exact checks; a rate past the loop's decay, or the held relay's constant halved on the
    plate's group of components, is refused."""
    import dataclasses

    from mami_drake.verification.sampled_theorem1 import (
        component_groups,
        sampled_theorem1,
        verify_sampled_theorem1,
    )

    monkeypatch.setenv("MAMI_CERTIFICATE_CACHE", str(tmp_path))
    assert component_groups(PAPER_LAMBDAS) == ((0, 1, 2), (3, 4, 5))
    levels = (0.42, 0.037)  # the +20 % interval run's median ||u1|| on e and on e_bar
    cert = sampled_theorem1(PAPER_LAMBDAS, 2e4, H, interval_robust_constant(0.2), levels, 0.0156)
    assert cert.verified_exactly and cert.solver == "Clarabel"
    verify_sampled_theorem1(cert)
    assert len(list(tmp_path.glob("sampled-theorem1-*.json"))) == 1
    assert sampled_theorem1(PAPER_LAMBDAS, 2e4, H, interval_robust_constant(0.2), levels, 0.0156) == cert
    # The ultimate bound at these levels is 1.77 mm, above Theorem 1's continuous 1.70 mm: the
    # held relay's second-order term on e costs 0.28 of the relay's constant there, within 1.3x of
    # its floor Gamma^T X Gamma U^2 / 2 (the held input's own energy), the hold remainder a tenth;
    # the e_bar group, with its larger P_22, needs the larger multiplier (docs/certificate.md §9.5).
    relay = cert.t / cert.q_scale * H * cert.c_star
    X = cert.blocks()[0]
    from mami_drake.verification.channel import _phi_gamma

    g = _phi_gamma(10.0, H)[1]
    floor = float(g @ X @ g)
    assert floor <= cert.mu1[0] < 1.5 * floor
    assert cert.mu1[1] > cert.mu1[0]
    assert 0.1 * relay < 0.5 * cert.mu1[0] * levels[0] ** 2 < 0.5 * relay
    assert 0.5 * cert.mu2 * 0.0156**2 < 0.3 * relay
    assert 1.70e-3 < cert.ultimate < 1.85e-3
    with pytest.raises(CertificateRefused):
        verify_sampled_theorem1(dataclasses.replace(cert, a=min(0.9, 2.0 * cert.a)))
    with pytest.raises(CertificateRefused):
        verify_sampled_theorem1(dataclasses.replace(cert, mu1=(0.5 * cert.mu1[0], cert.mu1[1])))
    with pytest.raises(CertificateRefused):
        verify_sampled_theorem1(dataclasses.replace(cert, mu1=(cert.mu1[0], 0.5 * cert.mu1[1])))


def test_relay_constant_at_a_state_is_the_worst_mass_of_the_set():
    """c*(kappa) (docs/certificate.md §9.5) = max over the set of a^2 / (4 b), with eig(E) between
    0 and kappa delta, on a fine grid of delta, for several payload shares kappa; kappa = 1 is
    interval_robust_constant."""
    from mami_drake.verification.certificate import interval_robust_constant_at

    r = 0.2
    d = np.linspace(-r, r, 20001)
    for kappa in (0.0, 0.3, 0.6026, 0.7556, 1.0):
        neg = d < 0
        s_max = np.where(neg, 1.0 / (1.0 + kappa * np.minimum(d, 0.0)), 1.0)  # ||S||
        s_min = np.where(neg, 1.0, 1.0 / (1.0 + kappa * np.maximum(d, 0.0)))  # lambda_min(S)
        a = np.abs(d) * s_max * (1 - r) / r
        b = s_min * (1 + r)
        assert np.all(a <= b) and np.all(a / (2 * b) <= 1)
        expect = float(np.max(a * a / (4 * b)))
        assert float(interval_robust_constant_at(r, kappa)) == pytest.approx(expect, rel=1e-12)
    assert float(interval_robust_constant_at(r, 1.0)) == pytest.approx(interval_robust_constant(r), rel=1e-15)


def test_exact_positive_definiteness_decides_what_floating_point_cannot():
    assert exact_positive_definite(np.array([[2.0, 1.0], [1.0, 2.0]]))
    assert not exact_positive_definite(np.array([[1.0, 1.0], [1.0, 1.0]]))
    # det = 2^-52 > 0 exactly, with eigenvalues 2 and ~2^-53, at the rounding level of the first.
    A = np.array([[1.0, 1.0], [1.0, 1.0 + 2.0**-52]])
    assert Fraction(A[0, 0]) * Fraction(A[1, 1]) - Fraction(A[0, 1]) ** 2 == Fraction(1, 2**52)
    assert exact_positive_definite(A)
    assert not exact_positive_definite(np.array([[1.0, 1.0], [1.0, 1.0 - 2.0**-52]]))


def test_interval_robust_constant_is_the_worst_mass_of_the_set():
    """c* = max over the set of a^2 / (4 b) (docs/certificate.md §4), on a fine grid of delta."""
    r = 0.2
    d = np.linspace(-r, r, 20001)
    neg = d < 0
    a = np.where(neg, np.abs(d) * (1 - r) / (r * (1 + np.minimum(d, 0))), d * (1 - r) / r)
    b = np.where(neg, 1 + r, (1 + r) / (1 + np.maximum(d, 0)))
    assert np.all(a <= b)  # saturated zone: (a - b) ||z|| <= 0
    assert np.all(a / (2 * b) <= 1)  # the maximum of a||z|| - b||z||^2 is inside ||z|| <= 1
    assert float(np.max(a * a / (4 * b))) == pytest.approx(interval_robust_constant(r), rel=1e-12)


# ------------------------------------------------------------------ logged runs


def _scenario(**changes):
    return load_scenario(paper_scenario_path()).replace(plant={"kind": "exact"}, **changes)


_RUNS = {
    "adaptive+": dict(controller="adaptive", payload_error=0.2),
    "adaptive-": dict(controller="adaptive", payload_error=-0.2),
    "interval+": dict(bounds="interval", payload_error=0.2),
    "interval-": dict(bounds="interval", payload_error=-0.2),
    "oracle-": dict(bounds="oracle", payload_error=-0.2),
}


@pytest.fixture(scope="module")
def runs():
    from mami_drake.control.laws import Adaptive, Robust

    base = _scenario()
    out = {}
    for kind, spec in _RUNS.items():
        s = base.replace(payload={"error": spec["payload_error"]})
        if spec.get("controller") == "adaptive":
            s = s.with_law(Adaptive())
        else:
            s = s.with_law(Robust(bounds=spec["bounds"]))
        r = simulate(s)
        out[kind] = (s, r.log, check_certificate_log(r.log, settings_from_scenario(s)))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(_RUNS))
def test_the_certificate_holds_on_the_shipped_scenario(runs, kind):
    s, log, c = runs[kind]
    assert c.applicable and c.interval_holds
    assert c.holds, c.as_dict()
    assert np.all(c.measured <= c.envelope)
    if c.envelope_sampled_theorem1 is not None:
        assert np.all(c.measured <= c.envelope_sampled_theorem1)
    # The exact peak gain beats the quadratic certificate (1.09x); for the robust law with
    # interval bounds, Theorem 1 under the hold beats both (2.02 / 1.81 mm against 5.88 / 4.18 mm).
    assert c.decisive == ("sampled Theorem 1" if kind.startswith("interval") else "L1")


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "target"), [("adaptive+", 5.0), ("adaptive-", 5.0), ("oracle-", 3.0)])
def test_the_certified_envelope_meets_issue_19s_targets(runs, kind, target):
    """Peak envelope after 0.2 s against the measured peak after 0.2 s: measured 2.57x / 2.41x
    (adaptive +-20 %) and 1.20x (oracle, -20 %)."""
    _, _, c = runs[kind]
    assert c.ratio_after <= target


@pytest.mark.slow
def test_interval_bounds_theorem1_on_e_xy_is_within_2x_the_sampled_certificate_at_plus_20_is_not(runs):
    """The robust law with interval bounds: Theorem 1 on e_xy with the refined constant meets 2x
    (continuous time: the hold is outside it); the sampled certificate, Theorem 1 under the
    hold, is 2.29x at +20 % (docs/certificate.md §6, §9) and 1.79x at -20 %."""
    _, _, c = runs["interval+"]
    assert c.continuous_ratio_after <= 2.0
    assert c.ratio_after > 2.0  # the finding, reported; a change that tightens it should update the docs
    # Theorem 1 under the hold: 2.29x, against the L1's 6.7x (docs/certificate.md §9).
    assert c.sampled_theorem1_after < 0.4 * float(c.envelope_l1[c.t >= 0.2 - 1e-12].max())
    _, _, c = runs["interval-"]
    assert c.ratio_after <= 2.0


def _relay_on_the_log(s, log, c):
    """y_k^T u1_k at the true mass (y = B^T P x_k, u1 = p(m_true; t_k), the Appendix's inequality
    at the sample) and the certificate's per-hold constant c*_k."""
    from mami_drake.analysis import lyapunov_P
    from mami_drake.control.gains import FeedbackGains
    from mami_drake.verification.certificate import model_terms
    from mami_drake.verification.inputs import payload_input

    n = len(log["t"])
    j = np.arange(n - 1)
    terms = model_terms(s.models()[0], np.asarray(log["phi"]), np.asarray(log["phidot"]), np.asarray(log["q"]))
    start = {k: v[j] for k, v in terms.items()}
    T_r = np.asarray(log["torque_robust"])
    T_s = np.asarray(log["torque"]) - T_r
    m_nom = float(np.asarray(log["payload_mass_nominal"]))
    m_true = float(np.asarray(log["payload_mass_true_at"])[0])
    u1 = payload_input(start, T_s[j], T_r[j], m_nom, np.full(n - 1, m_nom), m_true)
    P = np.asarray(lyapunov_P(FeedbackGains(tuple(s.control.law.lambdas), getattr(s.control.law, "q_scale", 2e4))))
    x = np.hstack([np.asarray(log["eps"]), np.asarray(log["eps_dot"])])[j]
    y = (x @ P.T)[:, u1.shape[1]:]
    return np.einsum("ki,ki->k", y, u1), c.sampled_theorem1_inputs["c_star"], u1


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["interval+", "interval-"])
def test_the_relay_constant_at_each_state_holds_on_the_logged_runs(runs, kind):
    """The relay's per-hold constant c*_k (the state's payload share kappa_k, docs/certificate.md
    §9.5) bounds y_k^T u1_k at the true mass on every sample, and each group's ||u1_g|| stays inside
    U_g. Not vacuous: y^T u1 reaches 0.69 / 0.87 of c*_k (+20 / -20 %), and at -20 % it exceeds the
    constant kappa = 0 would give (0.133, against 0.152 logged): a too small kappa is caught."""
    from mami_drake.verification.certificate import interval_robust_constant_at
    from mami_drake.verification.sampled_theorem1 import component_groups

    s, log, c = runs[kind]
    yu, c_k, u1 = _relay_on_the_log(s, log, c)
    assert np.all(yu <= c_k), f"worst {float(np.max(yu - c_k)):.3g} at hold {int(np.argmax(yu - c_k))}"
    assert np.all(c_k <= interval_robust_constant(0.2))
    assert float(np.max(yu / c_k)) >= 0.6
    U_g = c.sampled_theorem1_inputs["U_groups"]
    for g, bound in zip(component_groups(s.control.law.lambdas), U_g, strict=True):
        assert np.all(np.linalg.norm(u1[:, list(g)], axis=1) <= bound)
    if kind == "interval-":
        assert float(np.max(yu)) > float(interval_robust_constant_at(0.2, 0.0))


def _logged_input(log, ch):
    """The hold-mean input wbar_j the log implies: d_j = xi_(j+1) - Phi xi_j = Gamma wbar_j + rho_j,
    projected on Gamma; returns (||wbar_xy,j||, the projection's error bound factor 1/|Gamma|)."""
    eps, eps_dot = np.asarray(log["eps"]), np.asarray(log["eps_dot"])
    w = []
    for a in range(2):
        xi = np.stack([eps[:, a], eps_dot[:, a]], axis=1)
        d = xi[1:] - xi[:-1] @ ch.phi[a].T
        g = ch.gamma[a]
        w.append(d @ g / (g @ g))
    return np.hypot(w[0], w[1]), 1.0 / float(np.linalg.norm(ch.gamma[0]))


@pytest.mark.slow
@pytest.mark.parametrize("kind", list(_RUNS))
def test_the_logged_input_never_exceeds_its_bound(runs, kind):
    """Each hold's input, rebuilt from the log, is inside W_j (+ the intra-hold remainder's share
    of the projection, (rho_e + rho_v) D_j / |Gamma|); the a-priori hold remainder alone bounds it
    once the adaptive law's estimate is in (P_j tiny)."""
    s, log, c = runs[kind]
    ch = sampled_channel(settings_from_scenario(s).lambdas_xy, H, 4)
    w, inv_g = _logged_input(log, ch)
    slack = (ch.rho_e + ch.rho_v) * c.inputs.D * inv_g
    excess = w - (c.inputs.W + slack)
    assert np.all(excess <= 0), f"worst {excess.max():.3g} m/s^2 at hold {int(np.argmax(excess))}"
    # The bound is not vacuous: the input reaches a fair share of it where it is large.
    assert w.max() >= 0.3 * c.inputs.W.max()


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["interval+", "oracle-"])
def test_the_logged_input_of_all_six_components_never_exceeds_its_bound(runs, kind):
    """Theorem 1 under the hold bounds the input of all six components of eps: ||u1|| <= U_k at
    the sample and ||u2|| <= H + Delta_k. The hold-mean input the log implies (per component,
    as in _logged_input) stays inside U_k + H + Delta_k plus the projection's share of rho."""
    s, log, c = runs[kind]
    b = c.sampled_theorem1_inputs
    eps, eps_dot = np.asarray(log["eps"]), np.asarray(log["eps_dot"])
    w = []
    for i, lam in enumerate(s.control.law.lambdas):
        ch = sampled_channel((lam, lam), H, 4)
        xi = np.stack([eps[:, i], eps_dot[:, i]], axis=1)
        d = xi[1:] - xi[:-1] @ ch.phi[0].T
        g = ch.gamma[0]
        w.append(d @ g / (g @ g))
    w = np.linalg.norm(np.array(w), axis=0)
    inv_g = 1.0 / min(float(np.linalg.norm(sampled_channel((lam, lam), H, 4).gamma[0])) for lam in (5.0, 10.0))
    excess = w - (b["U"] + b["u2"] + b["rho"] * inv_g)
    assert np.all(excess <= 0), f"worst {excess.max():.3g} m/s^2 at hold {int(np.argmax(excess))}"
    # Not vacuous. With oracle bounds U_k is the true mass's own input; with interval bounds the
    # bound's peak is at the set's far end, where residual and robust term add (0.77 m/s^2 at
    # +20 %, against the true 0.23): the input reaches 30 % of it there (a quarter asserted).
    assert w.max() >= (0.5 if kind == "oracle-" else 0.25) * (b["U"] + b["u2"]).max()


# ------------------------------------------------------------------ counter-tests


@pytest.mark.slow
def test_a_true_payload_outside_the_interval_is_caught():
    """+35 % with a declared +-20 %: the estimate is pinned at the edge, the interval misses the
    true mass, and the measured error (1.8 mm) exceeds the envelope the interval claims."""
    from mami_drake.control.laws import Adaptive

    s = _scenario(payload={"error": 0.35}, motion={"duration": 0.5}).with_law(Adaptive())
    c = check_certificate_log(simulate(s).log, settings_from_scenario(s))
    assert not c.interval_holds
    assert not c.holds
    # A failed hypothesis is its own verdict (not "violated", not "holds"): the envelope it
    # claims does not apply.
    assert c.status == "hypothesis failed"
    assert c.verdict.startswith("hypothesis failed (the true payload left the admitted interval): not certified")
    assert c.margin < 0


@pytest.mark.slow
def test_a_hold_remainder_past_its_bound_is_caught():
    """The adaptive law run without hold compensation, certified as if it were compensated: the
    hold's first-order remainder (h/2 x jerk, 30 um of error) is past the second-order bound."""
    from mami_drake.control.laws import Adaptive

    s = _scenario(payload={"error": 0.2}, motion={"duration": 1.0},
                  control={"hold_compensation": False}).with_law(Adaptive())
    log = simulate(s).log
    honest = check_certificate_log(log, settings_from_scenario(s))
    assert honest.holds  # with the first-order remainder in its bound, the certificate holds
    from dataclasses import replace

    claimed = check_certificate_log(log, replace(settings_from_scenario(s), compensated=True))
    assert not claimed.holds
    assert claimed.margin < 0


def test_laws_and_plants_without_a_certificate_say_so():
    from mami_drake.control.laws import Stabilizing

    s = _scenario().with_law(Stabilizing())
    c = check_certificate_log({}, settings_from_scenario(s))
    assert not c.applicable and "no certificate" in c.verdict
    s = load_scenario(paper_scenario_path())  # the SAP plant
    c = check_certificate_log({}, settings_from_scenario(s))
    assert not c.applicable and "sap" in c.verdict


# ------------------------------------------------------------------ gains from the certificate


@pytest.mark.slow
def test_the_certificate_predicts_itself_for_other_gains(runs):
    """From the paper gains' run, the predicted envelope at lambda = 10 is that run's own (the
    reference starts 1e-16 m off the plan, hence 1e-9 and not 1e-12), and at lambda = 20 it is
    within 1 % of the certificate of a run made with lambda = 20 (measured 0.1 %)."""
    from mami_drake.control.laws import Adaptive
    from mami_drake.verification.synthesis import choose_lambda, predicted_peak

    s, _, c = runs["adaptive+"]
    settings = settings_from_scenario(s)
    assert predicted_peak(c, settings, 10.0) == pytest.approx(c.peak_envelope_after, rel=1e-9)
    s20 = s.with_law(Adaptive(lambdas=(20.0, 20.0, 20.0, 5.0, 5.0, 5.0)))
    c20 = check_certificate_log(simulate(s20).log, settings_from_scenario(s20))
    assert c20.holds
    assert predicted_peak(c, settings, 20.0) == pytest.approx(c20.peak_envelope_after, rel=1e-2)
    lam, table = choose_lambda(c, settings, [10.0, 20.0, 50.0, 80.0])
    assert lam == 50.0  # the hold's limit (lambda h <= 0.05) binds: 80 is refused
    assert not table[80.0][1] and table[50.0][0] < table[20.0][0] < table[10.0][0]


@pytest.mark.slow
def test_metrics_json_and_mami_drake_check_carry_the_verdict(runs, tmp_path, capsys):
    import json

    from mami_drake.cli import CHECK_NOT_CERTIFIED_EXIT, main
    from mami_drake.simulation import SimulationResult
    from mami_drake.studies.comparison import write_run
    from mami_drake.verification.certificate import INTER_SAMPLE_NOTE

    s, log, c = runs["adaptive+"]
    metrics = write_run(SimulationResult(s, log, {"peak_position_error": 0.0}, 0.0, None), tmp_path / "run")
    assert metrics["certificate"]["verdict"] == "holds"
    assert metrics["certificate"]["peak_envelope_after"] == pytest.approx(c.peak_envelope_after, rel=1e-12)
    assert json.loads((tmp_path / "run" / "metrics.json").read_text())["certificate"]["holds"] is True
    assert main(["check", str(tmp_path / "run" / "log.npz")]) == 0
    out = capsys.readouterr().out
    assert "certificate (a posteriori: from this run's logged torques and states; adaptive, L1)" in out
    assert "certificate: holds" in out
    assert INTER_SAMPLE_NOTE in out  # only the samples are certified, and it says so
    # check compares the run with both tiers: the adaptive law's a-priori one (from the scenario
    # alone, the estimator's convergence derived from the plan) holds too, every hypothesis held.
    assert "certificate (a priori: from the scenario alone; adaptive)" in out
    assert "  certificate (a priori): holds" in out and "HYPOTHESIS FAILED" not in out
    # The tightest margin is printed with where it is, after t = 0 (the t = 0 term is the
    # integrator's 1e-9 m by construction).
    d = metrics["certificate"]
    assert d["margin_k"] >= 1 and d["margin_t"] == pytest.approx(d["margin_k"] * H, rel=1e-9)
    gap = c.envelope[1:] - c.measured[1:]
    assert d["margin_tight"] == pytest.approx(float(gap.min()), rel=1e-12)
    assert f"tightest margin {d['margin_tight']:.3g} m at t = {d['margin_t']:.6g} s (sample {d['margin_k']}" in out
    # The same log with the error inflated (x 3): not the model's pose at the logged joints
    # minus the plan any more, so the log is refused as inconsistent: exit 4, not "violated".
    bad = dict(log)
    bad["eps"] = np.array(log["eps"]) * 3.0
    bad["eps_dot"] = np.array(log["eps_dot"]) * 3.0
    np.savez(tmp_path / "run" / "log.npz", **bad)
    assert main(["check", str(tmp_path / "run" / "log.npz")]) == CHECK_NOT_CERTIFIED_EXIT
    assert "certificate: LOG INCONSISTENT (the logged eps is not the model's pose" in capsys.readouterr().out


def test_choose_gains_takes_the_admitted_candidate_with_the_smallest_worst_certificate():
    """verification.synthesis.choose_gains (docs/certificate.md §9.4): the worst of a candidate's
    payload rows decides, and a candidate with one row not admitted (a torque limit, the hold, or
    a violated certificate) is out."""
    from mami_drake.verification.synthesis import choose_gains

    def row(lam, s, cert, ok=True):
        return {"lambda": lam, "q_scale": s, "certified_after": cert, "admitted": ok}

    rows = [row(10, 2e4, 2.35e-3), row(10, 2e4, 2.05e-3), row(50, 2e4, 1.74e-4), row(50, 2e4, 1.26e-4),
            row(50, 2e5, 1.9e-4), row(50, 2e5, 1.2e-4), row(80, 2e4, 1e-5, ok=False), row(80, 2e4, 1e-5)]
    assert choose_gains(rows) == (50, 2e4)
    with pytest.raises(ValueError, match="no candidate"):
        choose_gains([row(80, 2e4, 1e-5, ok=False)])


# ------------------------------------------------------------------ the defects of issue 28


def test_a_tampered_cached_certificate_is_refused_and_recomputed(plate_channel, tmp_path, monkeypatch):
    """A cached certificate is re-verified when it is read. With the two multipliers halved (a
    point the verifier refuses), or c* halved, or the ellipsoid's gamma halved, the file is
    refused with a warning and the certificate computed afresh: the same one as before."""
    import json

    from mami_drake.verification.sampled_theorem1 import sampled_theorem1
    from mami_drake.verification.sdp import CachedCertificateRefused

    monkeypatch.setenv("MAMI_CERTIFICATE_CACHE", str(tmp_path))
    args = (PAPER_LAMBDAS, 2e4, H, interval_robust_constant(0.2), (0.42, 0.037), 0.0156)
    cert = sampled_theorem1(*args)
    (path,) = tmp_path.glob("sampled-theorem1-*.json")
    good = json.loads(path.read_text())
    for field, change in (("mu1", lambda v: [0.5 * x for x in v]), ("c_star", lambda v: 0.5 * v),
                          ("a", lambda v: 2.0 * v)):
        path.write_text(json.dumps({**good, field: change(good[field])}))
        with pytest.warns(CachedCertificateRefused, match="cached certificate refused"):
            again = sampled_theorem1(*args)
        assert again == cert, field
        assert json.loads(path.read_text()) == good  # rewritten with the verified certificate
    # An untouched file is read without a warning.
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error", CachedCertificateRefused)
        assert sampled_theorem1(*args) == cert
    _, phi, G, C = plate_channel
    ell = best_ellipsoid(phi, G, C)
    (epath,) = tmp_path.glob("ellipsoid-*.json")
    egood = json.loads(epath.read_text())
    epath.write_text(json.dumps({**egood, "gamma": 0.5 * egood["gamma"]}))
    with pytest.warns(CachedCertificateRefused, match="LMI 2"):
        assert best_ellipsoid(phi, G, C) == ell


def test_the_relay_constant_is_checked_against_the_design():
    """c* of a sampled Theorem 1 certificate must be the design's (1 / (4 (1 + r)) for interval
    bounds, 1/4 for oracle bounds): c* x 0.5 is refused."""
    import dataclasses

    from mami_drake.verification.certificate import check_relay_constant, design_relay_constant
    from mami_drake.verification.sampled_theorem1 import SampledTheorem1

    c = interval_robust_constant(0.2)
    assert design_relay_constant("robust_interval", 0.2) == c and design_relay_constant("robust_oracle", None) == 0.25
    cert = SampledTheorem1(lambdas=PAPER_LAMBDAS, q_scale=2e4, h=H, c_star=c, t=1.0, n=(0.0,) * 6, mu1=(1.0, 1.0),
                           mu2=1.0, a=1e-3, u_ref=(1.0, 1.0), d_ref=1.0, ultimate=1.0, solver="Clarabel",
                           verified_exactly=True)
    check_relay_constant(cert, "robust_interval", 0.2)
    with pytest.raises(CertificateRefused, match="below the design"):
        check_relay_constant(dataclasses.replace(cert, c_star=0.5 * c), "robust_interval", 0.2)
    with pytest.raises(CertificateRefused, match="below the design"):
        check_relay_constant(dataclasses.replace(cert, c_star=0.5 * 0.25), "robust_oracle", None)
    # The interval law's constant (0.208) is below the oracle law's 1/4: refused for the oracle law.
    with pytest.raises(CertificateRefused):
        check_relay_constant(cert, "robust_oracle", None)


@pytest.mark.slow
def test_a_halved_relay_constant_in_the_run_check_is_refused(runs, monkeypatch):
    """The run's check refuses a sampled Theorem 1 certificate with c* x 0.5 (its envelope would be
    lower): the run keeps its L1 and ellipsoid envelopes and says why."""
    import dataclasses

    import mami_drake.verification.sampled_theorem1 as st1

    real = st1.sampled_theorem1
    monkeypatch.setattr(st1, "sampled_theorem1",
                        lambda *a, **k: dataclasses.replace(real(*a, **k), c_star=0.5 * a[3]))
    s, log, honest = runs["interval+"]
    c = check_certificate_log(log, settings_from_scenario(s))
    assert c.envelope_sampled_theorem1 is None and "below the design" in c.sampled_theorem1_refused
    assert c.decisive == "L1" and c.holds
    assert np.all(c.envelope >= honest.envelope)  # never the lower, unverified envelope


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "low", "high"), [("interval+", 0.6, 0.75), ("interval-", 0.8, 0.95),
                                                   ("oracle-", 0.2, 0.6)])
def test_the_relay_inequality_is_checked_on_the_log(runs, kind, low, high):
    """The sampled Theorem 1's hypothesis y_k^T u1_k <= c*_k at the true mass, checked by the run's
    check itself: it holds and is not vacuous (0.69 / 0.87 of c*_k on the interval runs, 0.36 on
    the oracle one, as measured; bands of about +-0.1 around them)."""
    _, _, c = runs[kind]
    assert c.relay_holds is True
    assert low <= c.relay_use <= high


@pytest.mark.slow
def test_a_true_payload_outside_the_interval_fails_the_hypothesis_even_when_the_envelope_is_not_exceeded(
        runs, tmp_path, capsys):
    """The issue's case: the true payload outside the admitted interval, the claimed envelope not
    exceeded. It read "holds (...)" and exited 0; now its own verdict and exit 4."""
    from mami_drake.cli import CHECK_NOT_CERTIFIED_EXIT, main
    from mami_drake.simulation import SimulationResult
    from mami_drake.studies.comparison import write_run

    s, log, _ = runs["interval+"]
    bad = dict(log)
    bad["payload_mass_true_at"] = np.asarray(log["payload_mass_nominal"]) * np.full(len(log["t"]), 1.25)
    c = check_certificate_log(bad, settings_from_scenario(s))
    assert c.holds and not c.interval_holds
    assert c.status == "hypothesis failed"
    assert c.verdict == ("hypothesis failed (the true payload left the admitted interval): not certified "
                         "(the claimed envelope is not exceeded)")
    write_run(SimulationResult(s, bad, {"peak_position_error": 0.0}, 0.0, None), tmp_path / "run")
    assert main(["check", str(tmp_path / "run" / "log.npz")]) == CHECK_NOT_CERTIFIED_EXIT
    out = capsys.readouterr().out
    assert "certificate: HYPOTHESIS FAILED" in out
    # The honest run: both tiers printed, the a-priori one against this run.
    write_run(SimulationResult(s, log, {"peak_position_error": 0.0}, 0.0, None), tmp_path / "honest")
    assert main(["check", str(tmp_path / "honest" / "log.npz")]) == 0
    out = capsys.readouterr().out
    assert "certificate (a posteriori: from this run's logged torques and states; robust_interval" in out
    assert "certificate (a priori: from the scenario alone; robust_interval)" in out
    assert "hypotheses on this run: tube held, beta inside, input bounds inside" in out
    assert "certificate (a priori): holds" in out


@pytest.mark.slow
def test_the_logs_internal_consistency_is_checked(runs):
    """eps against the state (the model's pose at the logged joints minus the plan), and the plan
    against the scenario's: eps x 0.1 (the issue's log that "held" at 22.9x), eps_dot x (1 + 1e-3),
    or a scenario whose amplitude or frequency is 1 % off the logged u_d, are refused; the honest
    log's deviations are ~1e-13 (the closure solve), 1e4 below STATE_TOLERANCE."""
    from dataclasses import replace

    from mami_drake.verification.certificate import STATE_TOLERANCE

    s, log, c = runs["adaptive+"]
    assert c.consistent and max(c.deviations.values()) < 1e-4 * STATE_TOLERANCE
    settings = settings_from_scenario(s)
    for name, factor in (("eps", 0.1), ("eps_dot", 1.0 + 1e-3)):
        bad = {**log, name: np.asarray(log[name]) * factor}
        b = check_certificate_log(bad, settings, ellipsoid=False)
        assert b.status == "log inconsistent", name
        assert b.verdict.startswith(f"log inconsistent (the logged {name} is not the model's pose"), b.verdict
    for field in ("amplitude", "frequency"):
        b = check_certificate_log(log, replace(settings, **{field: 1.01 * getattr(settings, field)}), ellipsoid=False)
        assert b.status == "log inconsistent" and "is not the scenario's plan" in b.verdict, field


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["adaptive+", "adaptive-"])
def test_the_hold_remainder_is_derived_and_bounds_the_logged_remainder(runs, kind):
    """The hold remainder's bound without an empirical factor (docs/certificate.md §2.2). After
    0.2 s on the adaptive runs the logged input is the compensated hold remainder (P_j ~ 1e-3 of
    it). The derivation charged w'' with the plan's snap alone and e^(3) with the plan's jerk
    alone; with those (factor 1) the logged remainder exceeds the bound by 6.2 / 7.0 % (the
    issue's 3-9 %). What it missed: w'' = e^(4) + 2 lambda e^(3) + lambda^2 e'' (the gains' part,
    2 lambda J = 132 m/s^4 against the snap's 20.7), and the model's drift under the held torque in
    e^(3) (0.64 / 0.72 m/s^3, 10-11 % of the plan's jerk). With both, the bound is 2.6e-5 m/s^2 and
    the logged remainder uses 0.70 / 0.69 of it (factor 3 gave 5.2e-5)."""
    from mami_drake.verification.inputs import plan_rates

    s, log, c = runs[kind]
    settings = settings_from_scenario(s)
    ch = sampled_channel(settings.lambdas_xy, H, 4)
    w, _ = _logged_input(log, ch)
    after = np.asarray(log["t"])[:-1] >= 0.2 - 1e-12
    jerk, snap = plan_rates(settings.amplitude, settings.frequency, settings.direction)
    lam, tau = 10.0, H / 2
    factor_one = 2 * lam * jerk * tau**2 / 2 + lam**2 * jerk * tau**3 / 6 + snap * H**2 / 24
    assert 1.03 <= w[after].max() / factor_one <= 1.09  # the old derivation is short: the finding
    assert 0.6 <= w[after].max() / c.inputs.H <= 1.0  # the derived bound holds and is not vacuous
    assert 0.05 <= c.inputs.drift / jerk <= 0.2
    assert c.inputs.H < 0.6 * 5.2e-5  # tighter than the empirical factor 3


# ------------------------------------------------------------------ the a-priori tier (issue 28)


@pytest.fixture(scope="module")
def unseen_runs():
    """Runs the certificates were not tuned to: other payloads and initial offsets."""
    from mami_drake.control.laws import Robust

    out = {}
    for kind, bounds, err, off in (("interval-13", "interval", -0.13, (-0.004, 0.001, -0.008)),
                                   ("oracle+07", "oracle", 0.07, (0.003, -0.002, 0.005))):
        s = _scenario(payload={"error": err}, motion={"initial_offset": list(off)}).with_law(Robust(bounds=bounds))
        log = simulate(s).log
        out[kind] = (s, log, check_certificate_log(log, settings_from_scenario(s)))
    return out


@pytest.mark.slow
@pytest.mark.parametrize(("kind", "low", "high"), [("interval+", 6.0, 9.0), ("oracle-", 18.0, 30.0),
                                                   ("interval-13", 11.0, 19.0), ("oracle+07", 8.0, 13.0)])
def test_the_a_priori_envelope_bounds_every_sample_of_the_runs(runs, unseen_runs, kind, low, high):
    """The a-priori certificate (docs/certificate.md §10), computed from the scenario alone, is
    above the measured ||e_xy|| at every sample of the paper's runs and of two runs it was not
    tuned to (other payloads, 3-8 mm initial offsets), and its hypotheses hold on each (the
    tube, beta, the run's own input bounds inside the a-priori ones). Its largest window ratio
    (max over [t0, 2 s], t0 = 0.2..1.5 s) is the finding: 7.4x (interval, +20 %), 24.0x (oracle,
    -20 %), 15.0x / 10.6x on the unseen runs, against the issue's targets of 5x and 3x, which it
    misses (the robust term at its bound; docs/certificate.md §10.3). Bands of about +-25 %."""
    from mami_drake.verification.a_priori import a_priori_certificate, check_a_priori_on_run

    s, log, post = {**runs, **unseen_runs}[kind]
    ap = a_priori_certificate(s)
    assert ap.tier == "a priori" and post.tier == "a posteriori"
    r = check_a_priori_on_run(ap, log, post)
    measured = np.linalg.norm(np.asarray(log["eps"])[:, :2], axis=1)
    assert np.all(measured <= ap.envelope), f"worst {float(np.max(measured - ap.envelope)):.3g} m"
    assert r["holds"] and r["hypotheses_hold"], r
    assert low <= r["ratio"] <= high, r
    target = 5.0 if kind.startswith("interval") else 3.0
    assert r["ratio"] > target  # the target is missed: the finding, reported (update the docs if it moves)
    assert r["post_ratio"] < r["ratio"]  # the a-posteriori tier, which reads the log, is tighter


@pytest.mark.slow
def test_a_priori_hypotheses_are_checked_on_the_run(runs):
    """A run whose beta left the a-priori bound (the logged beta x 10) fails the a-priori
    hypothesis: its own verdict, and `check` says so."""
    from mami_drake.verification.a_priori import a_priori_certificate, check_a_priori_on_run

    s, log, post = runs["interval+"]
    ap = a_priori_certificate(s)
    bad = {**log, "beta": np.asarray(log["beta"]) * 10.0}
    r = check_a_priori_on_run(ap, bad, post)
    assert not r["beta_inside"] and not r["hypotheses_hold"]


def test_certify_prints_the_a_priori_certificate_without_simulating(tmp_path, capsys, monkeypatch):
    """`mami-drake certify --scenario S` computes the a-priori tier from the scenario alone: the
    simulator is not called (it raises here). A law it does not cover: one line, exit 2."""
    import mami_drake.simulation as simulation
    from mami_drake.cli import main
    from mami_drake.control.laws import Robust
    from mami_drake.scenario import dump_scenario

    def no_run(*a, **k):
        raise AssertionError("certify simulated")

    monkeypatch.setattr(simulation, "simulate", no_run)
    path = tmp_path / "s.yaml"
    path.write_text(dump_scenario(_scenario(motion={"duration": 0.3}).with_law(Robust(bounds="interval"))))
    assert main(["certify", "--scenario", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("certificate (a priori: from the scenario alone, before any run; robust_interval")
    assert "only" in out and "between samples is not bounded" in out
    # (the adaptive law has its own tier: tests/test_adaptive_a_priori.py)
    path.write_text(dump_scenario(_scenario(motion={"duration": 0.3}).with_law(Robust(form="paper"))))
    assert main(["certify", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no a-priori certificate" in err[0] and "robust_paper" in err[0], err
