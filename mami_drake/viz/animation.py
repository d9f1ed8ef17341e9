"""Meshcat animation of a run, saved as one self-contained HTML page.

Meshcat serves on localhost (no network needed). :func:`start_meshcat` starts it,
:func:`~mami_drake.simulation.simulate` records the run when given the Meshcat, and
:func:`write_html` writes ``Meshcat.StaticHtml()``: a page that replays the recording
offline, with its three.js code inlined.

The mechanism moves in the horizontal x-y plane. Meshcat's 2D render mode looks along
+y by default (the x-z plane of a planar robot in a vertical plane), which shows the
mechanism edge-on as a line; :func:`start_meshcat` therefore puts its orthographic
camera above the plane, looking down -z, with +x to the right and +y up on the page.
``tests/test_animation.py`` checks a headless-Chromium screenshot of the page for the
plate's and the links' colours.
"""

from __future__ import annotations

import math
from pathlib import Path

__all__ = ["start_meshcat", "write_html", "TOP_VIEW_BOX"]

TOP_VIEW_BOX = (-2.8, 2.8, -1.8, 2.4)
"""(xmin, xmax, ymin, ymax) [m] of the top view: the base circle (radius 1.6 m) with
its elbows, in a 4:3 box (the page keeps the height and widens to the window)."""


def start_meshcat(box: tuple[float, float, float, float] = TOP_VIEW_BOX):
    """A Meshcat server on a free localhost port, set up as a top view of the plane."""
    from pydrake.geometry import Meshcat, MeshcatParams
    from pydrake.math import RigidTransform, RotationMatrix

    params = MeshcatParams()
    params.host = "localhost"
    params.port = 0  # any free port
    meshcat = Meshcat(params)
    # The 2D camera looks down its +Cy axis with +Cz up on the page. Rotating it by
    # -90 deg about x gives Cy = -Wz (looking down), Cz = +Wy (y up), Cx = +Wx (x right).
    xmin, xmax, ymin, ymax = box
    above = RigidTransform(RotationMatrix.MakeXRotation(-math.pi / 2), [0.0, 0.0, 2.0])
    meshcat.Set2dRenderMode(X_WC=above, xmin=xmin, xmax=xmax, ymin=ymin, ymax=ymax)
    return meshcat


def write_html(meshcat, path: str | Path) -> Path:
    """Writes the recorded animation as one self-contained HTML file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(meshcat.StaticHtml())
    return path
