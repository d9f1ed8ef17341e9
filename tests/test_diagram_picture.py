"""The simulation diagram as a picture (Graphviz dot): the systems a reader must see."""

from __future__ import annotations

import shutil

import pytest

from mami_drake.cli import main
from mami_drake.simulation import Scenario
from mami_drake.viz.diagram import diagram_dot, draw_diagram

NAMES = ("robust_controller", "plant", "scene_graph", "log_state", "log_desired")
"""The planned motion's source sits inside the controller's box (make_controller's Diagram)."""
needs_dot = pytest.mark.skipif(
    shutil.which("dot") is None, reason="Graphviz 'dot' is not installed (apt-get install graphviz)"
)


def test_dot_text_names_plant_controller_trajectory_and_loggers():
    text = diagram_dot(Scenario())
    for name in NAMES:
        assert f"name={name}" in text, name
    assert text.count("name=log_") >= 3  # the plant state, the desired motion, the diagnostics
    # max_depth=1: the plant is one box, its internals are not expanded.
    assert text.count("subgraph cluster") < 6


@needs_dot
def test_cli_draws_svg_with_every_system(tmp_path, capsys):
    out = tmp_path / "d.svg"
    assert main(["diagram", "--out", str(out)]) == 0
    svg = out.read_text()
    assert svg.lstrip().startswith("<?xml") and "<svg" in svg
    for name in NAMES:
        assert name in svg, name
    assert "wrote" in capsys.readouterr().out


@needs_dot
def test_png_is_a_picture_of_reasonable_size(tmp_path):
    import matplotlib.image as mpimg

    path = draw_diagram(tmp_path / "d.png", Scenario(control={"law": "resolved_acceleration"}))
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    img = mpimg.imread(path)
    h, w = img.shape[:2]
    assert 800 < w < 4000 and 500 < h < 4000
    assert (img[..., :3].mean(axis=-1) < 0.5).mean() > 0.005  # text and arrows drawn


def test_bad_suffix_is_a_one_line_user_error(tmp_path, capsys):
    assert main(["diagram", "--out", str(tmp_path / "d.txt")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "suffix" in err
