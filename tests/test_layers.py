"""The package's layers: no import runs from a lower layer to a higher one, and none closes a cycle.

Every ``import`` and ``from ... import`` of every module of ``mami_drake`` is read with
:mod:`ast`, function-local ones included (a function-local import is still a dependency: it
only moves the failure from import time to call time). Each module belongs to the first
entry of :data:`LAYERS` that is its name or a package above it; a module may import its
own layer and the layers below. Cycles are looked for between modules (``studies.runner``
and ``studies.workers`` importing each other is a cycle even though both are one layer).

A new top-level module or subpackage must be given a layer here: the test names it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import mami_drake

PACKAGE = Path(mami_drake.__file__).resolve().parent

LAYERS: tuple[tuple[str, ...], ...] = (
    # lowest first; the entries of one tuple are one layer (they may import each other, without cycles)
    ("mami_drake.resources", "mami_drake.kernels"),
    ("mami_drake.mechanisms",),
    ("mami_drake.plants", "mami_drake.trajectories", "mami_drake.motions"),  # motions: the planned motions
    ("mami_drake.control",),
    ("mami_drake.controller", "mami_drake.warmup"),
    ("mami_drake.scenario",),
    ("mami_drake.diagram",),
    ("mami_drake.log", "mami_drake.metrics", "mami_drake.endpoint_metrics"),
    ("mami_drake.run",),
    ("mami_drake.simulation",),
    ("mami_drake.robot",),  # the two processes over LCM (docs/robot.md)
    ("mami_drake.analysis",),
    ("mami_drake.verification", "mami_drake.viz"),
    ("mami_drake.studies",),
    ("mami_drake.cli",),
    ("mami_drake",),  # the package's own __init__: the public names
)


def modules() -> dict[str, Path]:
    """Dotted name -> file of every module of the package (a package by its ``__init__``)."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = ("mami_drake", *path.relative_to(PACKAGE).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _resolve(name: str, known) -> str | None:
    """The module an imported name lives in: ``a.b.c`` itself, else its package ``a.b``."""
    while name and name not in known:
        name = name.rpartition(".")[0]
    return name or None


def imports(known: dict[str, Path]) -> dict[str, set[tuple[str, int]]]:
    """module -> {(imported module, line)} for every import of the package, at any depth."""
    out = {}
    for module, path in known.items():
        found = set()
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = node.module or ""
                if node.level:  # relative: from the module's package
                    anchor = module.split(".")
                    anchor = anchor if is_package else anchor[:-1]
                    anchor = anchor[: len(anchor) - (node.level - 1)]
                    base = ".".join([*anchor, base] if base else anchor)
                targets = [f"{base}.{a.name}" for a in node.names]
            else:
                continue
            for target in targets:
                if target == "mami_drake" or target.startswith("mami_drake."):
                    resolved = _resolve(target, known)
                    if resolved is not None and resolved != module:
                        found.add((resolved, node.lineno))
        out[module] = found
    return out


def layer_of(module: str) -> int | None:
    """The index in LAYERS of the most specific entry that is ``module`` or a package above it."""
    best, best_len = None, -1
    for i, entries in enumerate(LAYERS):
        for entry in entries:
            if (module == entry or module.startswith(entry + ".")) and len(entry) > best_len:
                best, best_len = i, len(entry)
    return best


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each sorted."""
    index, low, on_stack, stack, found = {}, {}, set(), [], []
    counter = [0]

    def visit(v):
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


@pytest.fixture(scope="module")
def graph():
    known = modules()
    return known, imports(known)


def test_every_module_has_a_layer(graph):
    known, _ = graph
    missing = sorted(m for m in known if layer_of(m) is None)
    assert not missing, f"modules without a layer (add them to LAYERS in {Path(__file__).name}): {missing}"


def test_no_import_runs_upward(graph):
    known, edges = graph
    upward = []
    for module, targets in sorted(edges.items()):
        here = layer_of(module)
        for target, line in sorted(targets):
            there = layer_of(target)
            if here is not None and there is not None and there > here:
                upward.append(f"{known[module].relative_to(PACKAGE.parent)}:{line}: {module} imports {target}")
    assert not upward, "imports from a lower layer to a higher one:\n" + "\n".join(upward)


def test_no_import_cycle(graph):
    _, edges = graph
    found = cycles({m: {t for t, _ in targets} for m, targets in edges.items()})
    assert not found, f"import cycles between modules: {found}"


def test_the_checks_see_what_they_check():
    """The parser finds a function-local import, an upward one is flagged, a cycle is found."""
    known = modules()
    edges = imports(known)
    # the sampled controller imports the mechanism interface at module level.
    assert any(t == "mami_drake.mechanisms.base" for t, _ in edges["mami_drake.control.sampled"])
    # the CLI's imports are all function-local (fast --help): they must be seen too.
    assert any(t.startswith("mami_drake.studies") for t, _ in edges["mami_drake.cli"])
    assert layer_of("mami_drake.kernels.jit") < layer_of("mami_drake.control.sampled")
    assert layer_of("mami_drake.mechanisms.parallel.dynamics") == layer_of("mami_drake.mechanisms")
    assert cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert cycles({"a": {"b"}, "b": set()}) == []
