"""Encoders: quantized, noisy angles from a seeded Drake RandomSource, and estimated velocity."""

from __future__ import annotations

import numpy as np
import pytest

from mami_drake.cli import main
from mami_drake.control.sensors import Sensors, measure
from mami_drake.simulation import Scenario, build_diagram, simulate

RES = 2**20


def test_measure_quantizes_and_differences():
    s = Sensors(counts_per_revolution=RES, velocity="difference")
    q = 2 * np.pi / RES
    phi = np.array([0.1, -0.2])
    phi_m, v, mem = measure(s, 1e-3, np.zeros(7), phi, np.ones(2), np.zeros(2))
    np.testing.assert_allclose(phi_m / q, np.round(phi / q))  # whole counts
    assert np.all(np.abs(phi_m - phi) <= q / 2)
    np.testing.assert_array_equal(v, 0.0)  # the first sample has no difference
    phi_m2, v2, _ = measure(s, 1e-3, mem, phi + 1e-3, np.ones(2), np.zeros(2))
    np.testing.assert_allclose(v2, (phi_m2 - phi_m) / 1e-3)
    f = Sensors(velocity="filtered", filter_time=0.01)
    a = f.filter_coefficient(1e-3)
    memory = np.array([1.0, 0.0, 0.0, 0.0, 0.0, 2.0, 2.0])  # seen, phi_prev, phi_prev2, velocity
    _, vf, _ = measure(f, 1e-3, memory, np.array([1e-3, 1e-3]), np.zeros(2), np.zeros(2))
    np.testing.assert_allclose(vf, a * 2.0 + (1 - a) * 1.0)
    # The second-order difference is exact on a quadratic: phi = t^2 at t = 0, 1, 2 ms -> 2 t = 4e-3.
    d2 = Sensors(velocity="difference2")
    memory = np.array([2.0, 1e-6, 1e-6, 0.0, 0.0, 0.0, 0.0])
    _, v2, _ = measure(d2, 1e-3, memory, np.array([4e-6, 4e-6]), np.zeros(2), np.zeros(2))
    np.testing.assert_allclose(v2, 4e-3, rtol=1e-9)


@pytest.mark.parametrize("velocity", ["plant", "difference", "difference2", "filtered", "observer"])
@pytest.mark.parametrize("controller", ["robust", "adaptive"])
def test_compiled_and_python_sensor_paths_agree(velocity, controller):
    sensors = Sensors(counts_per_revolution=RES, noise=1e-6, velocity=velocity)
    base = Scenario(control={"law": controller}, plant={"kind": "exact"}, motion={"duration": 0.2}, sensors=sensors)
    a = simulate(base).log
    b = simulate(base.replace(control={"backend": "python"})).log
    # rounding of the kernel against the reference, over 200 periods (tests/test_kernels.py)
    np.testing.assert_allclose(a["phi"], b["phi"], rtol=0, atol=1e-12)
    np.testing.assert_allclose(a["torque"], b["torque"], rtol=0, atol=1e-9 * np.max(np.abs(b["torque"])))


def test_the_controller_reads_the_measured_state_not_the_plants():
    perfect = simulate(Scenario(plant={"kind": "exact"}, motion={"duration": 0.2})).log
    coarse = simulate(Scenario(plant={"kind": "exact"}, motion={"duration": 0.2},
                               sensors=Sensors(counts_per_revolution=4096))).log
    assert np.max(np.abs(coarse["torque"] - perfect["torque"])) > 1e-3


def test_noise_is_seeded_and_reproducible():
    s = Scenario(plant={"kind": "exact"}, motion={"duration": 0.1}, sensors=Sensors(noise=1e-5, velocity="filtered"),
                 seed=3)
    a, b = simulate(s).log, simulate(s).log
    np.testing.assert_array_equal(a["torque"], b["torque"])
    c = simulate(s.replace(seed=4)).log
    assert np.max(np.abs(c["torque"] - a["torque"])) > 0
    names = {x.get_name() for x in build_diagram(s).diagram.GetSystems()}
    assert {"encoder_noise_source", "encoder_noise"} <= names


def test_sensors_need_the_sampled_controller():
    with pytest.raises(ValueError, match="encoder models need the sampled controller"):
        Scenario(control={"backend": "reference"}, sensors=Sensors(counts_per_revolution=RES))


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(counts_per_revolution=0), "counts_per_revolution must be a positive integer"),
        (dict(counts_per_revolution=2.5), "counts_per_revolution must be a positive integer"),
        (dict(noise=-1e-6), "noise must be a non-negative finite angle"),
        (dict(noise=float("nan")), "noise must be a non-negative finite angle"),
        (dict(velocity="kalman"), "velocity must be one of"),
        (dict(filter_time=0.0), "filter_time must be a positive finite time"),
    ],
)
def test_bad_sensor_settings_are_refused(kwargs, match):
    with pytest.raises(ValueError, match=match):
        Sensors(**kwargs)


def test_cli_sensor_options(tmp_path, capsys):
    rc = main(["simulate", "--plant", "exact", "--encoder-counts", "1048576", "--velocity-estimate", "difference",
               "--duration", "0.05", "--out", str(tmp_path)])
    assert rc == 0
    assert main(["simulate", "--encoder-counts", "0", "--duration", "0.05", "--out", str(tmp_path)]) == 2
    assert "counts_per_revolution must be a positive integer" in capsys.readouterr().err
