"""Meshcat animation of a run, saved as one self-contained HTML page.

Meshcat serves on localhost (no network needed). :func:`start_meshcat` starts it,
:func:`~mami_drake.simulation.simulate` records the run when given the Meshcat, and
:func:`write_html` writes ``Meshcat.StaticHtml()``: a page that replays the recording
offline, with its three.js code inlined.
"""

from __future__ import annotations

from pathlib import Path

__all__ = ["start_meshcat", "write_html"]


def start_meshcat():
    """A Meshcat server on a free localhost port."""
    from pydrake.geometry import Meshcat, MeshcatParams

    params = MeshcatParams()
    params.host = "localhost"
    params.port = 0  # any free port
    meshcat = Meshcat(params)
    # A top view suits the planar mechanism.
    meshcat.Set2dRenderMode(xmin=-2.2, xmax=2.2, ymin=-1.8, ymax=2.4)
    return meshcat


def write_html(meshcat, path: str | Path) -> Path:
    """Writes the recorded animation as one self-contained HTML file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(meshcat.StaticHtml())
    return path
