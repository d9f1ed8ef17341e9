"""The trade-off of the scale s of Q (mami_drake.tradeoff), on short runs."""

from __future__ import annotations

import json
import math

import pytest

from mami_drake.simulation import Scenario
from mami_drake.studies.tradeoff import recommended_scale, run_tradeoff, tradeoff_table, write_tradeoff

# 0.3 s at 1 kHz, +20 % payload: long enough for the robust term to act (beta ~ 5-10) and, at
# s = 1e6, to saturate; short enough for a test (~1 s of simulation in all).
BASE = Scenario(motion={"duration": 0.3})
SCALES = (1e3, 1e6)


@pytest.fixture(scope="module")
def rows():
    return run_tradeoff(BASE, scales=SCALES, time_steps=(1e-3,), payload_errors=(0.2,), processes=1,
                        progress=False)


@pytest.mark.slow
def test_guarantee_shrinks_as_inverse_sqrt_s_and_gain_causes_chattering(rows):
    lo, hi = sorted(rows, key=lambda r: r["q_scale"])
    # Corollary 1: P scales with s, so the ultimate bound scales with 1/sqrt(s) (exact algebra)
    assert hi["x_ultimate_bound"] * math.sqrt(1e6) == pytest.approx(lo["x_ultimate_bound"] * math.sqrt(1e3),
                                                                      rel=1e-9)
    assert not lo["failed"] and lo["saturated_fraction"] == 0.0 and lo["v_bound_holds"]
    # s = 1e6 at 1 kHz: the robust term's gain ~ s makes ||z|| saturate and T^r flip sign each
    # step (docs/paper-errata.md §3.9-3.10: the prototype chattered at 1e6), visible as a TV jump.
    assert not hi["failed"]
    assert hi["saturated_fraction"] > 0.1  # measured: 99.7 % of the steps
    assert hi["torque_total_variation"] > 3.0 * lo["torque_total_variation"]  # measured: 54x
    assert hi["chattering"] is True
    # and the sampled loop no longer obeys the continuous-time theorem: V leaves its bound
    assert hi["v_bound_holds"] is False and hi["worst_relative_violation"] > 0.0


def test_recommended_scale_is_the_last_clean_one():
    def row(s, pe, sat, chat, holds=True):
        return dict(q_scale=s, time_step=1e-3, payload_error=pe, saturated_fraction=sat, chattering=chat,
                    v_bound_holds=holds, failed=None)

    rows = [row(1e3, 0.2, 0.0, False), row(1e4, 0.2, 0.0, False), row(1e5, 0.2, 0.2, True),
            row(1e3, -0.2, 0.0, False), row(1e4, -0.2, 0.01, False), row(1e5, -0.2, 0.3, True)]
    assert recommended_scale(rows, 1e-3) == 1e3  # 1e4 saturates at -20 %
    rows[4]["saturated_fraction"] = 0.0
    assert recommended_scale(rows, 1e-3) == 1e4
    assert recommended_scale(rows, 1e-4) is None


@pytest.mark.slow
def test_outputs_are_written(rows, tmp_path):
    paths = write_tradeoff(rows, tmp_path, base=BASE)
    assert [p.name for p in paths] == ["tradeoff.json", "tradeoff.md", "tradeoff.png"]
    assert json.loads(paths[0].read_text())[0]["q_scale"] == SCALES[0]
    table = tradeoff_table(rows)
    assert table.count("\n") == 1 + len(rows)  # header, separator, one line per run
    assert "1e+03" in table and "1000 Hz" in table


def test_bad_values_are_refused_before_any_run():
    with pytest.raises(ValueError, match="q_scale"):
        run_tradeoff(BASE, scales=(1e3, -1.0), time_steps=(1e-3,), payload_errors=(0.2,), progress=False)
    with pytest.raises(ValueError, match="processes"):
        run_tradeoff(BASE, processes=0, progress=False)
