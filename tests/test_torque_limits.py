"""Actuator torque limits: a saturation at the plant's input, reported in the metrics, with
anti-windup in the estimator and Theorem 1's check voided where the plant got less torque."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mami_drake.cli import main
from mami_drake.mechanisms import load_mechanism
from mami_drake.simulation import Scenario, build_diagram, simulate


def test_defaults_come_from_the_mechanism():
    assert load_mechanism("parallel").default_torque_limits == (250.0, 8.0)
    # A model file without <effort> limits: unlimited.
    assert load_mechanism("serial").default_torque_limits == (math.inf, math.inf)
    limits = Scenario().torque_limits(load_mechanism("parallel"))
    np.testing.assert_array_equal(limits, [250.0] * 3 + [8.0] * 3)
    limits = Scenario(torque_limit_micro=math.inf).torque_limits(load_mechanism("parallel"))
    np.testing.assert_array_equal(limits, [250.0] * 3 + [math.inf] * 3)


def test_the_paper_run_never_reaches_the_default_limits():
    r = simulate(Scenario(plant="exact"))
    assert r.metrics["time_in_saturation_s"] == 0.0
    assert not r.log["saturated"].any()
    # the margin the defaults were sized with: the paper's peaks are about half the limits
    peak = np.max(np.abs(r.log["torque"]), axis=0)
    assert np.all(peak < 0.6 * r.log["torque_limit"]), peak


def test_minimum_torque_law_saturates_its_micro_joints_and_voids_theorem_1():
    from mami_drake.analysis import check_lyapunov_log

    s = Scenario(controller="minimum_torque", duration=0.3)
    r = simulate(s)
    assert r.metrics["time_in_saturation_micro_s"] > 0.1
    assert r.metrics["time_in_saturation_macro_s"] == 0.0
    check = check_lyapunov_log(r.log, s.gains)
    assert not check.assumptions_hold and check.verdict.startswith("void (saturated from t = ")
    first = r.log["t"][np.argmax(r.log["saturated"])]
    assert check.saturated_from == first


@pytest.mark.parametrize("backend", ["compiled", "python", "reference"])
def test_estimator_regresses_on_the_applied_torque(backend):
    """Anti-windup: with the macro joints saturated for a third of the run, the estimate still
    converges to the true payload (36 kg): it is fitted to the torque the plant received."""
    s = Scenario(controller="adaptive", plant="exact", torque_limit_macro=100.0, duration=0.5,
                 controller_backend=backend)
    r = simulate(s)
    assert r.metrics["time_in_saturation_macro_s"] > 0.2
    true = float(r.log["payload_mass_true"])
    # 0.5 %: the estimator's convergence criterion (analysis.ESTIMATE_TOLERANCE)
    assert abs(r.log["m_hat"][-1] - true) / true < 5e-3


def test_the_saturation_sits_between_controller_and_plant():
    names = {s.get_name() for s in build_diagram(Scenario()).diagram.GetSystems()}
    assert "torque_limits" in names
    unlimited = Scenario(torque_limit_macro=math.inf, torque_limit_micro=math.inf)
    assert "torque_limits" not in {s.get_name() for s in build_diagram(unlimited).diagram.GetSystems()}


def test_a_limit_changes_the_motion_it_binds():
    base = Scenario(plant="exact", duration=0.2)
    free = simulate(base).log
    tight = simulate(base.replace(torque_limit_macro=60.0)).log
    assert np.max(np.abs(free["phi"] - tight["phi"])) > 1e-4


@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, True, "10"])
def test_bad_limits_are_refused(value):
    with pytest.raises(ValueError, match="torque_limit_macro must be a positive number"):
        Scenario(torque_limit_macro=value)


def test_cli_limit_options(tmp_path, capsys):
    assert main(["simulate", "--torque-limit-micro", "0", "--duration", "0.01", "--out", str(tmp_path)]) == 2
    assert "torque_limit_micro must be a positive number" in capsys.readouterr().err
    rc = main(["simulate", "--controller", "minimum_torque", "--duration", "0.2", "--out", str(tmp_path / "r")])
    assert rc == 0 and "torque saturated for" in capsys.readouterr().out
