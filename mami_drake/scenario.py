"""Scenarios as YAML files, loaded with pydrake's ``yaml_load_typed``.

A scenario file holds any subset of the fields of
:class:`~mami_drake.simulation.Scenario` (the rest keep their defaults)::

    controller: robust
    payload_error: 0.2
    q_scale: 1.0e4
    lambdas: [10, 10, 10, 5, 5, 5]

``Scenario`` is frozen, and ``yaml_load_typed`` fills an object field by field, so
the file is read into a mutable twin of ``Scenario`` (same fields, same types, same
defaults) and then validated by constructing the frozen ``Scenario``. A bad file gets
a ``ScenarioError`` naming the file and the field.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path

from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from .simulation import Scenario

__all__ = ["ScenarioError", "load_scenario", "dump_scenario", "paper_scenario_path"]


class ScenarioError(ValueError):
    """A scenario file is missing, malformed, or has a bad field."""


def _yaml_type(tp):
    origin = typing.get_origin(tp)
    if origin is tuple:
        (arg, *_) = typing.get_args(tp)
        return list[arg]
    return tp


def _mutable_twin():
    hints = typing.get_type_hints(Scenario)
    fields = []
    for f in dataclasses.fields(Scenario):
        tp = _yaml_type(hints[f.name])
        default = f.default
        if isinstance(default, tuple):
            fields.append((f.name, tp, dataclasses.field(default_factory=lambda d=default: list(d))))
        else:
            fields.append((f.name, tp, dataclasses.field(default=default)))
    return dataclasses.make_dataclass("ScenarioYaml", fields)


_ScenarioYaml = _mutable_twin()


def _to_scenario(raw) -> Scenario:
    values = {f.name: getattr(raw, f.name) for f in dataclasses.fields(Scenario)}
    for k, v in values.items():
        if isinstance(v, list):
            values[k] = tuple(v)
    return Scenario(**values)


def load_scenario(path: str | Path) -> Scenario:
    """The Scenario in a YAML file.

    Raises:
        ScenarioError: the file is missing, is not YAML, has an unknown field, or a
            field has a bad value; the message names the file and the field.
    """
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"scenario file not found: {path}")
    text = path.read_text()
    if _is_blank(text):  # an empty file (or only comments) is the default scenario
        return Scenario()
    try:
        raw = yaml_load_typed(schema=_ScenarioYaml, data=text)
    except Exception as exc:  # yaml's, ValueError or RuntimeError: find the field
        raise ScenarioError(f"{path}: {_explain(text, exc)}") from None
    try:
        return _to_scenario(raw)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"{path}: {exc}") from None


def _is_blank(text: str) -> bool:
    return all(not line.strip() or line.lstrip().startswith("#") for line in text.splitlines())


def _list_fields() -> set[str]:
    hints = typing.get_type_hints(Scenario)
    return {f.name for f in dataclasses.fields(Scenario) if typing.get_origin(hints[f.name]) is tuple}


def _as_number(value):
    """PyYAML reads ``1e-3`` (no dot) as a string; Drake's loader reads it as a float."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _explain(text: str, exc: Exception) -> str:
    """Names the offending field: each top-level entry is loaded on its own."""
    import yaml

    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as yexc:
        first = str(yexc).splitlines()
        return "not valid YAML: " + " ".join(s.strip() for s in first[:3])
    if not isinstance(data, dict):
        return f"expected a mapping of scenario fields, got {type(data).__name__}"
    known = {f.name for f in dataclasses.fields(Scenario)}
    unknown = sorted(set(data) - known)
    if unknown:
        return f"unknown field(s) {unknown}; known fields: {sorted(known)}"
    lists = _list_fields()
    for key, value in data.items():
        if key in lists and not isinstance(value, list):
            return f"field '{key}' must be a list of numbers, got {value!r}"
        value = [_as_number(v) for v in value] if isinstance(value, list) else _as_number(value)
        try:
            yaml_load_typed(schema=_ScenarioYaml, data=yaml.safe_dump({key: value}))
        except Exception as fexc:
            return f"field '{key}' has a bad value {value!r}: {str(fexc).splitlines()[0]}"
    return str(exc).splitlines()[0]


def dump_scenario(scenario: Scenario) -> str:
    """YAML text of a scenario (loadable by :func:`load_scenario`)."""
    raw = _ScenarioYaml(
        **{
            f.name: (list(v) if isinstance(v := getattr(scenario, f.name), tuple) else v)
            for f in dataclasses.fields(Scenario)
        }
    )
    return yaml_dump_typed(raw)


def paper_scenario_path() -> Path:
    """The shipped scenario of the paper's simulation (section 3.4)."""
    from .model import models_dir

    return models_dir() / "scenarios" / "paper.yaml"
