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
    # The parallel mechanism's defaults are sized at about twice what the paper's motion needs
    # (docs/simulation.md, "Faults"): its feedforward torque (trajectories.planned_torque), macro and micro groups.
    from mami_drake.trajectories import planned_torque

    mech = load_mechanism("parallel")
    _, t_ff = planned_torque(mech, Scenario().trajectory)
    peaks = np.max(np.abs(t_ff[:, :3])), np.max(np.abs(t_ff[:, 3:]))
    ratios = np.array(mech.default_torque_limits) / np.array(peaks)
    assert np.all((1.8 <= ratios) & (ratios <= 2.5)), (peaks, mech.default_torque_limits)
    # A model file without <effort> limits: unlimited.
    assert load_mechanism("serial").default_torque_limits == (math.inf, math.inf)
    limits = Scenario().torque_limits(load_mechanism("parallel"))
    np.testing.assert_array_equal(limits, [250.0] * 3 + [8.0] * 3)
    limits = Scenario(limits={"torque_micro": math.inf}).torque_limits(load_mechanism("parallel"))
    np.testing.assert_array_equal(limits, [250.0] * 3 + [math.inf] * 3)


def test_the_paper_run_never_reaches_the_default_limits():
    r = simulate(Scenario(plant={"kind": "exact"}))
    assert r.metrics["time_in_saturation_s"] == 0.0
    assert not r.log["saturated"].any()
    # the margin the defaults were sized with: the paper's peaks are about half the limits
    peak = np.max(np.abs(r.log["torque"]), axis=0)
    assert np.all(peak < 0.6 * r.log["torque_limit"]), peak


def test_minimum_torque_law_saturates_its_micro_joints_and_voids_theorem_1():
    from mami_drake.analysis import check_lyapunov_log

    s = Scenario(control={"law": "minimum_torque"}, motion={"duration": 0.3})
    r = simulate(s)
    assert r.metrics["time_in_saturation_micro_s"] > 0.1
    assert r.metrics["time_in_saturation_macro_s"] == 0.0
    check = check_lyapunov_log(r.log, s.gains)
    assert not check.assumptions_hold and check.verdict.startswith("void (saturated from t = ")
    first = r.log["t"][np.argmax(r.log["saturated"])]
    assert check.saturated_from == first


@pytest.mark.parametrize("backend", ["compiled", "python", "reference"])
def test_estimator_regresses_on_the_applied_torque(backend):
    """Anti-windup: 122 N m is above the plan's feedforward (119 N m) and below what the law
    commands at the start (126 N m), so the macro joints saturate for ~0.1 s; the estimate
    still converges to the true payload, being fitted to the torque the plant received."""
    s = Scenario(control={"law": "adaptive", "backend": backend}, plant={"kind": "exact"},
                 limits={"torque_macro": 122.0}, motion={"duration": 0.5})
    r = simulate(s)
    assert r.metrics["time_in_saturation_macro_s"] > 0.05
    true = float(r.log["payload_mass_true"])
    late = r.log["t"] > 0.1
    # On the exact plant the regression is exact to the hold's O(h^2) (3e-7 relative unsaturated,
    # docs/adaptive.md); fitting the commanded torque instead biases it by 2e-3 (measured).
    assert np.max(np.abs(r.log["m_hat"][late] - true)) / true < 1e-4


def test_the_saturation_sits_inside_the_sampled_controller():
    # The sampled controller clips its own actuation (make_controller; tests/test_controller_factory.py
    # shows the clipped torque reaching the plant), so no Saturation follows it; the reference
    # wiring keeps Drake's Saturation between controller and plant, absent when nothing is limited.
    def names(s):
        return {system.get_name() for system in build_diagram(s).diagram.GetSystems()}

    built = build_diagram(Scenario())
    assert "torque_limits" not in names(Scenario())
    np.testing.assert_array_equal(built.sampled_controller.torque_limits, built.torque_limits)
    assert np.all(np.isfinite(built.torque_limits))
    assert "torque_limits" in names(Scenario(control={"backend": "reference"}))
    unlimited = Scenario(control={"backend": "reference"}, limits={"torque_macro": math.inf, "torque_micro": math.inf})
    assert "torque_limits" not in names(unlimited)


