"""The comparison on the plants that judge it (mami_drake.studies.comparison)."""

from __future__ import annotations

import json

from mami_drake.simulation import Scenario
from mami_drake.studies.comparison import JUDGES, reproduce_on_judges


def test_every_controller_on_every_judge(tmp_path):
    out = tmp_path / "judged"
    judges = ("exact", "sap_1ms")  # SAP at 0.1 ms is the same code path as at 1 ms with a hold
    results = reproduce_on_judges(
        out, Scenario(motion={"duration": 0.05}), judges=judges, payload_errors=(0.2,), progress=lambda _: None
    )
    table = (out / "metrics.md").read_text()
    for label in ("exact plant, 1 kHz hold", "SAP 1 ms (previous release)"):
        assert label in table
    # Prop. 2 runs only where SAP's stops hold its small joints (the previous release's plant).
    assert "not run" in table and isinstance(results["sap_1ms"][0.2]["minimum_torque"], dict)
    assert "minimum_torque" not in results["exact"][0.2]
    # The adaptive law is judged on each plant, with its estimate checked against the truth.
    for judge in judges:
        assert results[judge][0.2]["adaptive"]["estimate_check"]["true_mass"] == 36.0
        assert (out / f"error_norm_{judge}_payload_plus20.png").is_file()
    saved = json.loads((out / "metrics.json").read_text())
    assert set(saved) == set(judges) and set(judges) <= set(JUDGES)
    # Each judge's runs really ran on its plant.
    run = json.loads((out / "exact" / "payload_plus20" / "adaptive" / "metrics.json").read_text())
    assert run["scenario"]["plant"]["kind"] == "exact" and run["scenario"]["control"]["period"] == 1e-3
    run = json.loads((out / "sap_1ms" / "payload_plus20" / "robust" / "metrics.json").read_text())
    assert run["scenario"]["plant"]["time_step"] == 1e-3 and run["scenario"]["plant"]["kind"] == "sap"
