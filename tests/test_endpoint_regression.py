"""The payload estimator's "endpoint" regression (docs/adaptive.md section 6): on the end-point
loop's link angles, which see the macro gears' deflection the encoders miss."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from mami_drake.control.estimation import N_EB, EstimatorSettings, PayloadEstimator, estimator_endpoint_slot
from mami_drake.control.laws import Adaptive
from mami_drake.control.sampled import resolve_regression
from mami_drake.mechanisms import load_mechanism


def test_the_regression_setting_is_checked_and_auto_resolves_where_it_is_wired():
    with pytest.raises(ValueError, match="regression must be one of"):
        EstimatorSettings(regression="plate")
    with pytest.raises(ValueError, match="endpoint_filter"):
        EstimatorSettings(endpoint_filter=0.0)
    assert Adaptive().estimator.regression == "encoders"  # the default: (b)'s plate error (docs/adaptive.md)
    law = Adaptive(estimator=EstimatorSettings(regression="auto"))
    assert resolve_regression(law, endpoint=True).estimator.regression == "endpoint"
    assert resolve_regression(law, endpoint=False).estimator.regression == "encoders"
    assert law.estimator.regression == "auto"  # a copy: the scenario's settings are not changed
    fixed = Adaptive()
    assert resolve_regression(fixed, endpoint=True) is fixed
    model = load_mechanism("parallel")
    # The standalone estimator has no end-point loop to read: "auto" is the encoders' there.
    assert not PayloadEstimator(model=model, period=1e-3, relative_mass_uncertainty=0.2,
                                settings=EstimatorSettings(regression="auto")).endpoint


def _samples(model, m_true, count, *, h=1e-3):
    """Exact end-point samples (a, torque, phi, phidot) along a smooth motion of every joint:
    torque = I*(m) a + N(m), with I*(m) = I~ + (m - m~) I_m (the model is affine in m)."""
    dm = m_true - model.payload_mass
    phi0 = np.asarray(model.phi0, dtype=float)
    out = []
    for k in range(count):
        t = k * h
        w = 2 * np.pi * np.array([0.5, 0.7, 0.6, 1.1, 0.9, 1.3])
        amp = np.array([0.05, 0.04, 0.05, 0.02, 0.02, 0.02])
        phi = phi0 + amp * np.sin(w * t)
        phidot = amp * w * np.cos(w * t)
        a = -amp * w * w * np.sin(w * t) + 0.3 * amp * w * w  # never all zero: excited from the start
        step = model.step(phi, phidot)
        I_m, N_m = model.payload_sensitivity(step)
        torque = (step.inertia + dm * I_m) @ a + step.bias + dm * N_m
        out.append(np.concatenate([a, torque, phi, phidot, [1.0]]))
    return out


def test_exact_samples_give_the_mass_whatever_the_filter_and_an_invalid_sample_leaves_it():
    """The low-pass runs on both sides of the weighted equation y = dm phi: on exact data the fit
    is the true mass to rounding (1e-9 relative, a bound far above rounding and far below any
    modelling error), at any corner; a sample the loop flags invalid leaves the estimate as it was."""
    model = load_mechanism("parallel")
    m_true = 1.1 * model.payload_mass  # inside the declared set: the projection does not help
    samples = _samples(model, m_true, 300)
    home = model.step(np.asarray(model.phi0, dtype=float), np.zeros(model.n_phi))
    state = np.concatenate([home.q, np.zeros(model.num_velocities)])  # only warm-starts the closure
    for corner in (2.0, 10.0):
        # This small synthetic motion's filtered regressor energy stays under the default
        # excitation gate (S ~ 4e-3 after 0.3 s at 2 Hz, against 1e-2): the gate is not under test.
        settings = EstimatorSettings(regression="endpoint", endpoint_filter=corner, min_excitation=1e-6)
        est = PayloadEstimator(model=model, period=1e-3, relative_mass_uncertainty=0.2, settings=settings)
        assert est.endpoint and est.memory_size == 6 + 3 * model.n_phi + 8 * model.n_phi + 1 + N_EB
        mem = np.zeros(est.memory_size)
        slot = estimator_endpoint_slot(model.n_phi)
        for x in samples:
            mem[slot] = x
            mem, (m_hat, radius) = est.sample(mem, state)
        assert abs(m_hat - m_true) / m_true < 1e-9, (corner, m_hat)
        assert radius < 0.01 * model.payload_mass
        held = samples[-1].copy()
        held[-1] = 0.0  # the loop's flag: not a clean sample (a dropout)
        held[model.n_phi : 2 * model.n_phi] += 1e3  # whatever it holds is not read
        mem[slot] = held
        _, (m_after, _) = est.sample(mem, state)
        assert m_after == m_hat


@pytest.fixture(scope="module")
def compliant_runs():
    """(b) of the micro-stage study (compliant exact plant, the strain-wave actuation file, the
    1 Hz centring and the 50 Hz micro loop on the 1 um sensor) at +10 % payload error for 0.3 s:
    the true 33 kg lies inside the declared [24, 36] kg, so the projection cannot make the estimate
    right. With "auto" ("endpoint" in this wiring, the shipped (b)'s) and with the estimator's own
    default, the encoders' regression."""
    from mami_drake.studies.microstage import run_case, study_cases

    (case,) = [c for c in study_cases(duration=0.3, payload_errors=(0.1,), paper_laws=False)
               if c.name.startswith("macro_micro")]
    law = case.scenario.control.law
    assert law.estimator.regression == "endpoint"  # the shipped (b)'s
    auto = dataclasses.replace(law, estimator=dataclasses.replace(law.estimator, regression="auto"))
    auto_case = dataclasses.replace(case, scenario=case.scenario.replace(control={"law": auto}))
    enc = dataclasses.replace(law, estimator=dataclasses.replace(law.estimator, regression="encoders"))
    enc_case = dataclasses.replace(case, scenario=case.scenario.replace(control={"law": enc}))
    m_true = 1.1 * float(case.scenario.models()[0].payload_mass)
    return {"auto": run_case(auto_case), "encoders": run_case(enc_case), "m_true": m_true}


def test_on_the_compliant_plant_the_endpoint_regression_finds_the_payload(compliant_runs):
    """The estimate at the run's end (0.3 s) within 0.5 % of the true 33 kg. Measured 0.01 %; over
    0.1-2 s every 2 s run of docs/adaptive.md section 6 stays within 0.11 %, so 0.5 % is margin for
    rounding, not for a drift. The requirement is 2 % by the 2 s run's end, so 0.5 % at 0.3 s is
    the stricter check. The encoders' regression on the same run is more than 10 % off: it ends
    at the set's edge, 24 kg, 27 % off (the deflection it cannot see), so the check can fail."""
    m_true = compliant_runs["m_true"]
    m_hat = compliant_runs["auto"].metrics["m_hat_final"]
    assert abs(m_hat - m_true) / m_true < 5e-3, m_hat
    m_enc = compliant_runs["encoders"].metrics["m_hat_final"]
    assert abs(m_enc - m_true) / m_true > 0.1, m_enc
    # The plate still meets (b)'s 2 um after 0.2 s (the issue's target, not loosened).
    assert compliant_runs["auto"].metrics["peak_position_error_after_settle"] <= 2e-6


def test_the_endpoint_regression_unwired_is_refused_naming_its_port():
    """'endpoint' on a sampled controller whose endpoint_regression input is not connected: the
    first sample refuses it, naming the port (silently the estimate would never move)."""
    from mami_drake.control.sampled import SampledMamiController

    model = load_mechanism("parallel")
    law = Adaptive(estimator=EstimatorSettings(regression="endpoint"))
    controller = SampledMamiController(settings=law, model=model, period=1e-3, applied_torque_input=True)
    assert controller.endpoint_regression_input is not None
    home = model.step(np.asarray(model.phi0, dtype=float), np.zeros(model.n_phi))
    context = controller.CreateDefaultContext()
    controller.state_input.FixValue(context, np.concatenate([home.q, np.zeros(model.num_velocities)]))
    controller.desired_input.FixValue(context, np.concatenate([model.home_pose, np.zeros(2 * model.task_dim)]))
    controller.applied_torque_input.FixValue(context, np.zeros(model.n_phi))
    with pytest.raises(ValueError, match="endpoint_regression"):
        controller.CalcForcedDiscreteVariableUpdate(context, context.get_discrete_state().Clone())
    # Without the end-point loop's torque, "auto" is the encoders' regression and declares no such input.
    auto = Adaptive(estimator=EstimatorSettings(regression="auto"))
    assert SampledMamiController(settings=auto, model=model, period=1e-3).endpoint_regression_input is None


@pytest.mark.parametrize("noise", ["reading", "torque"])
def test_the_batch_radius_measures_how_the_residual_averages_out(noise):
    """The "endpoint" regression's radius, "batch" against "filter" (EstimatorSettings.radius_noise),
    on 4 s of the synthetic motion with one kind of noise:

    - "reading": white noise on the reconstructed angles (1 urad), so the acceleration carries it
      differenced twice, as the end-point reading's noise is: its spectrum vanishes at zero
      frequency and it averages out of the fit far faster than white noise. "filter" takes it as
      white before the low-pass and overstates the radius (measured 6x); "batch" sees it;
    - "torque": white noise on the torque (0.2 N m), white before the low-pass, where "filter"'s
      model is right: the two radii agree within the batch means' own scatter (20 blocks: the
      variance to about +-30 %, the radius to +-16 % at one sigma; 0.6-1.4 is over two sigma
      either side, with the blocks' 6 % bias at 0.2 s).

    Either way the 3-sigma radius covers the estimate's error."""
    model = load_mechanism("parallel")
    n = model.n_phi
    m_true = 1.1 * model.payload_mass
    count = 4000
    rng = np.random.default_rng(7)
    samples = _samples(model, m_true, count)
    if noise == "reading":
        w = rng.normal(0.0, 1e-6, (count + 2, n))
        for k, x in enumerate(samples):
            x[:n] += (w[k + 2] - 2.0 * w[k + 1] + w[k]) / 1e-6  # the second difference over h = 1 ms
    else:
        for x in samples:
            x[n : 2 * n] += rng.normal(0.0, 0.2, n)
    home = model.step(np.asarray(model.phi0, dtype=float), np.zeros(n))
    state = np.concatenate([home.q, np.zeros(model.num_velocities)])
    radius, error = {}, {}
    for kind in ("batch", "filter"):
        settings = EstimatorSettings(regression="endpoint", min_excitation=1e-6, radius_noise=kind)
        est = PayloadEstimator(model=model, period=1e-3, relative_mass_uncertainty=0.2, settings=settings)
        mem = np.zeros(est.memory_size)
        slot = estimator_endpoint_slot(n)
        for x in samples:
            mem[slot] = x
            mem, (m_hat, radius[kind]) = est.sample(mem, state)
        error[kind] = abs(m_hat - m_true)
        assert error[kind] <= radius[kind], (kind, error[kind], radius[kind])
    assert error["batch"] == error["filter"]  # the radius model does not touch the estimate
    if noise == "reading":
        assert radius["batch"] < radius["filter"] / 3.0, radius
    else:
        assert 0.6 < radius["batch"] / radius["filter"] < 1.4, radius


def test_radius_settings_refused():
    with pytest.raises(ValueError, match="radius_noise"):
        EstimatorSettings(radius_noise="white")
    with pytest.raises(ValueError, match="radius_min_blocks"):
        EstimatorSettings(radius_min_blocks=1)
    with pytest.raises(ValueError, match="radius_block"):
        EstimatorSettings(radius_block=0.0)
    model = load_mechanism("parallel")
    with pytest.raises(ValueError, match="whole number of control periods"):
        PayloadEstimator(model=model, period=1e-3, relative_mass_uncertainty=0.2,
                         settings=EstimatorSettings(regression="endpoint", radius_block=0.0105))


@pytest.mark.slow
def test_on_the_compliant_plant_the_batch_radius_leaves_the_declared_set_and_covers_the_truth():
    """The shipped (b) at +10 % (true 33 kg, inside the declared [24, 36]) for 0.8 s: from the
    third closed 0.2 s block (0.6 s) the radius is the batch means' (docs/adaptive.md section 6):
    measured 1.25 kg at the switch and 0.12 kg at 0.8 s, against the declared 6 kg; the check asks
    under a quarter of it. The interval m_hat +- radius holds the truth at every sample from 0.6 s
    on (the estimate is within 7 g of it): the statistical claim the robust term rests on, on this
    run. With "filter" the same run's radius is 1.04 kg at 0.8 s; the check asks "batch" under half
    of that (measured 0.12)."""
    from mami_drake.run import simulate
    from mami_drake.studies.microstage import macro_micro_scenario

    base = macro_micro_scenario("parallel").replace(payload={"error": 0.1}, motion={"duration": 0.8})
    law = base.control.law
    assert law.estimator.regression == "endpoint" and law.estimator.radius_noise == "batch"  # the shipped (b)'s
    declared = 0.2 * float(base.models()[0].payload_mass)
    m_true = 1.1 * float(base.models()[0].payload_mass)
    r = simulate(base)
    t, m_hat, radius = r.log["t"], r.log["m_hat"], r.log["radius"]
    late = t >= 0.6 - 1e-9
    assert radius[late].max() < 0.25 * declared, radius[late].max()
    assert np.all(np.abs(m_hat[late] - m_true) <= radius[late]), np.abs(m_hat[late] - m_true).max()
    filt = dataclasses.replace(law, estimator=dataclasses.replace(law.estimator, radius_noise="filter"))
    r_f = simulate(base.replace(control={"law": filt}))
    assert radius[-1] < 0.5 * r_f.log["radius"][-1], (radius[-1], r_f.log["radius"][-1])
