"""The fault catalogue: fault x controller, each cell measured or refused with its reason."""

from __future__ import annotations

import json

import pytest

from mami_drake.cli import main
from mami_drake.studies.faults import CONTROLLERS, FAULTS, run_faults, write_faults


def test_a_small_catalogue_measures_or_refuses_every_cell(tmp_path):
    faults = {k: FAULTS[k] for k in ("macro torque limit 122 N m", "initial error 5 cm, 0.1 rad")}
    controllers = {k: CONTROLLERS[k] for k in ("robust, interval bounds", "adaptive")}
    results = run_faults(faults=faults, controllers=controllers, processes=1)
    assert len(results) == 4
    cell = {(d["fault"], d["controller"]): d for d in results}
    limited = cell[("macro torque limit 122 N m", "adaptive")]
    assert limited["survived"] and limited["time_in_saturation_s"] > 0.05
    assert limited["v_check"].startswith("void (saturated")  # the plant got less than the law asked
    refused = cell[("initial error 5 cm, 0.1 rad", "adaptive")]
    assert not refused["survived"] and "outside its range" in refused["refused"]
    paths = write_faults(results, tmp_path)
    table = (tmp_path / "faults.md").read_text()
    assert table.count("\n| ") == 1 + len(faults)  # the header and one row per fault
    assert "refused: leg" in table and "sat " in table
    assert json.loads(paths[0].read_text()) == results


def test_cli_faults_is_one_command(tmp_path, capsys, monkeypatch):
    import mami_drake.studies.faults as faults

    monkeypatch.setattr(faults, "FAULTS", {"none (+20 % payload)": ({}, 0.0)})
    monkeypatch.setattr(faults, "CONTROLLERS", {"adaptive": faults.CONTROLLERS["adaptive"]})
    assert main(["faults", "--duration", "0.3", "--processes", "1", "--out", str(tmp_path)]) == 0
    assert "fault catalogue: 1 runs, 0 refused" in capsys.readouterr().out
    assert (tmp_path / "faults.md").exists()


@pytest.mark.parametrize("argv", [["faults"], ["faults", "--out", "x", "--processes", "0"]])
def test_cli_faults_bad_input_is_one_line(argv, capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    rc = main(argv)
    assert rc == 2 and len(capsys.readouterr().err.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists()  # refused before anything (the journal) is written
