"""Scenarios as YAML files, loaded with pydrake's ``yaml_load_typed``.

A scenario file holds any subset of the fields of
:class:`~mami_drake.simulation.Scenario` (the rest keep their defaults). The controller
is a tagged union: its YAML tag names the law's settings class, its mapping any subset
of that law's settings::

    mechanism: parallel
    controller: !Robust
      q_scale: 1.0e4
      bounds: interval
    payload_error: 0.2
    simulator: {accuracy: 1.0e-8}

``Scenario`` and the settings are frozen, and ``yaml_load_typed`` fills an object field
by field, so the file is read into mutable twins (same names, fields, types and defaults;
nested dataclasses and the union's members are twinned too) and then validated by
constructing the frozen objects. A bad file gets a ``ScenarioError`` naming the file and
the field.
"""

from __future__ import annotations

import dataclasses
import functools
import re
import typing
from pathlib import Path

from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed

from mami_drake.simulation import Scenario

__all__ = ["ScenarioError", "load_scenario", "dump_scenario", "paper_scenario_path"]


class ScenarioError(ValueError):
    """A scenario file is missing, malformed, or has a bad field."""


def _twin_type(tp):
    """The YAML-loadable type of a field type: tuples become lists, frozen dataclasses
    (also inside a Union) their mutable twins."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        (arg, *_) = typing.get_args(tp)
        return list[arg]
    if origin is typing.Union:
        args = typing.get_args(tp)
        if type(None) in args:  # Optional[x]
            return tp
        return typing.Union[tuple(_twin_type(a) for a in args)]  # noqa: UP007
    if dataclasses.is_dataclass(tp):
        return _twin(tp)
    return tp


@functools.cache
def _twin(cls):
    """A mutable dataclass with ``cls``'s name, fields, types and defaults."""
    hints = typing.get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        tp = _twin_type(hints[f.name])
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            fields.append((f.name, tp, dataclasses.field(default_factory=lambda d=default: _to_twin(d))))
        elif isinstance(default, tuple):
            fields.append((f.name, tp, dataclasses.field(default_factory=lambda d=default: list(d))))
        else:
            fields.append((f.name, tp, dataclasses.field(default=default)))
    return dataclasses.make_dataclass(cls.__name__, fields)


_ORIGINALS: dict[str, type] = {}


def _to_twin(obj):
    cls = type(obj)
    _ORIGINALS[cls.__name__] = cls
    values = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            v = _to_twin(v)
        elif isinstance(v, tuple):
            v = list(v)
        values[f.name] = v
    return _twin(cls)(**values)


def _from_twin(raw, cls):
    """The frozen object of ``cls`` (or of the union member named like ``raw``'s class)."""
    if not dataclasses.is_dataclass(cls):
        cls = _ORIGINALS[type(raw).__name__]
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        v = getattr(raw, f.name)
        tp = hints[f.name]
        if dataclasses.is_dataclass(v):
            target = tp if dataclasses.is_dataclass(tp) else _member_named(tp, type(v).__name__)
            v = _from_twin(v, target)
        elif isinstance(v, list):
            v = tuple(v)
        values[f.name] = v
    return cls(**values)


def _member_named(tp, name: str):
    for arg in typing.get_args(tp):
        if getattr(arg, "__name__", None) == name:
            return arg
    raise KeyError(name)


def _register_union_members():
    hints = typing.get_type_hints(Scenario)
    for f in dataclasses.fields(Scenario):
        tp = hints[f.name]
        for arg in (typing.get_args(tp) if typing.get_origin(tp) is typing.Union else (tp,)):
            if dataclasses.is_dataclass(arg):
                _ORIGINALS[arg.__name__] = arg


_register_union_members()
_ScenarioYaml = _twin(Scenario)


def load_scenario(path: str | Path) -> Scenario:
    """The Scenario in a YAML file.

    Raises:
        ScenarioError: the file is missing, is not YAML, has an unknown field, or a
            field has a bad value; the message names the file and the field.
    """
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"scenario file not found: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"cannot read scenario file {path}: {exc}") from None
    return scenario_from_text(text, where=str(path))


