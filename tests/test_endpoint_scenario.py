"""The whole run in the scenario: the end-point group, the shipped (a) and (b) files, the CLI.

- the configs' defaults are the settings classes' (the one documentation of each field), and a
  config becomes those settings field for field;
- every shipped scenario file loads, round-trips through YAML, and names files that exist;
- ``simulate --scenario models/scenarios/parallel_macro_micro.yaml`` gives the micro-stage study's
  (b) figure bit for bit (the same run);
- the run's scenario names the integrator it ran with.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import pytest

from mami_drake.control.endpoint_config import (
    CompensationConfig,
    EndpointLoopConfig,
    EndpointSensorConfig,
    centering_defaults,
)
from mami_drake.control.endpoint_sensor import EndpointSensorSettings
from mami_drake.control.micro_loop import EndpointLoopSettings
from mami_drake.resources import models_dir
from mami_drake.scenario import Scenario, dump_scenario, load_scenario, scenario_from_text

SHIPPED = sorted((models_dir() / "scenarios").glob("*_macro_*.yaml"))


def test_the_loop_configs_defaults_are_the_loop_settings_defaults():
    """EndpointLoopConfig mirrors EndpointLoopSettings: the same fields (bar the harmonics, which
    come from the nominal actuation file, and enabled/correction/cancellation) and defaults."""
    config = {f.name: getattr(EndpointLoopConfig(), f.name) for f in dataclasses.fields(EndpointLoopConfig)}
    settings = {f.name: getattr(EndpointLoopSettings(), f.name) for f in dataclasses.fields(EndpointLoopSettings)}
    own = {"enabled", "correction", "transmission_error_cancellation", "extra_harmonics"}
    assert set(config) - own == set(settings) - {"harmonics", "enabled"}
    for name in set(settings) - {"harmonics", "enabled"}:
        assert config[name] == settings[name], name
    assert EndpointLoopConfig().settings() == EndpointLoopSettings()
    harmonics = ((0, 200.0), (1, 200.0))
    assert EndpointLoopConfig(correction=False).settings(harmonics) == EndpointLoopSettings(enabled=False,
                                                                                        harmonics=harmonics)
    assert EndpointLoopConfig(transmission_error_cancellation=False).settings(harmonics).harmonics == ()
    c = centering_defaults()
    assert (c.joints, c.track, c.lock_micro, c.lock_servo, c.bandwidth) == ("macro", "virtual", True, False, 1.0)


def test_the_sensor_config_is_the_sensor_settings():
    assert EndpointSensorConfig().settings() == EndpointSensorSettings()
    s = EndpointSensorConfig(noise=[0.0, 1e-6, 1e-5], dropouts=[[0.25, 0.05]]).settings()
    assert s.noise == (0.0, 1e-6, 1e-5) and s.dropouts == ((0.25, 0.05),)
    assert CompensationConfig().enabled is False


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_each_shipped_scenario_loads_round_trips_and_names_existing_files(path, tmp_path):
    s = load_scenario(path)
    assert s.endpoint.sensor.enabled and s.endpoint.loop.enabled and s.endpoint.compensation.enabled
    assert Path(s.plant.actuation).is_file()
    assert s.simulator.integration_scheme == "runge_kutta5"  # the realistic plant's, written in the file
    again = tmp_path / "again.yaml"
    again.write_text(dump_scenario(s))
    assert load_scenario(again) == s
    mechanism, kind = path.stem.split("_", 1)
    assert s.mechanism == mechanism
    assert (s.plant.welded == "micro") == (kind == "macro_alone")
    assert s.endpoint.centering.enabled == (kind == "macro_micro")


@pytest.mark.parametrize("text, match", [
    ("endpoint: {loop: {enabled: true}}", "endpoint.loop needs the end-point sensor"),
    ("endpoint: {sensor: {enabled: true}, centering: {enabled: true}}", "endpoint.centering needs the end-point loop"),
    ("endpoint: {sensor: {enabled: true}, compensation: {enabled: true}}",
     "endpoint.compensation needs an end-point loop"),
    ("endpoint: {sensor: {enabled: true}, loop: {enabled: true, model_period: 0.002}}", "endpoint.loop.model_period"),
    ("endpoint: {loop: {joints: wrist}}", "endpoint.loop.joints"),
    ("endpoint: {sensor: {latency: 1.5e-4}}", "endpoint.sensor.latency"),
    ("endpoint: {sensor: {enabled: true}}\ncontrol: {backend: reference}", "endpoint.sensor needs the sampled"),
    ("plant: {welded: micro}", "plant.welded"),
    ("plant: {kind: exact, welded: wrist}", "plant.welded"),
    ("endpoint: {loop: {bandwidth: 2000.0}}", "endpoint.loop.bandwidth"),
    ("endpoint: {compensation: {actuation: nowhere.yaml}}", "endpoint.compensation.actuation"),
    ("endpoint: {sensor: {dropouts: [[0.1]]}}", "endpoint.sensor.dropouts"),
    ("endpoint: {centring: {}}", "unknown field"),
    ("control: {desired_motion: robot}", "control.desired_motion"),
])
def test_a_bad_endpoint_group_is_one_line_naming_the_field(text, match):
    from mami_drake.scenario import ScenarioError

    with pytest.raises(ScenarioError, match=match) as info:
        scenario_from_text(text)
    assert len(str(info.value).splitlines()) == 1


def test_a_relative_file_in_a_scenario_file_is_read_from_the_files_folder(tmp_path):
    act = models_dir() / "macro_strain_wave_32.actuation.yaml"
    (tmp_path / "gears.actuation.yaml").write_text(act.read_text())
    path = tmp_path / "s.yaml"
    path.write_text("plant: {kind: exact, actuation: gears.actuation.yaml}\n")
    assert load_scenario(path).plant.actuation == str((tmp_path / "gears.actuation.yaml").resolve())


@pytest.mark.slow
def test_simulate_on_the_shipped_b_gives_the_studys_b_bit_for_bit(tmp_path, capsys):
    """The CLI's metrics.json endpoint figures of the shipped (b) equal the micro-stage study's
    (b) row for the same duration exactly (one scenario, one run), and the CLI prints them."""
    from mami_drake.cli import main
    from mami_drake.studies.microstage import run_case, study_cases

    path = models_dir() / "scenarios" / "parallel_macro_micro.yaml"
    assert main(["simulate", "--scenario", str(path), "--duration", "0.22", "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    (case,) = [c for c in study_cases(duration=0.22, payload_errors=(0.2,), paper_laws=False)
               if c.name == "macro_micro+20%"]
    study = run_case(case).metrics
    for key in ("peak_position_error_after_settle", "rms_position_error_after_settle", "micro_stroke_used",
                "peak_micro_torque", "m_hat_final"):
        assert metrics["endpoint"][key] == study[key], key
    assert f"plate ||e_xy|| {1e6 * study['peak_position_error_after_settle']:.4g} um" in out
    # The scenario the run wrote names the integrator it ran with (the file's, explicit).
    assert metrics["scenario"]["simulator"]["integration_scheme"] == "runge_kutta5"


def test_the_runs_scenario_names_the_integrator_the_realistic_plant_takes():
    """A compliant exact plant left at the default integrator runs RK5 at 1e-10; the scenario
    the run returns (and metrics.json writes) says so; an ideal plant keeps the default."""
    from mami_drake.simulation import simulate

    act = str(models_dir() / "macro_strain_wave_32.actuation.yaml")
    s = Scenario(plant={"kind": "exact", "actuation": act}, control={"law": "adaptive"}, motion={"duration": 0.02})
    assert s.simulator.integration_scheme == "runge_kutta3"
    ran = simulate(s).scenario
    assert (ran.simulator.integration_scheme, ran.simulator.accuracy) == ("runge_kutta5", 1e-10)
    ideal = simulate(s.replace(plant={"actuation": "ideal"})).scenario
    assert ideal.simulator.integration_scheme == "runge_kutta3"
