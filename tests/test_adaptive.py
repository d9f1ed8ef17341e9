"""The adaptive controller (docs/adaptive.md): estimate, targets, broken assumptions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mami_drake.analysis import check_estimate_log, check_lyapunov_log
from mami_drake.control.estimation import EstimatorSettings, PayloadEstimator
from mami_drake.control.laws import Adaptive
from mami_drake.mechanisms import load_mechanism
from mami_drake.simulation import Scenario, simulate

BASE = Scenario(control={"law": "adaptive"}, plant={"kind": "exact"}, motion={"duration": 1.0})


@pytest.fixture(scope="module")
def runs():
    """The paper's 2 s run at the set's edges (the issue's targets are for it), and +10 %."""
    out = {0.1: simulate(BASE.replace(payload={"error": 0.1}, motion={"duration": 0.3}))}
    for pe in (0.2, -0.2):
        out[pe] = simulate(BASE.replace(payload={"error": pe}, motion={"duration": 2.0}))
        out["Ts", pe] = simulate(BASE.with_law("stabilizing").replace(payload={"error": pe}, motion={"duration": 2.0}))
    return out


def _first_hold_transient(s: Scenario, m_true: float, m_nominal: float) -> float:
    """docs/adaptive.md §3: the first hold, before any data, misses the plate's initial
    acceleration sqrt(2) A (2 pi f)^2 by |m - m~| / m; the velocity error it leaves decays as
    v0 t exp(-lambda t), whose peak is v0 / (lambda e) (lambda = 10: the e channel)."""
    a0 = math.sqrt(2.0) * s.motion.amplitude * (2 * math.pi * s.motion.frequency) ** 2
    v0 = abs(m_true - m_nominal) / m_true * a0 * s.control.period
    return v0 / (10.0 * math.e)


@pytest.mark.parametrize("pe", [0.2, -0.2, 0.1])
def test_estimate_converges_within_a_few_periods(runs, pe):
    r = runs[pe]
    c = check_estimate_log(r.log, relative_uncertainty=0.2)
    assert c["relative_error"] <= 5e-3  # within 0.5 % by t = 0.1 s (the target)
    assert c["converged_within_0.5%_from"] <= 2e-3  # measured: from the second sample
    assert c["interval_holds"] and c["true_mass_in_declared_set"]
    # The estimate never leaves the declared set [24, 36] kg (+-20 % are its edges).
    assert np.all((r.log["m_hat"] >= 24.0) & (r.log["m_hat"] <= 36.0))


@pytest.mark.parametrize("pe", [0.2, -0.2])
def test_tracking_is_the_first_hold_transient_and_no_chattering(runs, pe):
    r, ts = runs[pe], runs["Ts", pe]
    e = np.linalg.norm(r.log["e"][:, :2], axis=1)
    bound = _first_hold_transient(r.scenario, float(r.log["payload_mass_true"]), 30.0)
    assert e.max() <= bound  # measured 8.4 um (+20 %) and 10.7 um (-20 %) against 12.8 / 19.3 um
    assert e.max() < ts.metrics["peak_position_error"] / 100  # T^s alone: ~2.7 mm
    # No chattering: the torque's total variation within 1.5x T^s alone's (measured 1.27x),
    # the peak torque within 3 % (measured -0.5 % / 0.0 %).
    assert r.metrics["torque_total_variation"] <= 1.5 * ts.metrics["torque_total_variation"]
    assert abs(r.metrics["peak_torque_norm"] / ts.metrics["peak_torque_norm"] - 1.0) <= 0.03
    assert r.metrics["peak_small_joint_excursion"] < 1e-3  # rad: near nominal


@pytest.mark.parametrize("pe", [0.2, -0.2])
def test_theorem1_checks_hold_on_adaptive_runs(runs, pe):
    c = check_lyapunov_log(runs[pe].log, BASE.gains)  # V bound (Eq. 94) and Corollary 1's envelope
    assert c.holds and c.eps_envelope_holds


def test_exact_model_reaches_the_compensated_hold_floor():
    r = simulate(BASE.replace(payload={"error": 0.0}))
    assert r.metrics["peak_position_error"] <= 2e-6  # the hold floor, compensated (0.25 um)


def test_a_mass_outside_the_declared_set_is_projected_and_flagged():
    r = simulate(BASE.replace(payload={"error": 0.35}))
    c = check_estimate_log(r.log, relative_uncertainty=0.2)
    assert np.max(r.log["m_hat"]) <= 36.0 * (1 + 1e-12)  # projected onto m~ (1 + r)
    assert not c["true_mass_in_declared_set"] and not c["interval_holds"]
    # It does not diverge: the model at the set's edge is 11 % light; T^s alone at 20 %
    # tracks to ~3 mm.
    assert r.metrics["peak_position_error"] < 5e-3


def test_identical_logs_for_identical_inputs():
    s = BASE.replace(motion={"duration": 0.2}, payload={"error": -0.15})
    a, b = simulate(s).log, simulate(s).log
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_estimator_settings_and_inputs_are_checked():
    with pytest.raises(ValueError, match="forgetting_time"):
        EstimatorSettings(forgetting_time=0.0)
    with pytest.raises(ValueError, match="relative_mass_uncertainty"):
        Adaptive(relative_mass_uncertainty=1.0)
    with pytest.raises(ValueError, match="period"):
        PayloadEstimator(model=load_mechanism("parallel"), period=-1.0, relative_mass_uncertainty=0.2)


def test_the_adaptive_law_runs_on_the_serial_type():
    r = simulate(BASE.replace(motion={"duration": 0.3}, mechanism="serial"))
    c = check_estimate_log(r.log, relative_uncertainty=0.2)
    assert c["relative_error"] <= 5e-3  # the same estimator, through the mechanism interface
    assert r.metrics["peak_position_error"] < 1e-3


def test_the_change_test_has_a_switch():
    # change_detection=False: the change test never fires (an infinite threshold), so after a
    # 20 % payload step the estimate only forgets (time constant 1 s) instead of restarting
    # from the newest sample (which the exact plant's residual makes it do within a few ms).
    from mami_drake.control.estimation import change_test

    off = EstimatorSettings(change_detection=False)
    assert change_test(off, 1e-3, 6)[1] == math.inf
    assert math.isfinite(change_test(EstimatorSettings(), 1e-3, 6)[1])
    with pytest.raises(ValueError, match="change_detection"):
        EstimatorSettings(change_detection="no")
    base = Scenario(plant={"kind": "exact"}, payload={"error": 0.0, "step_time": 0.1, "step": 0.2},
                    motion={"duration": 0.2})
    on_log = simulate(base.with_law(Adaptive())).log
    off_log = simulate(base.with_law(Adaptive(estimator=off))).log
    truth = on_log["payload_mass_true_at"][-1]
    err_on, err_off = abs(on_log["m_hat"][-1] - truth), abs(off_log["m_hat"][-1] - truth)
    # after 0.1 s of forgetting at 1 s only ~10 % of the 6 kg step is learnt; the restart learns it
    assert err_on < 0.1 * err_off, (err_on, err_off)
    np.testing.assert_array_equal(on_log["m_hat"][on_log["t"] < 0.1], off_log["m_hat"][off_log["t"] < 0.1])
