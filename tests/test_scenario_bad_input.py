"""Every field of a scenario file (Scenario, its nested settings and every law's settings, found
through dataclasses.fields, so a new field is catalogued the day it is added) with non-finite,
negative, zero, huge and wrong-type values, and for a list field a wrong length and a scalar:
a one-line error naming the field with exit code 2, or (listed below with the reason) a run.
Malformed files (bad YAML, unknown fields, wrong shapes) get the same one-line error."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import typing

import pytest
from pydrake.systems.analysis import SimulatorConfig

from mami_drake.cli import main
from mami_drake.control.laws import LAWS
from mami_drake.scenario import ControlConfig, MotionConfig
from mami_drake.simulation import Scenario

VALUES = [".nan", "-1", "0", "1.0e+300", "abc", ".inf"]
RUN = ("motion", "duration", "0.02")  # a case that runs lasts 20 control periods


def _leaves(cls=Scenario, path=(), tag=None):
    """(path, type, default, law tag) of every scalar or list field, groups and nested settings
    opened, every law's settings under control.law."""
    if cls is SimulatorConfig:
        for f in SimulatorConfig.__fields__:
            yield (*path, f.name), f.type, getattr(SimulatorConfig(), f.name), tag
        return
    hints = typing.get_type_hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        if cls is ControlConfig and f.name == "law":
            for law in LAWS.values():
                yield from _leaves(law, (*path, "law"), f"!{law.__name__}")
        elif cls is Scenario and f.name == "motion":  # the union's untagged member (tests/test_motions.py: the rest)
            yield from _leaves(MotionConfig, (*path, f.name), tag)
        elif dataclasses.is_dataclass(tp) or tp is SimulatorConfig:
            yield from _leaves(tp, (*path, f.name), tag)
        else:
            yield (*path, f.name), tp, default, tag


LEAVES = list(_leaves())


def _entry(path, tag, value: str, run: bool = True) -> str:
    """A scenario file setting ``path`` to ``value`` (and, with ``run``, motion.duration to
    RUN's, unless that is the field), nested mappings in flow style, the law's tag at law."""
    tree: dict = {}
    if run and path != RUN[:2]:
        tree.setdefault(RUN[0], {})[RUN[1]] = RUN[2]
    node = tree
    for key in path[:-1]:
        node = node.setdefault(key, {})
    node[path[-1]] = value

    def items(node, keys):
        out = []
        for k, v in node.items():
            if isinstance(v, dict):
                prefix = f"{tag} " if tag and (*keys, k) == ("control", "law") else ""
                out.append(f"{k}: {prefix}{{{', '.join(items(v, (*keys, k)))}}}")
            else:
                out.append(f"{k}: {v}")
        return out

    return "".join(f"{line}\n" for line in items(tree, ()))  # one top-level field a line


def _cases():
    for path, tp, default, tag in LEAVES:
        name = ".".join(path) + (f"[{tag}]" if tag else "")
        if typing.get_origin(tp) is list:
            rest = ", ".join(repr(float(v)) for v in default[1:])
            values = [f"[{v}, {rest}]" for v in VALUES] + [f"[{rest}]", "1.0"]  # + wrong length, a scalar
        else:
            values = VALUES
        for v in values:
            yield pytest.param(path, tag, v, id=f"{name}={v}")


CASES = list(_cases())

