"""What the figures show: no text outside the page, no floor that looks like data, a visible
m_hat +- rho band, every refused controller named in the legend, a mechanism by its name."""

from __future__ import annotations

import numpy as np
import pytest

import mami_drake.viz.plotting as plotting
from mami_drake.simulation import Scenario
from mami_drake.studies.comparison import _describe, mechanism_title

N = 201


@pytest.fixture
def figures(monkeypatch):
    """The figures the plotting functions close, kept open to be inspected."""
    kept = []
    close = plotting.plt.close
    monkeypatch.setattr(plotting.plt, "close", kept.append)
    yield kept
    for fig in kept:
        close(fig)


def _log(*, adaptive: bool = False) -> dict:
    t = np.linspace(0.0, 2.0, N)
    rng = np.random.default_rng(0)
    log = dict(t=t, e=1e-3 * np.sin(np.outer(t, [1.0, 2.0, 3.0])), phi=0.01 * rng.standard_normal((N, 6)),
               torque=rng.standard_normal((N, 6)), V=np.exp(-t), n_macro=np.array(3))
    log["e"][0] = 0.0  # a run starts on the trajectory
    if adaptive:
        m = 36.0
        m_hat = np.full(N, m)
        m_hat[0] = 30.0  # the nominal mass, before the first period's estimate
        m_hat[100:120] = m * (1.0 + 1e-8)  # a short stretch off by 1e-8
        log.update(m_hat=m_hat, radius=np.where(t < 0.01, 6.0, 1e-3 * m), payload_mass_true=np.array(m))
    return log


def _texts_outside_the_page(fig) -> list[str]:
    """The titles, axis labels and legend entries that reach beyond the page."""
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    page = fig.bbox
    texts = [fig._suptitle] if fig._suptitle is not None else []
    for ax in fig.axes:
        texts += [ax.title, ax.xaxis.label, ax.yaxis.label]
        if ax.get_legend() is not None:
            texts += list(ax.get_legend().get_texts())
    out = []
    for text in texts:
        if not text.get_visible() or not text.get_text().strip():
            continue
        box = text.get_window_extent(renderer)
        if box.x0 < page.x0 - 0.5 or box.x1 > page.x1 + 0.5 or box.y0 < page.y0 - 0.5 or box.y1 > page.y1 + 0.5:
            out.append(text.get_text())
    return out


def test_a_long_two_line_title_stays_on_the_page(figures, tmp_path):
    # the comparison's own subtitle (the longest: SAP plant, robust law's s)
    subtitle = _describe(Scenario().replace(payload={"error": -0.2}, plant={"kind": "sap", "time_step": 1e-3}))
    assert len(subtitle) > 100
    plotting.paper_figures({"robust": _log(), "stabilizing": _log()}, tmp_path, subtitle=subtitle)
    plotting.run_figure(_log(adaptive=True), tmp_path / "run.png", key="adaptive",
                        title="adaptive (estimate + robust): " + subtitle)
    assert len(figures) == 11  # Figs. 3-12 and run.png
    for fig in figures:
        assert _texts_outside_the_page(fig) == []
        assert subtitle.split(",")[0] in fig._suptitle.get_text()


def test_the_estimate_panels_show_the_band_and_no_floor(figures, tmp_path):
    log = _log(adaptive=True)
    plotting.run_figure(log, tmp_path / "run.png", key="adaptive")
    (fig,) = figures
    ax_mass, ax_rel = fig.axes[4], fig.axes[5]
    # the relative error: NaN (a gap) where it is exactly 0, the data itself elsewhere
    rel_line = next(line for line in ax_rel.get_lines() if "m_hat" in line.get_label() or "hat m" in line.get_label())
    y = np.asarray(rel_line.get_ydata(), dtype=float)
    rel = np.abs(log["m_hat"] - 36.0) / 36.0
    np.testing.assert_array_equal(np.isnan(y), rel == 0.0)
    np.testing.assert_allclose(y[rel > 0], rel[rel > 0], rtol=1e-15)
    assert "exactly 0" in rel_line.get_label()
    # the band: an inset whose y range is a few times the band's width 2 rho, so the band fills
    # a visible part of it (on the main axes it is 0.07 kg of a 6 kg range: 1 %)
    (inset,) = [a for a in ax_mass.child_axes]
    lo, hi = inset.get_ylim()
    band = 2 * 1e-3 * 36.0
    assert band / (hi - lo) > 0.2, (lo, hi)
    assert lo < 36.0 - band / 2 and hi > 36.0 + band / 2


def test_error_norm_figure_names_the_missing_runs(figures, tmp_path):
    why = "refused: leg1_small_joint reached -0.5013 rad at t = 0.5 s"
    plotting.error_norm_figure({"robust": _log()}, tmp_path / "e.png",
                               missing={"resolved_acceleration": why, "minimum_torque": "not run on this plant"})
    (fig,) = figures
    legend = " ".join(t.get_text().replace("\n", " ") for t in fig.axes[0].get_legend().get_texts())
    assert f"resolved acceleration (Luh 1980): {why}" in legend
    assert "min-norm torque (Prop. 2): not run on this plant" in legend
    # and ||e_xy|| = 0 at the start is a gap, not a 1e-4 um floor
    (curve,) = [line for line in fig.axes[0].get_lines() if len(line.get_xdata())]
    y = np.asarray(curve.get_ydata(), dtype=float)
    assert np.isnan(y[0]) and np.all(y[1:] > 0)
    assert _texts_outside_the_page(fig) == []


def test_a_user_mechanism_is_titled_by_its_name(tmp_path):
    named = tmp_path / "deep" / "folder" / "robot.yaml"
    named.parent.mkdir(parents=True)
    named.write_text("name: my_robot\nmodel: robot.sdf\n")
    unnamed = tmp_path / "other_robot.yaml"
    unnamed.write_text("model: robot.sdf\n")
    assert mechanism_title(str(named)) == "my_robot"
    assert mechanism_title(str(unnamed)) == "other_robot"
    assert mechanism_title("serial") == "serial"
    text = _describe(Scenario().replace(mechanism=str(named)))
    assert text.startswith("my_robot mechanism,") and str(tmp_path) not in text


def test_a_table_of_both_payload_errors_is_headed_with_both():
    text = _describe(Scenario(), (0.2, -0.2))
    assert "payload errors +20%, -20%," in text and "payload error +20%" not in text
