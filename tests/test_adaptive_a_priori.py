"""The adaptive law's a-priori certificate (mami_drake/verification/adaptive_a_priori.py,
docs/certificate.md §12): the estimator's error bounded from the plan's excitation, the envelope
from the scenario alone, against runs with payloads and initial offsets it was not built on."""

from __future__ import annotations

import numpy as np
import pytest

from mami_drake.control.estimation import EstimatorSettings
from mami_drake.control.laws import Adaptive
from mami_drake.scenario import dump_scenario, load_scenario, paper_scenario_path
from mami_drake.simulation import simulate
from mami_drake.verification.adaptive_a_priori import (
    adaptive_a_priori_certificate,
    adaptive_a_priori_for_log,
    check_adaptive_a_priori_on_run,
)

DURATION = 1.0
"""[s] The runs' length: the windows [t0, 1 s], t0 = 0.2..0.9 s (the 2 s figures are in the docs)."""

CASES = {
    # payload error, initial offset (x, y [m], theta [rad]): the paper's two runs, and runs with
    # other payloads and offsets (the certificate is the scenario's, never fitted to a run).
    "+20 %": (0.2, (0.0, 0.0, 0.0)),
    "-20 %": (-0.2, (0.0, 0.0, 0.0)),
    "+7 %, offset": (0.07, (0.003, -0.002, 0.005)),
    "-13 %, offset": (-0.13, (-0.004, 0.001, -0.008)),
}


def _scenario(error: float, offset) -> object:
    return load_scenario(paper_scenario_path()).replace(
        plant={"kind": "exact"}, payload={"error": error},
        motion={"duration": DURATION, "initial_offset": list(offset)}).with_law(Adaptive())


@pytest.fixture(scope="module")
def runs():
    out = {}
    for name, (error, offset) in CASES.items():
        s = _scenario(error, offset)
        out[name] = (s, simulate(s).log, adaptive_a_priori_certificate(s))
    return out


@pytest.mark.slow
@pytest.mark.parametrize("case", list(CASES))
def test_the_envelope_is_above_every_sample_and_every_hypothesis_holds(runs, case):
    """On each run the a-priori envelope is above ||e_xy|| at every sample, every hypothesis
    held (each checked at every sample or hold), and the largest window ratio is within the
    issue's <= 10x (measured 2.5x / 4.4x on the paper's 2 s runs, docs/certificate.md §12.3)."""
    s, log, ap = runs[case]
    r = check_adaptive_a_priori_on_run(ap, s, log)
    assert r["holds"] and r["margin"] > 0
    assert r["hypotheses_hold"], r["hypotheses"]
    assert len(r["hypotheses"]) == 8  # none skipped for want of a logged field
    assert r["ratio"] <= 10.0


@pytest.mark.slow
def test_the_derived_estimate_bound_is_below_the_estimators_own_floor(runs):
    """The estimator's error from the plan's excitation and its forgetting: after the first period
    it is bounded far below the radius the estimator claims (its 0.1 % floor), which is what the
    a-posteriori certificate admits; the run's estimate stays inside the derived bound."""
    s, log, ap = runs["+20 %"]
    m_nom = float(s.models()[0].payload_mass)
    floor = s.control.law.estimator.radius_floor * m_nom
    assert ap.estimate_bound[0] == pytest.approx(0.2 * m_nom * (1 + 1e-9))  # before any data: the declared set
    assert np.all(ap.estimate_bound[1:] < 1e-2 * floor)
    err = np.abs(np.asarray(log["m_hat"]) - float(np.asarray(log["payload_mass_true"])))
    assert np.all(err[1:] <= ap.estimate_bound[1:])


