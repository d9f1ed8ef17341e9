"""The velocity and payload observer (control/observer.py): on a one-joint mass, and closed loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mami_drake.cli import main
from mami_drake.control.laws import Adaptive
from mami_drake.control.observer import (
    ObserverSettings,
    observe,
    observer_constants,
    observer_memory_size,
    observer_torque_slot,
)
from mami_drake.control.sensors import Sensors
from mami_drake.simulation import Scenario, simulate

H = 1e-3
RES = 2**20
QUANTUM = 2 * math.pi / RES


def _one_joint(settings, dm_of_t, duration=2.0, m0=1.0):
    """A mass m0 + dm driven by 5 sin(2 pi t) N through a zero-order hold, read by a 2^20 encoder;
    rows (t, rate error of the observer, rate error of the first difference, dm_hat, sd of dm_hat)."""
    constants = observer_constants(settings, QUANTUM, 0.0, H, m0, 1)
    memory = np.zeros(observer_memory_size(1))
    phi, v = np.zeros(1), np.zeros(1)
    rows, previous = [], None

    def model_terms(p, pd, torque, dm):
        a = torque / (m0 + dm)
        return a, -a / (m0 + dm)

    for k in range(int(round(duration / H))):
        t = k * H
        phi_m = np.round(phi / QUANTUM) * QUANTUM
        _, rate, dm_hat, P_mm, memory = observe(constants, H, memory, phi_m, model_terms)
        difference = 0.0 if previous is None else (phi_m[0] - previous) / H - v[0]
        rows.append((t, rate[0] - v[0], difference, dm_hat, math.sqrt(P_mm), dm_of_t(t)))
        previous = phi_m[0]
        torque = np.array([5.0 * math.sin(2 * math.pi * t)])
        memory[observer_torque_slot(1)] = torque
        a = torque / (m0 + dm_of_t(t))
        phi, v = phi + H * v + 0.5 * H * H * a, v + H * a  # exact over a held torque
    return np.array(rows)


def test_the_observer_rate_is_ten_times_quieter_than_the_difference_and_finds_the_mass():
    rows = _one_joint(ObserverSettings(), lambda t: 0.1)
    settled = rows[:, 0] > 0.2
    observer = np.sqrt(np.mean(rows[settled, 1] ** 2))
    difference = np.sqrt(np.mean(rows[settled, 2] ** 2))
    # The difference's noise is one count per period over sqrt(6) (two uniform roundings):
    # 2.4e-3 rad/s; the 300 rad/s observer averages it over ~1/300 s (measured 10.6x quieter).
    assert difference == pytest.approx(QUANTUM / H / math.sqrt(6), rel=0.25)
    assert observer < difference / 5
    dm_hat, sd = rows[-1, 3], rows[-1, 4]
    assert abs(dm_hat - 0.1) < 3 * sd  # consistent with its own variance
    assert sd < 0.1 / 1.5  # and informative: the data have narrowed the prior (sd 0.115)


def test_a_payload_step_is_followed_within_a_tenth_of_a_second():
    rows = _one_joint(ObserverSettings(), lambda t: 0.1 if t < 1.0 else -0.1)
    after = rows[np.searchsorted(rows[:, 0], 1.1)]
    assert abs(after[3] - (-0.1)) < 3 * after[4]
    assert after[3] < 0.0  # crossed from +0.1 to the new side


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(bandwidth=0.0), "observer.bandwidth must be a positive finite number"),
        (dict(bandwidth=float("nan")), "observer.bandwidth must be a positive finite number"),
        (dict(payload_uncertainty=1.0), "payload_uncertainty must be below 1"),
        (dict(payload_drift=-1.0), "payload_drift must be a positive finite number"),
        (dict(angle_std_floor=0.1), "angle_std_floor 0.1 rad is above"),
        (dict(payload_drift=1e4), "payload_drift 10000 / sqrt"),
        (dict(initial_velocity_std=True), "initial_velocity_std must be a positive finite number"),
    ],
)
def test_bad_observer_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        ObserverSettings(**kwargs)


def test_the_observer_floors_its_angle_noise_and_needs_a_bandwidth_below_nyquist(tmp_path):
    # Perfect angles: the filter still assumes angle_std_floor (R_enc > 0).
    R = observer_constants(ObserverSettings(), 0.0, 0.0, H, 1.0, 1)[0]
    assert R == pytest.approx(ObserverSettings().angle_std_floor ** 2)
    assert observer_constants(ObserverSettings(), QUANTUM, 0.0, H, 1.0, 1)[0] == pytest.approx(QUANTUM**2 / 12)
    with pytest.raises(ValueError, match="at or above the Nyquist rate"):
        observer_constants(ObserverSettings(bandwidth=4000.0), QUANTUM, 0.0, H, 1.0, 1)
    rc = main(["simulate", "--plant", "exact", "--velocity-estimate", "observer", "--duration", "0.05",
               "--out", str(tmp_path)])
    assert rc == 0  # perfect angles, model-based rates


OBSERVED = Sensors(counts_per_revolution=RES, velocity="observer")


PICK_UP = dict(payload={"error": 0.0, "step_time": 1.0, "step": 0.2})
DROP = dict(payload={"error": 0.0, "step_time": 1.0, "step": -0.2})


@pytest.mark.parametrize(
    "fault, changes, sensors, fault_time",
    [
        ("encoders and the observer (+20 % payload)", dict(), OBSERVED, 0.0),
        ("payload picked up at 1 s, encoders and the observer", PICK_UP, OBSERVED, 1.0),
        ("payload dropped at 1 s, encoders and the observer", DROP, OBSERVED, 1.0),
        ("payload picked up at 1 s, perfect sensors", PICK_UP, Sensors(), 1.0),
        ("payload dropped at 1 s, perfect sensors", DROP, Sensors(), 1.0),
    ],
)
def test_adaptive_stays_within_50_um_after_each_fault(fault, changes, sensors, fault_time):
    """The fault catalogue's target: exact plant, 1 kHz, 2^20 encoders and their velocity
    estimate, and the payload steps; the adaptive controller's peak plate error from 0.2 s
    after the fault on is at most 50 um (measured 18, 27, 23, 7.3 and 9.7 um; the differenced
    rate gave 4.7 mm, the steps without the change test 1.44 and 1.5 mm)."""
    r = simulate(Scenario(plant={"kind": "exact"}, control={"law": Adaptive()}, sensors=sensors).replace(**changes))
    e = np.linalg.norm(r.log["e"][:, :2], axis=1)
    assert np.max(e[r.log["t"] >= fault_time + 0.2]) <= 50e-6, fault
    # The estimate the law read ends at the true payload, within its radius.
    truth = r.log["payload_mass_true_at"][-1]
    assert abs(r.log["m_hat"][-1] - truth) <= r.log["radius"][-1]


def test_observed_scenarios_round_trip_through_yaml(tmp_path):
    from mami_drake.scenario import dump_scenario, load_scenario

    s = Scenario(plant={"kind": "exact"}, sensors=Sensors(counts_per_revolution=RES, velocity="observer",
                                                observer=ObserverSettings(bandwidth=200.0, payload_drift=0.1)))
    path = tmp_path / "s.yaml"
    path.write_text(dump_scenario(s))
    assert "bandwidth: 200.0" in path.read_text()
    assert load_scenario(path) == s


@pytest.mark.parametrize("mechanism", ["serial", "parallel-drake"])
def test_the_compiled_observer_matches_the_reference_on_generic_mechanisms(mechanism):
    base = Scenario(plant={"kind": "exact"}, control={"law": "adaptive"}, motion={"duration": 0.2},
                    mechanism=mechanism, sensors=OBSERVED)
    a = simulate(base).log
    b = simulate(base.replace(control={"backend": "python"})).log
    # As tests/test_sensors.py: the kernel's rounding against the reference over 200 periods
    # (the generic closure's Newton iterates end at 1e-12-level differences, which the
    # filter carries from period to period).
    np.testing.assert_allclose(a["torque"], b["torque"], rtol=0, atol=1e-9 * np.max(np.abs(b["torque"])))
    np.testing.assert_allclose(a["m_hat"], b["m_hat"], rtol=0, atol=1e-9 * b["m_hat"][0])


def test_theorem_1_is_void_when_the_controller_reads_sensors():
    from mami_drake.analysis import check_lyapunov_log

    s = Scenario(plant={"kind": "exact"}, control={"law": Adaptive()}, motion={"duration": 0.3}, sensors=OBSERVED)
    log = simulate(s).log
    assert bool(log["state_from_sensors"])
    check = check_lyapunov_log(log, s.gains)
    assert not check.assumptions_hold and check.verdict.startswith("void (measured state; V ")
    perfect = simulate(s.replace(sensors=Sensors())).log
    assert check_lyapunov_log(perfect, s.gains).assumptions_hold


def test_finer_angles_than_the_floor_do_not_make_the_filter_overconfident_on_sap():
    """SAP at 1 ms is not the model's dynamics exactly; without the angle floor, angles with
    1e-9 rad noise made the filter trust its model and the adaptive law peaked at 911 um
    (8 um at 1e-7 rad). With it: 9.5 um."""
    s = Scenario(control={"law": Adaptive()}, plant={"kind": "sap"}, payload={"error": 0.2}, seed=1,
                 sensors=Sensors(noise=1e-9, velocity="observer"))
    e = np.linalg.norm(simulate(s).log["e"][:, :2], axis=1)
    assert np.max(e) <= 50e-6
