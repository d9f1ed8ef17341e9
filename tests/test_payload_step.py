"""A payload picked up or dropped mid-run: a parameter of the plant's Context on both plants."""

from __future__ import annotations

import numpy as np
import pytest

from mami_drake.cli import main
from mami_drake.simulation import Scenario, build_diagram, simulate


@pytest.mark.parametrize("plant", ["exact", "sap"])
def test_the_plant_changes_at_the_step_and_only_then(plant):
    base = Scenario(control={"law": "adaptive"}, plant={"kind": plant}, payload={"error": 0.0},
                    motion={"duration": 0.6})
    steady = simulate(base).log
    stepped = simulate(base.replace(payload={"step_time": 0.3, "step": 0.2})).log
    before = steady["t"] < 0.3 - 1e-9
    np.testing.assert_array_equal(stepped["phi"][before], steady["phi"][before])
    assert np.max(np.abs(stepped["phi"][~before] - steady["phi"][~before])) > 1e-6
    truth = stepped["payload_mass_true_at"]
    np.testing.assert_allclose(truth[before], 30.0)
    np.testing.assert_allclose(truth[~before], 36.0)


@pytest.mark.parametrize("plant", ["exact", "sap"])
def test_the_estimator_follows_a_picked_up_payload(plant):
    s = Scenario(control={"law": "adaptive"}, plant={"kind": plant}, payload={"error": 0.0, "step_time": 0.5,
                                                                              "step": 0.2}, motion={"duration": 1.0})
    log = simulate(s).log
    m_hat = log["m_hat"]
    k = np.searchsorted(log["t"], 0.5)
    assert abs(m_hat[k - 1] - 30.0) < 0.1  # before: the nominal (SAP's own bias ~0.1 %)
    if plant == "exact":
        # The change test restarts the regression at the step (its 1 s forgetting alone took
        # seconds); once re-excited (measured 34 ms) the estimate is the new mass within its
        # radius for good.
        after = log["t"] >= 0.5 + 0.05
        assert np.all(np.abs(m_hat[after] - 36.0) <= log["radius"][after])
        assert np.all(log["radius"][after] < 0.1 * 6.0)  # and the radius has shrunk back
    else:
        # On SAP this step stands too little out of the model's mismatch for the change test
        # (EstimatorSettings.change_sigmas): the 1 s forgetting follows it (exp(-t / 1 s) of
        # the old data).
        assert m_hat[-1] > 32.0 and np.all(np.diff(m_hat[k:]) > -1e-9)


def test_the_exact_plant_payload_is_a_context_parameter():
    built = build_diagram(Scenario(plant={"kind": "exact"}))
    plant = built.exact_plant
    ctx = plant.CreateDefaultContext()
    assert plant.GetPayloadMass(ctx) == built.plant_model.payload_mass
    plant.SetPayloadMass(ctx, 40.0)
    # the parameter moves the dynamics exactly as a plant built with a 40 kg plate: I* and N
    # are affine in the payload mass, so the two differ by rounding (1e-10 of the derivative)
    from mami_drake.mechanisms import load_mechanism
    from mami_drake.plants.exact import ReducedPlant

    ref = ReducedPlant(load_mechanism("parallel", payload_mass=40.0))
    ref_ctx = ref.CreateDefaultContext()
    phi, phidot = np.array([0.05, -0.03, 0.02, 0.01, -0.01, 0.005]), np.full(6, 0.3)
    xdot = {}
    for p, c in ((plant, ctx), (ref, ref_ctx)):
        p.SetPhiState(c, phi, phidot)
        p.get_actuation_input_port().FixValue(c, np.full(6, 10.0))
        xdot[p is ref] = p.EvalTimeDerivatives(c).CopyToVector()
    scale = np.max(np.abs(xdot[True]))
    np.testing.assert_allclose(xdot[False], xdot[True], rtol=0, atol=1e-10 * scale)
    plant.SetPayloadMass(ctx, built.plant_model.payload_mass)
    moved = plant.EvalTimeDerivatives(ctx).CopyToVector()
    assert np.max(np.abs(moved - xdot[False])) > 1e-3 * scale  # and 30 kg is another plant
    with pytest.raises(ValueError, match="payload mass must be a positive finite number"):
        plant.SetPayloadMass(ctx, float("nan"))


def test_compiled_and_python_exact_plants_agree_with_a_changed_payload():
    from mami_drake.plants.exact import ReducedPlant

    model = Scenario().models()[1]
    out = {}
    for compiled in (False, True):
        plant = ReducedPlant(model, compiled=compiled)
        ctx = plant.CreateDefaultContext()
        plant.SetPhiState(ctx, np.array([0.05, -0.03, 0.02, 0.01, -0.01, 0.005]), np.full(6, 0.3))
        plant.get_actuation_input_port().FixValue(ctx, np.full(6, 10.0))
        plant.SetPayloadMass(ctx, 45.0)
        out[compiled] = plant.EvalTimeDerivatives(ctx).CopyToVector()
    scale = np.max(np.abs(out[False]))
    assert np.max(np.abs(out[True] - out[False])) <= 1e-12 * scale  # rounding (tests/test_kernels.py)


@pytest.mark.parametrize(
    "changes, match",
    [
        (dict(payload={"step_time": 0.0}), "payload.step_time must be inside the run"),
        (dict(payload={"step_time": 5.0}), "payload.step_time must be inside the run"),
        (dict(payload={"step_time": float("nan")}), "payload.step_time must be inside the run"),
        (dict(payload={"step": 0.2}), "payload.step needs a payload.step_time"),
        (dict(payload={"step_time": 1.0, "step": -1.0}), "payload.step must be a finite number > -1"),
        (dict(payload={"step_time": 1.0, "step": float("inf")}), "payload.step must be a finite number > -1"),
    ],
)
def test_bad_steps_are_refused(changes, match):
    with pytest.raises(ValueError, match=match):
        Scenario(**changes)


def test_cli_payload_step(tmp_path, capsys):
    rc = main(["simulate", "--controller", "adaptive", "--plant", "exact", "--payload-error", "0",
               "--payload-step-time", "0.1", "--payload-step", "0.2", "--duration", "0.2", "--out", str(tmp_path)])
    assert rc == 0
    assert main(["simulate", "--payload-step", "0.2", "--duration", "0.2", "--out", str(tmp_path)]) == 2
    assert "payload.step needs a payload.step_time" in capsys.readouterr().err


@pytest.mark.parametrize("plant, time_step", [("exact", 1e-3), ("sap", 1e-3), ("sap", 1e-4)])
def test_the_change_test_does_not_fire_without_a_change(plant, time_step):
    """A restart replaces a second of data by one sample, or by the nominal 30 kg until the
    motion re-excites it: a jump of kilograms in one period. Without one, m_hat moves by
    grams per period (SAP at 0.1 ms is where 8 standard deviations once fired)."""
    log = simulate(Scenario(control={"law": "adaptive"}, plant={"kind": plant, "time_step": time_step},
                            payload={"error": 0.2})).log
    later = log["t"] >= 0.1
    assert np.max(np.abs(np.diff(log["m_hat"][later]))) < 0.1
    assert abs(log["m_hat"][-1] - 36.0) < 0.5  # and it ends near the truth (SAP's bias ~1 %)