MEANINGFUL = {
    ("payload.error", "0"): "the exact payload",
    ("motion.amplitude", "0"): "no motion: the plate held at home",
    ("seed", "0"): "a seed like any other",
    ("sensors.noise", "0"): "noiseless encoders",
    ("payload.step", "0"): "no step",
    ("limits.torque_macro", "1.0e+300"): "no limit", ("limits.torque_macro", ".inf"): "no limit",
    ("limits.torque_micro", "1.0e+300"): "no limit", ("limits.torque_micro", ".inf"): "no limit",
    ("simulator.accuracy", "1.0e+300"): "the integrator's coarsest setting (its step limit still holds)",
    ("simulator.max_step_size", "1.0e+300"): "capped at the control period (Scenario.simulator_config)",
    ("simulator.start_time", "0"): "the default: a run starts at t = 0",
    ("simulator.target_realtime_rate", "0"): "the default: as fast as possible",
    ("simulator.target_realtime_rate", "1.0e+300"): "a pace no run reaches: as fast as possible",
    ("motion.initial_offset", "[0, 0.0, 0.0]"): "no offset: the default",
    ("motion.initial_offset", "[-1, 0.0, 0.0]"): "a pose 1 m off in -x, still reachable (a large initial error)",
    ("motion.path_direction", "[0, 1.0, 0.0]"): "a motion along y",
    ("motion.path_direction", "[-1, 1.0, 0.0]"): "the paper's motion mirrored in x",
    ("control.law.estimator.forgetting_time", "1.0e+300"): "no forgetting: plain least squares",
    ("control.law.estimator.min_excitation", "1.0e+300"): "never excited: the declared set's radius throughout",
    ("control.law.estimator.confidence", "1.0e+300"): "the radius capped at the declared set's",
    ("control.law.estimator.radius_floor", "1.0e+300"): "the radius capped at the declared set's",
    ("control.law.estimator.change_time", "1.0e+300"): "no change test: its average never moves",
    ("control.law.estimator.change_sigmas", "1.0e+300"): "no change test: a threshold never reached",
    ("plant.deviation.friction", "0"): "a frictionless plant (on the ideal actuators: no change)",
    ("plant.deviation.transmission_error", "0"): "a plant without transmission error",
    ("plant.deviation.transmission_error_phase", "0"): "the file's phases",
    ("plant.deviation.transmission_error_phase", "-1"): "the file's phases shifted by -1 rad",
    ("endpoint.sensor.noise", "[0, 1e-06, 2e-06]"): "a noiseless x axis (the sensor is off here)",
    ("endpoint.sensor.resolution", "[0, 1e-09, 1e-09]"): "an unquantized x axis (the sensor is off here)",
    ("endpoint.sensor.seed", "0"): "a seed like any other",
    ("endpoint.sensor.dropouts", "[]"): "no dropout: the default",
    ("endpoint.centering.command_filter", "0"): "no command filter: the default",
    ("endpoint.loop.command_filter", "0"): "no command filter: the default",
    **{(f"endpoint.{loop}.{name}", "1.0e+300"): why for loop in ("loop", "centering") for name, why in (
        ("harmonic_time", "the harmonics never learnt: no cancellation"),
        ("harmonic_min_frequency", "no harmonic fast enough to cancel"),
        ("offset_filter_time", "the dropout offset frozen at its start"),
        ("harmonic_acceleration_time", "the displacement form's psi'' frozen (the form is off by default)"))},
    ("endpoint.loop.extra_harmonics", "[]"): "no extra harmonic: the default",
    ("endpoint.servo.joints", "[]"): "no joint loop: the default",
    ("endpoint.centering.extra_harmonics", "[]"): "no extra harmonic: the default",
    ("control.law.estimator.endpoint_filter", "1.0e+300"): "no low-pass (b = 1): the end-point regression "
                                                           "unfiltered (and unread with the encoders')",
    ("control.law.estimator.radius_block", "1.0e+300"): "no batch-means block ever closes: the filter's radius "
                                                        "throughout (and unread with the encoders')",
    ("control.law.estimator.radius_min_blocks", "1.0e+300"): "never enough blocks: the filter's radius "
                                                             "throughout (and unread with the encoders')",
}
"""(field, value) -> why it is a run, not an error."""

NAMED_AS = {
    "initial_offset": "initial offset",  # the workspace check's message
    "amplitude": "amplitude",
}
"""How a refusal names a field when not by its own name."""


def test_every_field_is_catalogued_and_no_entry_is_stale():
    names = {".".join(p) for p, *_ in LEAVES}
    # The walk finds the nested settings and every law's (not only the top level).
    assert {"sensors.noise", "simulator.accuracy", "control.law.q_scale", "control.law.estimator.confidence",
            "control.law.lambda_e", "motion.path_direction", "simulator.publish_every_time_step"} <= names
    assert {f for f, _ in MEANINGFUL} <= names
    assert len(CASES) >= 6 * len(LEAVES)


def _run(tmp_path, text, capsys):
    path = tmp_path / "s.yaml"
    path.write_text(text)
    rc = main(["simulate", "--scenario", str(path), "--out", str(tmp_path / "out")])
    return rc, capsys.readouterr().err.strip()


@pytest.mark.parametrize("path, tag, value", CASES)
def test_each_field_value_is_a_run_or_a_one_line_error_naming_it(path, tag, value, tmp_path, capsys):
    field = ".".join(path)
    rc, err = _run(tmp_path, _entry(path, tag, value), capsys)
    if (field, value) in MEANINGFUL:
        assert rc == 0, err
        return
    assert rc == 2, err
    assert len(err.splitlines()) == 1 and err.startswith("mami-drake: error: "), err
    leaf = path[-1]
    assert any(n in err for n in (leaf, leaf.replace("_", " "), NAMED_AS.get(leaf, leaf))), err