def scenario_from_text(text: str, *, where: str = "<scenario>") -> Scenario:
    """The Scenario in YAML text (see :func:`load_scenario`)."""
    if _is_blank(text):  # an empty file (or only comments) is the default scenario
        return Scenario()
    try:
        text = _tag_plain_controller(text)
    except ScenarioError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    try:
        raw = yaml_load_typed(schema=_ScenarioYaml, data=text)
    except Exception as exc:  # yaml's, ValueError or RuntimeError: find the field
        raise ScenarioError(f"{where}: {_explain(text, exc)}") from None
    try:
        return _from_twin(raw, Scenario)
    except (ValueError, TypeError) as exc:
        raise ScenarioError(f"{where}: {exc}") from None


_PLAIN_CONTROLLER = re.compile(r"^controller:[ \t]*([A-Za-z_][A-Za-z0-9_]*)[ \t]*(#.*)?$", re.MULTILINE)


def _tag_plain_controller(text: str) -> str:
    """``controller: robust`` (a law's name) means that law's default settings: ``!Robust {}``.

    An unknown name is left as it is, for the loader to refuse naming the field.
    """
    from mami_drake.control.laws import LAWS

    def tag(match):
        name = match.group(1)
        if name not in LAWS:
            raise ScenarioError(
                f"field 'controller': unknown controller {name!r}; choose from {', '.join(LAWS)}"
            )
        return f"controller: !{LAWS[name].__name__} {{}}"

    return _PLAIN_CONTROLLER.sub(tag, text)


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


def _tagged_loader():
    """A PyYAML SafeLoader that keeps ``!Tag`` mappings as (tag, mapping) pairs."""
    import yaml

    class Loader(yaml.SafeLoader):
        pass

    def tagged(loader, suffix, node):
        return ("!" + suffix, loader.construct_mapping(node) if isinstance(node, yaml.MappingNode) else None)

    Loader.add_multi_constructor("!", tagged)
    return Loader


def _explain(text: str, exc: Exception) -> str:
    """Names the offending field: each top-level entry is loaded on its own."""
    import yaml

    try:
        data = yaml.load(text, Loader=_tagged_loader())  # noqa: S506 (a SafeLoader subclass)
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
    first_line = str(exc).splitlines()[0]
    for key, value in data.items():
        if key in lists and not isinstance(value, list):
            return f"field '{key}' must be a list of numbers, got {value!r}"
        if key == "controller":
            from mami_drake.control.laws import LAWS

            tags = ", ".join(f"!{cls.__name__}" for cls in LAWS.values())
            if not isinstance(value, tuple):
                return (
                    f"field 'controller' must be a law's name ({', '.join(LAWS)}) or a tagged mapping "
                    f"({tags}), got {value!r}"
                )
            if value[0][1:] not in {cls.__name__ for cls in LAWS.values()}:
                return f"field 'controller' has an unknown tag {value[0]}; choose from {tags}"
            return f"field 'controller' ({value[0]}) has a bad value: {first_line}"
        value = [_as_number(v) for v in value] if isinstance(value, list) else _as_number(value)
        try:
            yaml_load_typed(schema=_ScenarioYaml, data=yaml.safe_dump({key: value}))
        except Exception as fexc:
            return f"field '{key}' has a bad value {value!r}: {str(fexc).splitlines()[0]}"
    return first_line


def dump_scenario(scenario: Scenario) -> str:
    """YAML text of a scenario (loadable by :func:`load_scenario`)."""
    text = yaml_dump_typed(_to_twin(scenario))
    # Drake writes no tag for the union's first member; write it always, for the reader.
    tag = f"controller: !{type(scenario.controller).__name__}"
    return re.sub(r"^controller:(?=\n)", tag, text, count=1, flags=re.MULTILINE)


def paper_scenario_path() -> Path:
    """The shipped scenario of the paper's simulation (section 3.4)."""
    from mami_drake.resources import models_dir

    return models_dir() / "scenarios" / "paper.yaml"
