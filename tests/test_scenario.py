"""Scenario files: nested typed configs, round trip, merging onto defaults, the shipped paper
scenario, the refused flat form, and messages for bad files."""

from __future__ import annotations

import copy
import dataclasses
import json
import pickle
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from pydrake.systems.analysis import SimulatorConfig

from mami_drake import models_dir
from mami_drake.cli import main
from mami_drake.control.laws import LAWS, Adaptive, Robust, Stabilizing
from mami_drake.control.sensors import Sensors
from mami_drake.scenario import (
    FLAT_FIELDS,
    ScenarioError,
    dump_scenario,
    load_scenario,
    paper_scenario_path,
    scenario_from_text,
)
from mami_drake.simulation import Scenario, check_before_run

ROOT = Path(__file__).resolve().parents[1]
GROUPS = [f.name for f in dataclasses.fields(Scenario) if f.name not in ("mechanism", "seed")]
SIMULATOR_FIELDS = ("integration_scheme", "max_step_size", "accuracy", "use_error_control", "start_time",
                    "target_realtime_rate", "publish_every_time_step")


def _write(tmp_path: Path, text: str, name: str = "s.yaml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _fields(obj) -> list[str]:
    if isinstance(obj, SimulatorConfig):
        return list(SIMULATOR_FIELDS)
    return [f.name for f in dataclasses.fields(obj)]


# ----------------------------------------------------------------------- round trip
ALTERED = Scenario(
    mechanism="serial",
    plant={"kind": "exact", "time_step": 5e-4, "actuation": "ideal", "welded": "micro",
           "deviation": {"stiffness": 0.7, "friction": 2.0, "transmission_error": 1.5,
                         "transmission_error_phase": 0.3}},
    motion={"amplitude": 0.05, "frequency": 0.25, "path_direction": [1.0, 0.5, 0.1], "duration": 0.7,
            "initial_offset": [0.001, -0.002, 0.003]},
    payload={"error": -0.15, "nominal_mass": 25.0, "step_time": 0.4, "step": 0.1},
    limits={"torque_macro": 300.0, "torque_micro": float("inf")},
    control={
        "law": Robust(form="paper", bounds="interval", relative_mass_uncertainty=0.1, q_scale=123.5,
                      lambdas=[1.0, 2.0, 3.0, 4.0, 5.0, 6.5]),
        "period": 2e-3, "hold_compensation": True, "sampling": "continuous", "backend": "python",
        "desired_motion": "input",
    },
    # Inactive too (an end-point stage needs the sampled controller): the loops' settings changed.
    endpoint={"sensor": {"noise": [2e-6, 2e-6, 1e-5], "dropouts": [[0.1, 0.02]], "seed": 7},
              "loop": {"bandwidth": 30.0, "model_period": 2e-3}, "centering": {"bandwidth": 2.0},
              "compensation": {"stiffness_scale": 1.3}, "servo": {"ratio": 0.3}},
    # An inactive change (encoders need the sampled controller; this scenario's is continuous).
    sensors=Sensors(filter_time=0.01, encoders="link", observer=dataclasses.replace(Sensors().observer,
                                                                                     bandwidth=100.0)),
    simulator=SimulatorConfig(integration_scheme="runge_kutta5", accuracy=1e-6, max_step_size=2e-4,
                              use_error_control=False, target_realtime_rate=0.5, publish_every_time_step=True),
    seed=42,
)


def test_altered_scenario_differs_from_default_in_every_group():
    # Makes the round trip below meaningful: a loader that ignored a field would fail it. Every
    # field of the plant, motion, payload, limits and control groups and of the law differs;
    # the simulator's too but start_time (a run starts at 0); sensors in some fields only
    # (active encoders need a sampled controller, which ALTERED's continuous one is not).
    default = Scenario()
    assert ALTERED.mechanism != default.mechanism and ALTERED.seed != default.seed
    for group in ("plant", "motion", "payload", "limits", "control", "simulator"):
        a, d = getattr(ALTERED, group), getattr(default, group)
        same = [f for f in _fields(a) if getattr(a, f) == getattr(d, f) and f != "start_time"]
        assert same == [], group
    law = [f for f in _fields(ALTERED.control.law) if getattr(ALTERED.control.law, f) == getattr(Robust(), f)]
    assert law == []
    assert ALTERED.sensors != default.sensors and ALTERED.sensors.observer != default.sensors.observer
    assert all(getattr(ALTERED.endpoint, g) != getattr(default.endpoint, g) for g in _fields(default.endpoint))


@pytest.mark.parametrize("law", sorted(LAWS))
def test_every_law_round_trips_with_its_tag(tmp_path, law):
    s = Scenario(control={"law": law})
    text = dump_scenario(s)
    name = LAWS[law].__name__
    # Drake writes the union's first member (Robust) untagged, and reads an untagged law as it.
    assert (f"law: !{name}" in text) == (LAWS[law] is not Robust)
    loaded = load_scenario(_write(tmp_path, text))
    assert loaded == s and type(loaded.control.law) is LAWS[law]


@pytest.mark.parametrize("scenario", [Scenario(), ALTERED], ids=["default", "altered"])
def test_dump_load_round_trip(tmp_path, scenario):
    path = _write(tmp_path, dump_scenario(scenario))
    loaded = load_scenario(path)
    assert loaded == scenario
    assert dump_scenario(loaded) == dump_scenario(scenario)


def test_equality_sees_every_field_of_drakes_simulator_config():
    # SimulatorConfig has no __eq__ of its own; Scenario compares its fields.
    for name in SIMULATOR_FIELDS:
        other = copy.deepcopy(Scenario())
        value = getattr(other.simulator, name)
        if isinstance(value, str):
            changed = "runge_kutta5"
        elif isinstance(value, bool):
            changed = not value
        else:
            changed = 0.5 * value if value else 0.25
        setattr(other.simulator, name, changed)
        assert other != Scenario(), name


def test_a_scenario_pickles_for_the_workers():
    # Drake's SimulatorConfig does not pickle by itself; a study sends scenarios to Dask workers.
    assert pickle.loads(pickle.dumps(ALTERED)) == ALTERED


def test_the_json_record_holds_every_group_and_the_laws_name():
    d = json.loads(json.dumps(ALTERED.to_dict()))
    assert set(d) == {f.name for f in dataclasses.fields(Scenario)}
    assert d["control"]["law"]["law"] == "robust" and d["control"]["law"]["q_scale"] == 123.5
    assert d["simulator"]["integration_scheme"] == "runge_kutta5" and d["payload"]["nominal_mass"] == 25.0


def test_a_subset_of_fields_keeps_the_other_defaults(tmp_path):
    path = _write(tmp_path, "control:\n  law: !Stabilizing\n    q_scale: 1.0e4\n    lambdas: [9, 9, 9, 4, 4, 4]\n"
                            "motion: {duration: 0.5}\n")
    s = load_scenario(path)
    lambdas = [9.0, 9.0, 9.0, 4.0, 4.0, 4.0]
    assert s.control.law == Stabilizing(lambdas=lambdas, q_scale=1e4)
    assert s == Scenario().replace(control={"law": Stabilizing(lambdas=lambdas, q_scale=1e4)},
                                   motion={"duration": 0.5})
    assert s.motion.amplitude == 0.15 and s.control.period == 1e-3  # the rest of each group kept


def test_text_merges_onto_given_defaults_the_way_yaml_load_typed_does():
    base = Scenario(control={"law": Adaptive(q_scale=5e3)}, motion={"duration": 0.4}, seed=3)
    s = scenario_from_text("control: {law: !Adaptive {relative_mass_uncertainty: 0.1}}\nmotion: {amplitude: 0.1}\n",
                           defaults=base)
    assert s.control.law == Adaptive(q_scale=5e3, relative_mass_uncertainty=0.1)  # the same tag: merged
    assert s.motion.duration == 0.4 and s.motion.amplitude == 0.1 and s.seed == 3
    other = scenario_from_text("control: {law: !Stabilizing {}}\n", defaults=base)
    assert other.control.law == Stabilizing()  # another tag: that law's defaults
    assert base == Scenario(control={"law": Adaptive(q_scale=5e3)}, motion={"duration": 0.4}, seed=3)  # untouched


def test_a_law_name_is_refused_with_the_tag_to_write(tmp_path):
    with pytest.raises(ScenarioError, match=r"law: !MamiDecomposition \{\}"):
        load_scenario(_write(tmp_path, "control: {law: mami_decomposition}  # Prop. 4\n"))


@pytest.mark.parametrize("text", ["", "# only a comment\n\n"], ids=["empty", "comments"])
def test_an_empty_file_is_the_default_scenario(tmp_path, text):
    assert load_scenario(_write(tmp_path, text)) == Scenario()


# ------------------------------------------------------------- the flat form
@pytest.mark.parametrize("flat", sorted(FLAT_FIELDS))
def test_the_flat_form_is_refused_saying_how_to_write_it_now(tmp_path, flat):
    value = "!Robust {}" if flat == "controller" else "0.1"
    with pytest.raises(ScenarioError) as info:
        load_scenario(_write(tmp_path, f"{flat}: {value}\n"))
    msg = str(info.value)
    group, field = FLAT_FIELDS[flat].split(": {")
    assert "flat scenario form" in msg and f"'{flat}' as {group}: {{{field.split(':')[0]}: ...}}" in msg


def test_the_flat_plant_is_refused_with_its_kind(tmp_path):
    with pytest.raises(ScenarioError, match=r"'plant' as plant: \{kind: \.\.\.\}"):
        load_scenario(_write(tmp_path, "plant: exact\n"))


def test_replace_refuses_a_flat_name_saying_where_it_lives():
    with pytest.raises(ValueError, match=r"'duration' is not a Scenario field .*motion: \{duration: \.\.\.\}"):
        Scenario().replace(duration=0.5)


# ------------------------------------------------------------- changed copies and validation
def test_replace_changes_a_group_in_part_and_shares_nothing():
    base = Scenario()
    s = base.replace(motion={"duration": 0.5}, seed=9)
    assert s.motion.duration == 0.5 and s.motion.amplitude == base.motion.amplitude and s.seed == 9
    s.motion.path_direction[0] = 0.25  # a copy's lists are its own
    s.control.law.lambdas[0] = 1.0
    assert base == Scenario()


def test_with_law_keeps_the_shared_settings():
    s = Scenario().with_law(q_scale=1e3).with_law("adaptive")
    assert isinstance(s.control.law, Adaptive) and s.control.law.q_scale == 1e3
    with pytest.raises(ValueError, match="not settings of the 'adaptive' controller"):
        s.with_law(bounds="interval")


def test_a_scenario_changed_by_hand_is_checked_before_it_runs():
    s = Scenario()
    s.motion.duration = -1.0  # mutable configs: nothing checks an assignment ...
    with pytest.raises(ValueError, match="motion.duration must be a positive finite number"):
        check_before_run(s)  # ... the run does, at its one place
    s.motion.duration = 0.1
    s.control.law.q_scale = float("nan")  # a law's own checks run there too
    with pytest.raises(ValueError, match=r"control.law.q_scale \(!Robust\): q_scale"):
        s.validate()


def test_constructing_a_bad_group_names_its_path():
    with pytest.raises(ValueError, match="plant.kind must be one of"):
        Scenario(plant={"kind": "fem"})
    with pytest.raises(ValueError, match=r"plant has unknown field\(s\) \['kinds'\]"):
        Scenario(plant={"kinds": "sap"})


def test_max_step_size_is_capped_at_the_control_period():
    s = Scenario(control={"period": 2e-3}, simulator=SimulatorConfig(max_step_size=0.01, accuracy=1e-8))
    assert s.simulator_config.max_step_size == 2e-3 and s.simulator.max_step_size == 0.01
    assert Scenario().simulator_config.max_step_size == 1e-3


# ------------------------------------------------------------- the paper's scenario
def test_paper_scenario_is_shipped_and_equals_the_defaults():
    path = paper_scenario_path()
    assert path.is_file(), path
    assert path.parent == models_dir() / "scenarios"
    assert load_scenario(path) == Scenario()


def _keys(lines):
    """(dotted path, line index) of every key in a block-style YAML file."""
    stack, out = [], {}
    for i, line in enumerate(lines):
        body = line.split("#", 1)[0].rstrip()
        if not body.strip() or ":" not in body:
            continue
        indent = len(body) - len(body.lstrip())
        while stack and stack[-1][0] >= indent:
            stack.pop()
        key = body.strip().split(":", 1)[0]
        out[".".join([k for _, k in stack] + [key])] = i
        stack.append((indent, key))
    return out


def test_paper_scenario_sets_every_field_and_explains_each_one():
    lines = paper_scenario_path().read_text().splitlines()
    keys = _keys(lines)
    s = Scenario()
    expected = {"mechanism", "seed", "sensors"} | set(GROUPS)
    for group in GROUPS:
        if group == "sensors":
            continue  # {}: the plant's own state
        obj = getattr(s, group)
        expected |= {f"{group}.{f}" for f in _fields(obj) if f != "start_time"}
    expected |= {f"control.law.{f}" for f in _fields(Robust())}
    assert sorted(keys) == sorted(expected)
    for key, i in keys.items():
        above = lines[i - 1].strip()
        assert above.startswith("#") or _keys([lines[i - 1]]), f"paper.yaml: no comment above '{key}'"
    text = "\n".join(lines)
    for eq in ("Eq. 111", "Eq. 113", "Eqs. 115-116", "Eqs. 117-119", "Eq. 107"):
        assert eq in text


def test_paper_scenario_is_in_the_wheels_package_data():
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    data = config["tool"]["setuptools"]["package-data"]["mami_drake.models"]
    assert "scenarios/*.yaml" in data
    assert config["tool"]["setuptools"]["package-dir"]["mami_drake.models"] == "models"


# ----------------------------------------------------------------------- bad files
BAD = [
    ("unknown_field", "bogus_gain: 3\n", "bogus_gain"),
    ("unknown_group_field", "motion: {durations: 1}\n", "motion"),
    ("wrong_type", "plant: {time_step: fast}\n", "plant.time_step"),
    ("wrong_int", "seed: 1.5\n", "'seed'"),
    ("negative_duration", "motion: {duration: -1.0}\n", "motion.duration"),
    ("infinite_q_scale", "control: {law: !Robust {q_scale: .inf}}\n", "q_scale"),
    ("lambdas_too_short", "control: {law: !Robust {lambdas: [10, 10, 10, 5, 5]}}\n", "control.law.lambdas"),
    ("lambdas_not_a_list", "control: {law: !Robust {lambdas: 10}}\n", "control.law.lambdas"),
    ("lambdas_not_numbers", "control: {law: !Stabilizing {lambdas: [10, 10, 10, 5, 5, x]}}\n", "control.law.lambdas"),
    ("law_field_of_another_law", "control: {law: !ResolvedAcceleration {q_scale: 3}}\n", "control.law"),
    ("offset_wrong_length", "motion: {initial_offset: [0.0, 0.1]}\n", "motion.initial_offset"),
    ("unknown_controller", "control: {law: pid}\n", "control.law"),
    ("unknown_controller_tag", "control: {law: !Pid {}}\n", "!Pid"),
    ("bad_simulator", "simulator: {accuracy: -1}\n", "simulator.accuracy"),
    ("bad_integrator", "simulator: {integration_scheme: euler4}\n", "simulator.integration_scheme"),
    ("unknown_simulator_field", "simulator: {accurate: 1}\n", "simulator"),
    ("unknown_mechanism", "mechanism: delta-robot\n", "delta-robot"),
    ("nested_sensor_field", "sensors: {observer: {bandwidth: abc}}\n", "sensors.observer.bandwidth"),
    ("a_tag_on_a_group", "motion: !Robust {duration: 1}\n", "motion"),
    ("malformed_yaml", "control: [robust\n", "not valid YAML"),
    ("not_a_mapping", "- 1\n- 2\n", "mapping"),
    # What Drake's loader reads without complaint though the file wrote another shape:
    ("a_string_for_a_list", "motion: {path_direction: '110'}\n", "motion.path_direction"),  # its characters
    ("a_string_for_a_law", "control: {law: '123456'}\n", "control.law"),  # Robust(lambdas='123456')
    ("a_number_for_the_motion", "motion: 3\n", "field 'motion'"),  # MotionConfig(3) had amplitude 3
    ("a_string_in_a_list_of_lists", "endpoint: {sensor: {dropouts: ['12']}}\n", "endpoint.sensor.dropouts"),
    ("a_tag_on_a_list", "control: {law: !Robust {lambdas: !Foo [1]}}\n", "control.law.lambdas"),
    ("a_tag_on_a_plain_group", "plant: !Foo {kind: exact}\n", "field 'plant' takes no tag"),
    ("a_nested_law_setting", "control: {law: !Adaptive {estimator: {confidence: -1}}}\n",
     "control.law.estimator (!Adaptive)"),
]


@pytest.mark.parametrize("text, names", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_bad_file_raises_scenario_error_naming_the_field(tmp_path, text, names):
    path = _write(tmp_path, text, "bad.yaml")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    msg = str(info.value)
    assert names in msg
    assert str(path) in msg and len(msg.splitlines()) == 1


def test_the_bad_field_is_named_even_after_good_ones(tmp_path):
    # 1e-3 without a dot is a string to PyYAML but a float to Drake's loader: it must
    # not be blamed for the bad field after it.
    path = _write(tmp_path, "plant: {time_step: 1e-3}\nmotion: {amplitude: 0.1}\nseed: many\n")
    with pytest.raises(ScenarioError, match="'seed'"):
        load_scenario(path)
    assert load_scenario(_write(tmp_path, "plant: {time_step: 1e-3}\n")).plant.time_step == 1e-3


SHIPPED = sorted((ROOT / "models" / "scenarios").glob("*.yaml"))


@pytest.mark.parametrize("path", SHIPPED, ids=[p.stem for p in SHIPPED])
def test_every_shipped_scenario_loads_and_its_dump_loads_back_equal(tmp_path, path):
    s = load_scenario(path)
    assert s != Scenario() or path.stem == "paper"  # each file changes something (paper.yaml: the defaults)
    assert load_scenario(_write(tmp_path, dump_scenario(s))) == s


def _docs_scenarios():
    """The YAML blocks of docs/ that are scenarios (the others: a mechanism description, an
    actuation file, a cluster's settings), each with where it is."""
    import re

    for page in sorted((ROOT / "docs").glob("*.md")):
        for i, block in enumerate(re.findall(r"```yaml\n(.*?)```", page.read_text(), re.S)):
            if not re.search(r"^(end_effector_frame|actuation|distributed):", block, re.M):
                yield pytest.param(block, id=f"{page.stem}-{i}")


@pytest.mark.parametrize("text", list(_docs_scenarios()))
def test_every_scenario_written_in_the_docs_loads(text):
    s = scenario_from_text(text, folder=ROOT / "models" / "scenarios")
    assert s != Scenario() and scenario_from_text(dump_scenario(s)) == s


def test_missing_file(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "nope.yaml")


@pytest.mark.parametrize("text, names", [b[1:] for b in BAD], ids=[b[0] for b in BAD])
def test_cli_bad_scenario_exit_2_one_line(tmp_path, capsys, text, names):
    path = _write(tmp_path, text, "bad.yaml")
    code = main(["simulate", "--scenario", str(path), "--out", str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert err.count("\n") == 1 and err.startswith("mami-drake: error: ")
    assert names in err
    assert not (tmp_path / "out").exists()


def test_cli_missing_scenario_in_a_real_process(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "mami_drake.cli", "simulate", "--scenario", str(tmp_path / "nope.yaml"),
         "--out", str(tmp_path / "out")],
        capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "nope.yaml" in lines[0] and "not found" in lines[0]


def test_cli_runs_a_scenario_file_and_options_override_it(tmp_path, capsys):
    path = _write(tmp_path, "control: {law: !Stabilizing {}}\nmotion: {duration: 0.3}\npayload: {error: -0.1}\n"
                            "seed: 7\n")
    out = tmp_path / "run"
    assert main(["simulate", "--scenario", str(path), "--duration", "0.05", "--scenario-text",
                 "{motion: {amplitude: 0.1}}", "--out", str(out)]) == 0
    assert capsys.readouterr().out.startswith("stabilizing:")
    saved = json.loads((out / "metrics.json").read_text())["scenario"]
    assert saved["control"]["law"]["law"] == "stabilizing"
    assert saved["payload"]["error"] == -0.1 and saved["seed"] == 7
    assert saved["motion"]["duration"] == 0.05  # the option wins over the file's 0.3
    assert saved["motion"]["amplitude"] == 0.1  # --scenario-text on top of the file
    assert saved["control"]["law"]["q_scale"] == Stabilizing().q_scale


def test_sensors_round_trip_through_yaml(tmp_path):
    s = Scenario(plant={"kind": "exact"}, sensors=Sensors(counts_per_revolution=4096, noise=1e-6,
                                                          velocity="filtered", filter_time=0.01))
    assert load_scenario(_write(tmp_path, dump_scenario(s))) == s


@pytest.mark.parametrize("law, field, fast", [
    ("robust", "lambdas", (10.0, 10.0, 10.0, 5.0, 5.0, 1000.0)),
    ("adaptive", "lambdas", (10.0, 10.0, 1500.0, 5.0, 5.0, 5.0)),
    ("resolved_acceleration", "lambda_e", 1000.0),
    ("resolved_acceleration", "lambda_virtual", 2000.0),
])
def test_a_gain_at_the_control_rate_is_refused_naming_the_laws_gain_fields(law, field, fast):
    """The check reads the law's own augmented-error gains (``feedback_gains``): a gain at or past
    1 / control.period (1000 1/s at the paper's 1 ms) is refused, whichever field it comes from."""
    with pytest.raises(ValueError, match=rf"control\.law\.{field}.*not below the control rate"):
        Scenario().with_law(law, **{field: fast})
    fast_loop = Scenario().replace(plant={"time_step": 1e-4}, control={"period": 1e-4})
    fast_loop.with_law(law, **{field: fast})  # at 10 kHz the same gain can be placed


def test_a_wrong_number_of_gains_is_refused_saying_how_many():
    with pytest.raises(ValueError, match=r"control\.law\.lambdas \(robust\) give 4 augmented-error gains.*needs 6"):
        Scenario().with_law("robust", lambdas=(10.0, 10.0, 5.0, 5.0))
