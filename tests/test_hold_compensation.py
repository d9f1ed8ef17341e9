"""The sampled controller (control_period) and hold compensation (docs/hold_compensation.md)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mami_drake.cli import main
from mami_drake.simulation import Scenario, simulate

EXACT_MODEL = Scenario(controller="stabilizing", payload_error=0.0, plant="exact", duration=1.0)


def _v_max(s: Scenario) -> float:
    """max ||(x_d_dot, y_d_dot)|| of Eqs. 117-118: sqrt(2) A 2 pi f."""
    return math.sqrt(2.0) * s.amplitude * 2 * math.pi * s.frequency


@pytest.fixture(scope="module")
def exact_floors():
    return {hc: simulate(EXACT_MODEL.replace(hold_compensation=hc)) for hc in (False, True)}


def test_the_hold_floor_is_the_half_period_delay(exact_floors):
    r = exact_floors[False]
    s = r.scenario
    # docs/hold_compensation.md §1: ~ h A (2 pi f)^3 / (2 lambda^2) = 23 um for the paper's
    # motion (the estimate leaves out G~'s terms and the e_bar channel); measured 30 um. The
    # factor-2 band is the estimate's, not a fit.
    estimate = s.control_period * s.amplitude * (2 * math.pi * s.frequency) ** 3 / (2 * 10.0**2)
    assert 0.5 * estimate < r.metrics["peak_position_error"] < 2.0 * estimate


def test_compensation_cuts_the_exact_plant_floor_below_2_um(exact_floors):
    plain, compensated = (exact_floors[hc].metrics["peak_position_error"] for hc in (False, True))
    assert compensated <= 2e-6  # the target (measured 0.26 um)
    assert compensated < plain / 50.0  # first order in h -> second order (measured 117x)


def test_compensated_floor_is_second_order_in_the_period():
    errors = [
        simulate(EXACT_MODEL.replace(control_period=h, hold_compensation=True)).metrics[
            "peak_position_error"
        ]
        for h in (2e-3, 1e-3)
    ]
    # Halving h divides an O(h^2) floor by ~4 (an O(h) one by 2).
    assert 3.0 < errors[0] / errors[1] < 5.0, errors


def test_sap_at_a_tenth_of_the_period_stays_within_its_first_order_bound():
    s = Scenario(controller="stabilizing", payload_error=0.0, time_step=1e-4, duration=1.0)
    r = simulate(s)
    # SAP's semi-implicit step lags by about h v_max / 2 (33 um at 0.1 ms) whatever the
    # controller; with the 1 kHz hold the measured floor is 24.6 um.
    assert r.metrics["peak_position_error"] <= 0.5 * s.time_step * _v_max(s)
    # One sample per control period in the log, not one per plant step.
    assert len(r.log["t"]) == round(s.duration / s.control_period) + 1


def test_the_hold_is_a_hold():
    r = simulate(Scenario(time_step=1e-4, duration=0.05))
    # The logged torque is the controller's at each 1 ms sample; the plant's state is
    # logged at the same instants.
    assert np.all(np.diff(r.log["t"]) == pytest.approx(1e-3, abs=1e-12))


def test_control_period_must_be_whole_plant_steps():
    with pytest.raises(ValueError, match="whole number of SAP plant steps"):
        Scenario(time_step=3e-4, control_period=1e-3)
    with pytest.raises(ValueError, match="control_period must be a positive finite number"):
        Scenario(control_period=0.0)
    Scenario(plant="exact", time_step=3e-4, control_period=1e-3)  # the exact plant has no step


def test_cli_control_period_and_bad_values(tmp_path, capsys):
    assert main(["simulate", "--time-step", "1e-4", "--control-period", "1e-3", "--duration", "0.02",
                 "--out", str(tmp_path / "o")]) == 0
    capsys.readouterr()
    assert main(["simulate", "--control-period", "7e-4", "--out", str(tmp_path / "x")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "whole number of SAP plant steps" in err


def test_compensated_runs_are_reproducible():
    s = EXACT_MODEL.replace(hold_compensation=True, duration=0.1, payload_error=0.2, controller="robust")
    a, b = simulate(s).log, simulate(s).log
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