MALFORMED = [
    ("syntax", "control: [robust\n", "not valid YAML"),
    ("bad_indentation", "motion: {duration: 1}\n  seed: 2\n", "not valid YAML"),
    ("repeated_key", "motion: {duration: 1.0}\nmotion: {duration: 2.0}\n", "motion"),
    ("repeated_nested_key", "motion: {duration: 1.0, duration: 2.0}\n", "duration"),
    ("not_a_mapping", "- 1\n- 2\n", "mapping"),
    ("a_scalar_file", "42\n", "mapping"),
    ("unknown_field", "bogus: 1\n", "bogus"),
    ("unknown_group_field", "plant: {bogus: 1}\n", "bogus"),
    ("unknown_nested_field", "sensors: {bogus: 1}\n", "bogus"),
    ("unknown_law_field", "control: {law: !Robust {bogus: 1}}\n", "bogus"),
    ("unknown_estimator_field", "control: {law: !Adaptive {estimator: {bogus: 1}}}\n", "bogus"),
    ("settings_not_a_mapping", "sensors: 3\n", "sensors"),
    ("group_not_a_mapping", "motion: 3\n", "motion"),
    ("simulator_a_list", "simulator: [1, 2]\n", "simulator"),
    ("estimator_a_scalar", "control: {law: !Adaptive {estimator: 3}}\n", "estimator"),
    ("controller_a_number", "control: {law: 5}\n", "control.law"),
    ("controller_a_list", "control: {law: !Robust [1, 2]}\n", "control.law"),
    ("controller_unknown_tag", "control: {law: !Pid {}}\n", "!Pid"),
    ("scalar_field_a_list", "motion: {duration: [1, 2]}\n", "motion.duration"),
    ("scalar_field_a_mapping", "mechanism: {a: 1}\n", "mechanism"),
    ("list_field_a_mapping", "motion: {initial_offset: {a: 1}}\n", "motion.initial_offset"),
    ("list_of_lists", "motion: {initial_offset: [[0], [0], [0]]}\n", "motion.initial_offset"),
    ("the_flat_form", "duration: 1.0\n", "motion: {duration: ...}"),
]


@pytest.mark.parametrize("text, names", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_file_is_a_one_line_error(text, names, tmp_path, capsys):
    rc, err = _run(tmp_path, text, capsys)
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("mami-drake: error: "), err
    assert names in err


# One case per kind of field (a float, an optional float, an int, a string, a bool, a list, a
# nested settings field, a law's field, a nested law field) and a malformed file, through a real
# process: exit 2, one line naming the field, no traceback.
SUBPROCESS = [
    ("motion: {duration: -1}\n", "motion.duration"),
    ("limits: {torque_macro: .nan}\n", "limits.torque_macro"),
    ("seed: 1.0e+300\n", "seed"),
    ("plant: {kind: abc}\n", "plant.kind"),
    ("control: {hold_compensation: abc}\n", "control.hold_compensation"),
    ("motion: {initial_offset: [.inf, 0, 0]}\n", "motion.initial_offset"),
    ("sensors: {filter_time: 0}\n", "sensors.filter_time"),
    ("control: {law: !Robust {q_scale: abc}}\n", "control.law.q_scale"),
    ("control: {law: !Adaptive {estimator: {confidence: -1}}}\n", "confidence"),
    ("control: {law: !Robust {lambdas: 10}}\n", "control.law.lambdas"),
    ("simulator: {use_error_control: maybe}\n", "simulator.use_error_control"),
    ("motion: {duration: 1.0}\nmotion: {duration: 2.0}\n", "motion"),
    ("duration: 1.0\n", "motion: {duration: ...}"),
]


@pytest.mark.parametrize("text, names", SUBPROCESS, ids=[s[1] for s in SUBPROCESS])
def test_a_real_process_exits_2_with_one_line(text, names, tmp_path):
    path = tmp_path / "s.yaml"
    path.write_text(text)
    proc = subprocess.run(
        [sys.executable, "-m", "mami_drake.cli", "simulate", "--scenario", str(path), "--out", str(tmp_path / "o")],
        capture_output=True, text=True, timeout=300,
    )
    assert proc.returncode == 2, proc.stderr
    assert "Traceback" not in proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mami-drake: error: ") and names in lines[0], proc.stderr
    assert not (tmp_path / "o").exists()
