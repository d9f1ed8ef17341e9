"""The simulation diagram as a picture: Drake's Graphviz text drawn by ``dot``.

``build_diagram(scenario).diagram.GetGraphvizString(max_depth=1)`` names every system
of a run (the paper's trajectory, the controller, the plant with its scene graph and
the loggers) and every connection; ``max_depth=1`` keeps the plant and the scene graph
as single boxes. :func:`draw_diagram` renders it with Graphviz's ``dot`` (Debian package
``graphviz``) to SVG or PNG; ``mami-drake diagram --out FILE`` is the command line.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

__all__ = ["FORMATS", "diagram_dot", "draw_diagram"]

FORMATS = ("svg", "png", "pdf", "dot")
"""Output formats, chosen by the file suffix (``dot`` writes the Graphviz text itself)."""


def diagram_dot(scenario=None, *, max_depth: int = 1) -> str:
    """Graphviz text of the simulation diagram of ``scenario`` (default: the paper's)."""
    from mami_drake.simulation import Scenario, build_diagram

    scenario = scenario if scenario is not None else Scenario()
    built = build_diagram(scenario)
    return built.diagram.GetGraphvizString(max_depth=max_depth)


def _format_of(path: Path) -> str:
    fmt = path.suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ValueError(f"cannot tell the picture format of {path}: its suffix must be one of "
                         + ", ".join(f".{f}" for f in FORMATS))
    return fmt


def draw_diagram(out, scenario=None, *, max_depth: int = 1, dpi: int = 96) -> Path:
    """Draws the simulation diagram to ``out`` (.svg, .png, .pdf or .dot); returns the path.

    Raises:
        ValueError: the suffix of ``out`` is not a known format, or ``max_depth`` < 1.
        FileNotFoundError: Graphviz's ``dot`` is not on PATH (install ``graphviz``).
        RuntimeError: ``dot`` failed (its first line of stderr is in the message).
    """
    out = Path(out)
    fmt = _format_of(out)
    if max_depth < 1:
        raise ValueError(f"max_depth must be at least 1, got {max_depth}")
    text = diagram_dot(scenario, max_depth=max_depth)
    out.parent.mkdir(parents=True, exist_ok=True)
    if fmt == "dot":
        out.write_text(text)
        return out
    dot = shutil.which("dot")
    if dot is None:
        raise FileNotFoundError("Graphviz 'dot' is not on PATH: install graphviz (apt-get install graphviz)")
    args = [dot, f"-T{fmt}", "-o", str(out)]
    if fmt == "png":
        args.insert(1, f"-Gdpi={dpi}")
    proc = subprocess.run(args, input=text, text=True, capture_output=True, check=False)
    if proc.returncode != 0:
        first = (proc.stderr.strip().splitlines() or ["(no message)"])[0]
        raise RuntimeError(f"dot -T{fmt} failed (exit {proc.returncode}): {first}")
    return out