def test_a_limit_changes_the_motion_it_binds():
    base = Scenario(plant={"kind": "exact"}, motion={"duration": 0.2})
    free = simulate(base).log
    tight = simulate(base.replace(limits={"torque_macro": 122.0})).log  # above the plan's 119 N m
    assert np.max(np.abs(free["phi"] - tight["phi"])) > 1e-4


@pytest.mark.parametrize("value", [0.0, -1.0, math.nan, True, "10"])
def test_bad_limits_are_refused(value):
    with pytest.raises(ValueError, match="limits.torque_macro must be a positive number"):
        Scenario(limits={"torque_macro": value})


def test_cli_limit_options(tmp_path, capsys):
    assert main(["simulate", "--torque-limit-micro", "0", "--duration", "0.01", "--out", str(tmp_path)]) == 2
    assert "limits.torque_micro must be a positive number" in capsys.readouterr().err
    rc = main(["simulate", "--controller", "minimum_torque", "--duration", "0.2", "--out", str(tmp_path / "r")])
    assert rc == 0 and "torque saturated for" in capsys.readouterr().out


def test_a_motion_the_actuators_cannot_follow_is_refused_up_front(tmp_path, capsys):
    from mami_drake.trajectories import InfeasibleMotion

    with pytest.raises(InfeasibleMotion, match=r"needs .* N m at leg1_large_joint \(limit 250 N m\)"):
        simulate(Scenario(motion={"frequency": 20.0, "duration": 0.2}))
    assert main(["simulate", "--frequency", "20", "--duration", "0.2", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "the planned motion needs" in err


def test_the_paper_motion_needs_half_the_default_limits():
    from mami_drake.trajectories import planned_torque

    s = Scenario()
    model = s.models()[0]
    _, torque = planned_torque(model, s.trajectory)
    peak = np.max(np.abs(torque), axis=0)
    # The feedforward peaks (119 N m macro, 3.4 N m micro) against the 250 / 8 N m defaults.
    assert np.all(peak < 0.5 * s.torque_limits(model)), peak


def test_a_run_longer_than_the_limit_is_refused_up_front(capsys):
    from mami_drake.simulation import MAX_DURATION

    with pytest.raises(ValueError, match="is longer than the limit"):
        Scenario(motion={"duration": 2 * MAX_DURATION})
    assert main(["simulate", "--duration", "1e9", "--time-step", "1", "--out", "x"]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1


def test_a_payload_outside_the_declared_set_is_said(tmp_path, capsys):
    out = tmp_path / "r"
    rc = main(["simulate", "--bounds", "interval", "--relative-uncertainty", "0.1", "--payload-error", "0.3",
               "--duration", "0.1", "--out", str(out)])
    assert rc == 0 and "outside the declared set" in capsys.readouterr().out
    import json

    m = json.loads((out / "metrics.json").read_text())
    assert m["payload_within_declared_set"] is False
    assert m["lyapunov_check"]["verdict"].startswith("void") and not m["lyapunov_check"]["assumptions_hold"]
    assert Scenario(control={"law": "robust"}).payload_within_declared_set is None  # oracle: no declared set


def test_the_exact_plant_refuses_a_joint_past_its_range(tmp_path, capsys):
    """A 5 cm, 0.1 rad initial error drives the adaptive law's small joints into their stops:
    SAP holds them there; the exact plant, which has none, stops the run naming the joint."""
    from mami_drake.plants.exact import JointLimitExceeded

    s = Scenario(control={"law": "adaptive"}, plant={"kind": "exact"}, motion={"initial_offset": (0.05, 0.0, 0.1),
                                                                               "duration": 0.5})
    with pytest.raises(JointLimitExceeded, match=r"small_joint reached .* outside its range \[-0.5, 0.5\] rad"):
        simulate(s)
    sap = simulate(s.replace(plant={"kind": "sap"}))
    assert sap.metrics["peak_small_joint_excursion"] <= 0.5 + 1e-3  # SAP's stop (its compliance)
    assert main(["simulate", "--controller", "adaptive", "--plant", "exact", "--initial-offset", "0.05,0,0.1",
                 "--duration", "0.5", "--out", str(tmp_path)]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
