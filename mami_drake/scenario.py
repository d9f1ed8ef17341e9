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
    data = _parse(text, where)
    problem = _structure_problem(data)
    if problem:
        raise ScenarioError(f"{where}: {problem}")
    try:
        text = _tag_plain_controller(text)
    except ScenarioError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    try:
        raw = yaml_load_typed(schema=_ScenarioYaml, data=text)
    except Exception as exc:  # yaml's, ValueError or RuntimeError: find the field
        raise ScenarioError(f"{where}: {_explain(data, exc)}") from None
    try:
        return _from_twin(raw, Scenario)
    except (ValueError, TypeError, OverflowError) as exc:
        raise ScenarioError(f"{where}: {_first_line(exc)}") from None


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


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


def _as_number(value):
    """PyYAML reads ``1e-3`` (no dot) as a string; Drake's loader reads it as a float."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _tagged_loader():
    """A PyYAML SafeLoader that keeps ``!Tag`` nodes as (tag, value) pairs and refuses a
    mapping that repeats a key (PyYAML and Drake would keep the last one silently)."""
    import yaml

    class Loader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):
            if isinstance(node, yaml.MappingNode):
                keys = [self.construct_object(k, deep=True) for k, _ in node.value]
                repeated = sorted({str(k) for k in keys if keys.count(k) > 1})
                if repeated:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"field(s) {repeated} given more than once", node.start_mark
                    )
            return super().construct_mapping(node, deep=deep)

    def tagged(loader, suffix, node):
        if isinstance(node, yaml.MappingNode):
            value = loader.construct_mapping(node, deep=True)
        elif isinstance(node, yaml.SequenceNode):
            value = loader.construct_sequence(node, deep=True)
        else:
            value = loader.construct_scalar(node)
        return ("!" + suffix, value)

    Loader.add_multi_constructor("!", tagged)
    return Loader


def _parse(text: str, where: str):
    """The YAML text as plain Python data (tags kept), or a ScenarioError for bad YAML."""
    import yaml

    try:
        return yaml.load(text, Loader=_tagged_loader())  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        raise ScenarioError(f"{where}: not valid YAML: " + " ".join(lines[:3])) from None


def _law_names() -> tuple[str, str]:
    from mami_drake.control.laws import LAWS

    return ", ".join(LAWS), ", ".join(f"!{cls.__name__}" for cls in LAWS.values())


def _controller_mapping(value):
    """(settings class, mapping) of a controller entry, or an error message."""
    from mami_drake.control.laws import LAWS, Robust

    names, tags = _law_names()
    if isinstance(value, str):
        if value not in LAWS:
            return f"field 'controller': unknown controller {value!r}; choose from {names}"
        return LAWS[value], {}
    if isinstance(value, dict):  # untagged: the union's first member
        return Robust, value
    if isinstance(value, tuple):
        tag, mapping = value
        by_tag = {cls.__name__: cls for cls in LAWS.values()}
        if tag[1:] not in by_tag:
            return f"field 'controller' has an unknown tag {tag}; choose from {tags}"
        if mapping in ("", None):
            mapping = {}
        if not isinstance(mapping, dict):
            return f"field 'controller' ({tag}) must be a mapping of the law's settings, got {mapping!r}"
        return by_tag[tag[1:]], mapping
    return f"field 'controller' must be a law's name ({names}) or a tagged mapping ({tags}), got {value!r}"


def _structure_problem(data) -> str | None:
    """What is wrong with the shape of the file (before any value is read), or None: not a
    mapping, an unknown field, a nested settings field that is not a mapping, a list field
    that is not a list, a single-value field given a list or a mapping."""
    if not isinstance(data, dict):
        return f"expected a mapping of scenario fields, got {type(data).__name__}"
    return _mapping_problem(data, Scenario, "", "")


def _mapping_problem(data: dict, cls, prefix: str, note: str) -> str | None:
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(str(k) for k in data if k not in known)
    if unknown:
        where = f"field '{prefix[:-1]}'{note} has " if prefix else ""
        return f"{where}unknown field(s) {unknown}; known fields: {sorted(known)}"
    for key, value in data.items():
        name, tp = prefix + key, hints[key]
        if cls is Scenario and key == "controller":
            found = _controller_mapping(value)
            if isinstance(found, str):
                return found
            law, mapping = found
            problem = _mapping_problem(mapping, law, "controller.", f" (!{law.__name__})")
        elif dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                return (
                    f"field '{name}'{note} must be a mapping of {tp.__name__} fields "
                    f"({', '.join(f.name for f in dataclasses.fields(tp))}), got {value!r}"
                )
            problem = _mapping_problem(value, tp, name + ".", note)
        elif typing.get_origin(tp) is tuple:
            problem = None
            if not isinstance(value, list):
                problem = f"field '{name}'{note} must be a list of numbers, got {value!r}"
        else:
            problem = None
            if isinstance(value, (list, dict, tuple)):
                problem = f"field '{name}'{note} must be a single value, got {value!r}"
        if problem:
            return problem
    return None


def _leaves(data: dict, cls, path: tuple):
    """(path, value, tag) of every value in the (well-shaped) data, depth first."""
    hints = typing.get_type_hints(cls)
    for key, value in data.items():
        tp = hints[key]
        if cls is Scenario and key == "controller":
            law, mapping = _controller_mapping(value)
            for sub, v, _ in _leaves(mapping, law, ("controller",)):
                yield sub, v, f"!{law.__name__}"
        elif dataclasses.is_dataclass(tp):
            yield from _leaves(value, tp, (*path, key))
        else:
            yield (*path, key), value, None


def _single_entry(path: tuple, value, tag: str | None) -> str:
    """The YAML text that sets only ``path`` (nested mappings, the controller's tag)."""
    import yaml

    value = [_as_number(v) for v in value] if isinstance(value, list) else _as_number(value)
    text = yaml.safe_dump({path[-1]: value}, default_flow_style=True).strip()
    for i, key in reversed(list(enumerate(path[:-1]))):
        if i == 0 and tag is not None:
            text = f"{tag} {text}"
        text = f"{{{key}: {text}}}"
    return text[1:-1] + "\n"


def _explain(data: dict, exc: Exception) -> str:
    """Names the offending field: each value is loaded on its own."""
    for path, value, tag in _leaves(data, Scenario, ()):
        try:
            yaml_load_typed(schema=_ScenarioYaml, data=_single_entry(path, value, tag))
        except Exception as fexc:
            note = f" ({tag})" if tag else ""
            return f"field '{'.'.join(path)}'{note} has a bad value {value!r}: {_first_line(fexc)}"
    return _first_line(exc)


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