@pytest.mark.slow
def test_a_failed_hypothesis_and_a_violated_envelope_get_their_own_verdicts(runs):
    """The +20 % log read as if the true payload were +25 % (outside what the estimate's bound
    admits): the estimate's hypothesis fails, "HYPOTHESIS FAILED"; the log with one sample of
    e_xy raised above the envelope: not "holds", its margin negative at that sample."""
    s, log, ap = runs["+20 %"]
    bad = dict(log)
    for key in ("payload_mass_true", "payload_mass_true_at"):
        bad[key] = np.asarray(log[key], dtype=float) * 1.25 / 1.2
    r = check_adaptive_a_priori_on_run(ap, s, bad)
    assert not r["hypotheses"]["the estimate within its bound of the true mass"]["holds"]
    assert not r["hypotheses_hold"]
    lines = adaptive_a_priori_for_log(bad, s)
    assert lines[-1].startswith("  certificate (a priori): HYPOTHESIS FAILED")
    raised = dict(log)
    eps = np.array(log["eps"], dtype=float)
    k = 500
    eps[k, :2] = [1.1 * ap.envelope[k], 0.0]
    raised["eps"] = eps
    r = check_adaptive_a_priori_on_run(ap, s, raised)
    assert not r["holds"] and r["margin"] < 0 and r["margin_t"] == pytest.approx(log["t"][k])


def test_certify_prints_the_adaptive_certificate_without_simulating(tmp_path, capsys, monkeypatch):
    """`mami-drake certify --scenario` on an adaptive scenario: the adaptive tier from the scenario
    alone (the simulator raises here), with the derived estimate bound and the samples-only note;
    an adaptive scenario it does not cover (the end-point regression): one line, exit 2."""
    import mami_drake.run as run
    import mami_drake.simulation as simulation
    from mami_drake.cli import main

    def no_run(*a, **k):
        raise AssertionError("certify simulated")

    monkeypatch.setattr(simulation, "simulate", no_run)
    monkeypatch.setattr(run, "simulate", no_run)
    path = tmp_path / "adaptive.yaml"
    path.write_text(dump_scenario(_scenario(0.2, (0.0, 0.0, 0.0)).replace(motion={"duration": 0.3})))
    assert main(["certify", "--scenario", str(path)]) == 0
    out = capsys.readouterr().out
    assert out.startswith("certificate (a priori: from the scenario alone, before any run; adaptive")
    assert "the estimate: |m_hat - m| <=" in out and "the motion between samples is not bounded" in out
    other = _scenario(0.2, (0.0, 0.0, 0.0)).replace(motion={"duration": 0.3}).with_law(
        Adaptive(estimator=EstimatorSettings(regression="endpoint")))
    path.write_text(dump_scenario(other))
    assert main(["certify", "--scenario", str(path)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "end-point" in err[0]


@pytest.mark.parametrize("lam", [5.0, 10.0, 50.0])
def test_the_intra_hold_remainder_bound_covers_the_exact_remainder(lam):
    """|rho_k| <= |m1| sup|w'| + c2 sup|w''| per row (the linear part of w over the hold exactly,
    the rest by w''), against rho_k integrated for random cubic inputs over one hold; and it is
    tighter than the spread's rho_e h sup|w'| for a linear input (3x at lambda h = 0.01: the
    kernel's first moment, h^3 / 12 against h^3 / 4)."""
    from mami_drake.verification.adaptive_a_priori import _component_channel
    from mami_drake.verification.channel import expm_channel

    h = 1e-3
    ch = _component_channel(lam, h, 2)
    nodes, weights = np.polynomial.legendre.leggauss(200)
    s = 0.5 * h * (nodes + 1.0)
    K = np.array([expm_channel(lam, h - si)[:, 1] - expm_channel(lam, h / 2.0)[:, 1] for si in s])
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(200):
        c = rng.normal(size=4) * np.array([1.0, 1e2, 1e4, 1e6])  # w = sum c_i (s - h/2)^i
        x = s - h / 2.0
        w = c[0] + c[1] * x + c[2] * x**2 + c[3] * x**3
        wbar = 0.5 * weights @ w  # the hold mean
        rho = 0.5 * h * weights @ (K * (w - wbar)[:, None])
        d1 = np.abs(c[1] + 2 * c[2] * x + 3 * c[3] * x**2).max()
        d2 = np.abs(2 * c[2] + 6 * c[3] * x).max()
        bound = ch["m1"] * d1 + ch["c2"] * d2
        assert np.all(np.abs(rho) <= bound * (1 + 1e-9) + 1e-30)
        worst = max(worst, float(np.max(np.abs(rho) / bound)))
    assert worst > 0.5  # attained to within a factor of 2 (a linear w attains the first part)
    # The spread form charges rho_(e,v) x h sup|w'|: 2.5-3x the first moment's at these lambdas.
    assert ch["m1"][0] * 2.5 < ch["rho_e"] * h and ch["m1"][1] * 2.5 < ch["rho_v"] * h
