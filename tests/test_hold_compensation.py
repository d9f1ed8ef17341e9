"""The sampled controller (control_period) and hold compensation (docs/hold_compensation.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mami_drake.cli import main
from mami_drake.simulation import Scenario, simulate

EXACT_MODEL = Scenario(control={"law": "stabilizing"}, payload={"error": 0.0}, plant={"kind": "exact"},
                       motion={"duration": 1.0})


def _v_max(s: Scenario) -> float:
    """max ||(x_d_dot, y_d_dot)|| of Eqs. 117-118: sqrt(2) A 2 pi f."""
    return math.sqrt(2.0) * s.motion.amplitude * 2 * math.pi * s.motion.frequency


@pytest.fixture(scope="module")
def exact_floors():
    return {hc: simulate(EXACT_MODEL.replace(control={"hold_compensation": hc})) for hc in (False, True)}


def test_the_hold_floor_is_the_half_period_delay(exact_floors):
    r = exact_floors[False]
    s = r.scenario
    # docs/hold_compensation.md §1: ~ h A (2 pi f)^3 / (2 lambda^2) = 23 um for the paper's
    # motion (the estimate leaves out G~'s terms and the e_bar channel); measured 30 um. The
    # factor-2 band is the estimate's, not a fit.
    estimate = s.control.period * s.motion.amplitude * (2 * math.pi * s.motion.frequency) ** 3 / (2 * 10.0**2)
    assert 0.5 * estimate < r.metrics["peak_position_error"] < 2.0 * estimate


def test_compensation_cuts_the_exact_plant_floor_below_2_um(exact_floors):
    plain, compensated = (exact_floors[hc].metrics["peak_position_error"] for hc in (False, True))
    assert compensated <= 2e-6  # the target (measured 0.26 um)
    assert compensated < plain / 50.0  # first order in h -> second order (measured 117x)


def test_compensated_floor_is_second_order_in_the_period():
    errors = [
        simulate(EXACT_MODEL.replace(control={"period": h, "hold_compensation": True})).metrics[
            "peak_position_error"
        ]
        for h in (2e-3, 1e-3)
    ]
    # Halving h divides an O(h^2) floor by ~4 (an O(h) one by 2).
    assert 3.0 < errors[0] / errors[1] < 5.0, errors


def test_sap_under_a_held_torque_converges_first_order_in_its_step():
    runs = {
        h: simulate(Scenario(control={"law": "stabilizing", "hold_compensation": True}, payload={"error": 0.0},
                             plant={"time_step": h}, motion={"duration": 1.0}))
        for h in (1e-4, 5e-5)
    }
    errors = {h: r.metrics["peak_position_error"] for h, r in runs.items()}
    # First order: halving SAP's step halves the floor (measured 2.1x over the 2 s run).
    assert 1.6 < errors[1e-4] / errors[5e-5] < 2.6, errors
    for h, e in errors.items():
        # Between samples SAP's step bias accumulates without feedback: measured ~0.8 h v_max,
        # above the h v_max / 2 of a controller at every step, within h v_max.
        assert e <= h * _v_max(runs[h].scenario), (h, e)
    # One sample per control period in the log, not one per plant step.
    r = runs[1e-4]
    assert len(r.log["t"]) == round(r.scenario.motion.duration / r.scenario.control.period) + 1


def test_sap_samples_the_state_of_the_control_instant():
    """Drake steps the SAP plant before the hold's update at the same instant, so the hold
    samples one plant step early: the controller is evaluated once per period, at x(t_k)."""
    from mami_drake.control import sampled

    calls = []
    real_update = sampled.SampledMamiController._update
    real_init = sampled.SampledMamiController._initialize

    def counting(real):
        def wrapped(self, context, state):
            calls.append((context.get_time(), np.asarray(self.state_input.Eval(context)).copy()))
            return real(self, context, state)

        return wrapped

    sampled.SampledMamiController._update = counting(real_update)
    sampled.SampledMamiController._initialize = counting(real_init)
    try:
        r = simulate(Scenario(plant={"time_step": 5e-4}, motion={"duration": 0.003}, control={"law": "stabilizing"}))
    finally:
        sampled.SampledMamiController._update = real_update
        sampled.SampledMamiController._initialize = real_init
    # Once per period, and once at initialization (the held value over [0, t_1 - h)); the
    # last instant's update is not run (the run ends there).
    assert len(calls) == len(r.log["t"])
    nq = r.log["q"].shape[1]
    for (_, x), q in zip(calls, r.log["q"], strict=False):
        np.testing.assert_array_equal(x[:nq], q)  # the logged state of the control instant


def test_the_hold_is_a_hold():
    r = simulate(Scenario(plant={"time_step": 1e-4}, motion={"duration": 0.05}))
    # The logged torque is the controller's at each 1 ms sample; the plant's state is
    # logged at the same instants.
    assert np.all(np.diff(r.log["t"]) == pytest.approx(1e-3, abs=1e-12))


def test_control_period_must_be_whole_plant_steps():
    with pytest.raises(ValueError, match="whole number of SAP plant steps"):
        Scenario(plant={"time_step": 3e-4}, control={"period": 1e-3})
    with pytest.raises(ValueError, match="control.period must be a positive finite number"):
        Scenario(control={"period": 0.0})
    Scenario(plant={"kind": "exact", "time_step": 3e-4}, control={"period": 1e-3})  # the exact plant has no step


def test_cli_control_period_and_bad_values(tmp_path, capsys):
    assert main(["simulate", "--time-step", "1e-4", "--control-period", "1e-3", "--duration", "0.02",
                 "--out", str(tmp_path / "o")]) == 0
    capsys.readouterr()
    assert main(["simulate", "--control-period", "7e-4", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "whole number of SAP plant steps" in err


def test_compensated_runs_are_reproducible():
    s = EXACT_MODEL.with_law("robust").replace(control={"hold_compensation": True}, motion={"duration": 0.1},
                                               payload={"error": 0.2})
    a, b = simulate(s).log, simulate(s).log
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
