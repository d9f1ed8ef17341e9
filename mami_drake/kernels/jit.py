"""How the project compiles: numba's ``njit`` with its cache in a directory of its own, the
kernels' status codes, and :func:`specialize` (one compiled entry point per law).

The cache directory
    numba caches a compiled function next to its source (``__pycache__``) unless
    ``NUMBA_CACHE_DIR`` says otherwise, and it checks only the source file of the function it
    loads, not the files of the functions that one calls. Both bite: a non-editable install
    leaves cache files in site-packages that an editable install of the same checkout then
    loads against other sources (``ImportError: cannot import name 'warm_up'``), and a kernel
    split over modules could load a stale compiled callee after an edit. So the cache lives
    outside the package, under the user's cache directory (``$XDG_CACHE_HOME`` or
    ``~/.cache``; ``MAMI_DRAKE_CACHE_DIR`` overrides it), in a subdirectory named by a hash of
    the package's *compiled sources* (:func:`compiled_sources`): every module that defines a
    compiled function, and every package module those import, at any depth. A compiled
    function can only reach what its module's globals hold, and those come from its own text
    or from an import, so an edit that can change a kernel gives a fresh directory, while an
    edit to the CLI, a study or the verification leaves the compiled kernels where they are.
    The installed and the editable copy of a checkout never load each other's files: under
    ``NUMBA_CACHE_DIR`` numba keeps each source file's entries in a subdirectory named after
    that file's full path, and its index records the file's timestamp. It is set
    here, before numba is imported (and on numba's config too, should numba already be
    imported).

One entry point per law
    A law's kernel is a plain array function in the law's own module. numba caches a function
    that calls another through a global name, but not one that receives a compiled function
    as an argument (its cache index cannot key it). :func:`specialize` therefore makes, from
    one template (the control period, written once in :mod:`mami_drake.control.period`), a
    copy whose global ``LAW`` is the law's kernel, named after the law so that its cache
    entry is its own: the registry, not an id if-chain, says which law a period runs.
"""

from __future__ import annotations

import hashlib
import os
import re
import sys
import types
from pathlib import Path

__all__ = [
    "cache_directory",
    "compiled_sources",
    "interpreted",
    "is_cached",
    "njit",
    "specialize",
    "source_hash",
    "OK",
    "CLOSURE_NO_CONVERGENCE",
    "CLOSURE_SINGULAR",
    "CLOSURE_STALLED",
    "NON_FINITE",
    "SINGULAR_JACOBIAN",
    "ASSUMPTION_VIOLATION",
    "NOT_POSITIVE_DEFINITE",
    "BAD_ESTIMATE",
]

_PACKAGE = Path(__file__).resolve().parents[1]


_COMPILES = re.compile(r"\bnjit\b|\bspecialize\(")


