"""The serial-type MAMI manipulator (the paper's Fig. 1) through the same code as the parallel one."""

from __future__ import annotations

import numpy as np
import pytest

from mami_drake.analysis import check_lyapunov_log
from mami_drake.cli import main
from mami_drake.control.laws import LAWS
from mami_drake.simulation import Scenario, simulate
from mami_drake.studies.comparison import reproduce

BASE = Scenario(motion={"duration": 0.5}, mechanism="serial")


@pytest.mark.parametrize("law", [name for name in LAWS if name != "minimum_torque"])
def test_every_law_runs_on_the_serial_type(law):
    r = simulate(BASE.with_law(law).replace(motion={"duration": 0.3}))
    # The motion's first 0.3 s: every tracking law stays within a few mm of the path
    # (measured 0.1-1.2 mm; Prop. 2 is left out: its small joints run to their stops).
    assert r.metrics["peak_position_error"] < 5e-3, law
    assert r.log["phi"].shape == (301, 6) and int(r.log["n_macro"]) == 3


def test_augmented_error_keeps_the_wrist_near_nominal():
    baseline = simulate(BASE.with_law("resolved_acceleration").replace(motion={"duration": 0.6})).metrics
    robust = simulate(BASE.with_law("robust").replace(motion={"duration": 0.6})).metrics
    # The paper's second claim carries over: the baseline's null-space drift reaches the
    # +-0.5 rad stops, the augmented-error law stays within 0.04 rad (measured 0.035).
    assert baseline["peak_small_joint_excursion"] > 0.45
    assert robust["peak_small_joint_excursion"] < 0.1 * baseline["peak_small_joint_excursion"]


def test_theorem1_holds_continuous_and_breaks_under_the_1khz_hold():
    # Continuous controller on the exact plant: Theorem 1 is a continuous-time result and
    # its V bound holds at every sample.
    cont = simulate(BASE.replace(plant={"kind": "exact"}, control={"sampling": "continuous"}, motion={"duration": 0.1}))
    assert check_lyapunov_log(cont.log, BASE.gains).holds
    # Held for 1 ms, the light wrist's robust term chatters: TV(T) is over 3x T^s alone's
    # (measured 1.3e4 against 390 N m over 2 s at +20 %) and the V bound fails.
    held = simulate(BASE.replace(motion={"duration": 0.3}))
    smooth = simulate(BASE.with_law("stabilizing").replace(motion={"duration": 0.3}))
    assert held.metrics["torque_total_variation"] > 3.0 * smooth.metrics["torque_total_variation"]
    assert np.mean(held.log["z_norm"] > 1.0) > 0.1


def test_reproduce_writes_the_serial_comparison(tmp_path):
    out = tmp_path / "serial"
    results = reproduce(out, BASE.replace(motion={"duration": 0.05}), payload_errors=(0.2,), progress=lambda _: None)
    table = (out / "metrics.md").read_text()
    assert "serial mechanism" in table
    assert "refused: Assumption 1 of Theorem 1 fails" in table  # the paper form, as on the parallel type
    assert (out / "payload_plus20" / "figures" / "fig07_microjoint2.png").is_file()
    assert results[0.2]["robust"]["lyapunov_check"]["n_samples"] == 51  # Theorem 1's check ran


def test_reproduce_cli_takes_the_mechanism(tmp_path, capsys):
    assert main(["reproduce", "--mechanism", "delta", "--out", str(tmp_path)]) == 2
    assert "delta" in capsys.readouterr().err