def _module_files(package: Path) -> dict[str, Path]:
    """Every module of ``package`` by its dotted name (a package by its own name)."""
    files = {}
    for path in package.rglob("*.py"):
        parts = (package.name, *path.relative_to(package).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        files[".".join(parts)] = path
    return files


_FROM_IMPORT = re.compile(r"^[ \t]*from[ \t]+([\w.]+)[ \t]+import[ \t]+(\([^)]*\)|[^\n]*)", re.MULTILINE)
_IMPORT = re.compile(r"^[ \t]*import[ \t]+([^\n]+)", re.MULTILINE)


def _imported_modules(text: str, package: str, files: dict[str, Path]) -> set[str]:
    """The package modules that the source ``text`` imports anywhere (function-local imports
    too), with the packages above each (their ``__init__`` runs on import). A regular
    expression over the text, not a parse: an import-like line inside a string only adds a
    file to the hash, which is the safe side."""
    found = set()
    for module, names in _FROM_IMPORT.findall(text):
        found.add(module)
        for name in re.sub(r"#[^\n]*", "", names).strip("()").split(","):
            if name.split():
                found.add(f"{module}.{name.split()[0]}")
    for names in _IMPORT.findall(text):
        found.update(name.split()[0] for name in names.split(",") if name.split())
    modules = set()
    for name in found:
        parts = name.split(".")
        if parts[0] != package:
            continue
        modules.update(m for m in (".".join(parts[:i]) for i in range(1, len(parts) + 1)) if m in files)
    return modules


def compiled_sources(package: Path | None = None) -> list[Path]:
    """The source files a compiled kernel can depend on, sorted: each module whose text uses
    ``njit`` or :func:`specialize`, and every package module imported from those, at any
    depth (a module-level or function-local import alike)."""
    package = _PACKAGE if package is None else package
    files = _module_files(package)
    texts = {name: path.read_text(encoding="utf-8") for name, path in files.items()}
    pending = [name for name, text in texts.items() if _COMPILES.search(text)]
    seen: set[str] = set()
    while pending:
        name = pending.pop()
        if name not in seen:
            seen.add(name)
            pending.extend(_imported_modules(texts[name], package.name, files) - seen)
    return sorted(files[name] for name in seen)


def source_hash() -> str:
    """The first 16 hex digits of the SHA-256 of the compiled sources (:func:`compiled_sources`):
    each file's path relative to the package and its bytes, in sorted order."""
    h = hashlib.sha256()
    for path in compiled_sources():
        h.update(path.relative_to(_PACKAGE).as_posix().encode())
        h.update(b"\0")
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()[:16]


def cache_directory() -> Path:
    """Where numba caches this package's kernels (see the module docstring)."""
    base = os.environ.get("MAMI_DRAKE_CACHE_DIR")
    if base:
        root = Path(base)
    else:
        xdg = os.environ.get("XDG_CACHE_HOME")
        root = (Path(xdg) if xdg else Path.home() / ".cache") / "mami-drake"
    return root / f"numba-{source_hash()}"


def _configure_cache() -> Path:
    directory = cache_directory()
    os.environ["NUMBA_CACHE_DIR"] = str(directory)
    numba = sys.modules.get("numba")
    if numba is not None:  # imported before us: its config has read the environment already
        numba.config.CACHE_DIR = str(directory)
    return directory


CACHE_DIRECTORY = _configure_cache()
"""The directory numba caches the kernels in (set at import, before numba's)."""

from numba import njit as _njit  # noqa: E402 - after NUMBA_CACHE_DIR is set


def njit(*args, **kwargs):
    """numba's njit with numpy's error model: a division by zero gives inf or NaN (caught by
    the status checks) instead of raising inside compiled code, and loops need no checks."""
    kwargs.setdefault("error_model", "numpy")
    return _njit(*args, **kwargs)


def specialize(template, name: str, inline: bool = False, **bindings):
    """``template`` (a plain Python function) compiled with its globals ``bindings`` bound
    (e.g. ``LAW=robust_kernel``), cached under ``template``'s name + ``__`` + ``name``;
    ``inline``: numba ``inline="always"`` (inlined into its compiled callers, see
    docs/compiled_kernels.md).

    ``template.py_func`` of the result is the bound Python function (the interpreted text)."""
    if not name.isidentifier():
        raise ValueError(f"a specialization's name must be an identifier, got {name!r}")
    g = dict(template.__globals__)
    g.update(bindings)
    fn = types.FunctionType(template.__code__, g, f"{template.__name__}__{name}", template.__defaults__,
                            template.__closure__)
    fn.__qualname__ = f"{template.__qualname__}__{name}"
    fn.__module__ = template.__module__
    fn.__doc__ = template.__doc__
    return njit(cache=True, inline="always")(fn) if inline else njit(cache=True)(fn)


def is_cached(dispatcher) -> bool | None:
    """Whether numba's on-disk cache holds ``dispatcher`` (an ``njit(cache=True)`` function)
    for the current sources: its index file exists (None: numba's layout unknown, cannot tell).
    A per-law period (:func:`specialize`) has an index of its own, so this says whether that
    law would compile."""
    try:
        return os.path.exists(dispatcher._cache._cache_file._index_path)
    except Exception:  # noqa: BLE001 - numba's private layout changed: no answer, not an error
        return None


def interpreted(function, _memo=None):
    """``function`` (a compiled kernel) as plain Python all the way down: its ``py_func`` with
    every compiled function it calls through a global replaced, recursively, by its own
    interpreted form. The tests compare a kernel's compilation with this interpretation of
    the same text."""
    from numba.core.registry import CPUDispatcher

    memo = {} if _memo is None else _memo
    if id(function) in memo:
        return memo[id(function)]
    py = function.py_func
    g = dict(py.__globals__)
    fn = types.FunctionType(py.__code__, g, py.__name__, py.__defaults__, py.__closure__)
    memo[id(function)] = fn
    for name in py.__code__.co_names:
        value = g.get(name)
        if isinstance(value, CPUDispatcher):
            g[name] = interpreted(value, memo)
    return fn


# Status codes of the kernels (0: success). Failures are not raised inside compiled code: a
# function returns one of these and the Python caller raises the error with its full message.
OK = 0
CLOSURE_NO_CONVERGENCE = 1
CLOSURE_SINGULAR = 2
CLOSURE_STALLED = 3
NON_FINITE = 4
SINGULAR_JACOBIAN = 5
ASSUMPTION_VIOLATION = 6
NOT_POSITIVE_DEFINITE = 7
BAD_ESTIMATE = 8
