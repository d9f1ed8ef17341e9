"""Every run metric carries its unit (m / rad, N / N m, s), a figure that would mix prismatic
and revolute joints is split, and a run says when a joint sat at a position or torque limit."""

from __future__ import annotations

import json
import re

import numpy as np
import pytest

from mami_drake.cli import main
from mami_drake.metrics import POSITION_LIMIT_TOLERANCE, compute_metrics


def _log(prismatic, phi, torque, *, lower, upper, limit=np.inf):
    n = len(phi)
    t = 1e-3 * np.arange(n)
    labels = np.array(["a1", "a2", "a3", "s1", "s2", "s3"])
    log = {"t": t, "e": np.zeros((n, 3)), "phi": np.asarray(phi, float), "torque": np.asarray(torque, float),
           "n_macro": np.array(3), "phi_labels": labels, "torque_limit": np.full(6, limit),
           "phi_lower": np.asarray(lower, float), "phi_upper": np.asarray(upper, float)}
    if prismatic is not None:
        log["prismatic"] = np.asarray(prismatic, bool)
    return log


def test_revolute_only_figures_are_the_ones_they_were():
    rng = np.random.default_rng(0)
    phi, torque = rng.normal(size=(50, 6)), rng.normal(size=(50, 6))
    inf = np.full(6, np.inf)
    old = compute_metrics(_log(None, phi, torque, lower=-inf, upper=inf))
    new = compute_metrics(_log([False] * 6, phi, torque, lower=-inf, upper=inf))
    assert old == new
    assert new["peak_torque_norm"] == float(np.max(np.linalg.norm(torque, axis=1)))
    assert new["peak_small_joint_excursion"] == float(np.max(np.abs(phi[:, 3:])))
    assert "peak_force_norm" not in new and "peak_small_joint_excursion_m" not in new
    assert new["units"]["peak_small_joint_excursion"] == "rad" and new["units"]["peak_torque_norm"] == "N m"


def test_mixed_joints_are_split_by_unit_and_the_limit_band_is_one_ten_thousandth_of_the_range():
    n = 10
    phi = np.zeros((n, 6))
    band = POSITION_LIMIT_TOLERANCE * 2e-3  # 0.2 um of a +-1 mm slide
    phi[:4, 3] = 1e-3 - 0.5 * band  # inside the band: at the limit for 4 samples
    phi[4:6, 3] = 1e-3 - 2.0 * band  # outside it: not at the limit
    phi[6, 3] = 1e-3 + 1e-11  # past it (SAP's compliant stop): at the limit
    phi[:, 5] = 2e-3  # a rotation, well inside its +-5 mrad
    torque = np.zeros((n, 6))
    torque[:, 0] = 3.0  # N m
    torque[:, 3] = 40.0  # N
    torque[:3, 4] = 150.0  # N, past its 100 N limit for 3 samples
    lower = np.array([-np.inf] * 3 + [-1e-3, -1e-3, -5e-3])
    m = compute_metrics(_log([False] * 3 + [True, True, False], phi, torque, lower=lower, upper=-lower, limit=100.0))
    u = m["units"]
    assert (m["peak_small_joint_excursion_m"], u["peak_small_joint_excursion_m"]) == (pytest.approx(1e-3), "m")
    assert (m["peak_small_joint_excursion"], u["peak_small_joint_excursion"]) == (2e-3, "rad")
    assert u["peak_small_joint_excursion_per_joint"] == ["m", "m", "rad"]
    assert (m["peak_torque_norm"], u["peak_torque_norm"]) == (3.0, "N m")  # the revolute joints alone
    assert (m["peak_force_norm"], u["peak_force_norm"]) == (pytest.approx(np.hypot(40.0, 150.0)), "N")
    assert m["time_at_position_limit_per_joint_s"] == {"s1": pytest.approx(5e-3), "s2": 0.0, "s3": 0.0}
    assert m["time_at_position_limit_s"] == pytest.approx(5e-3)
    assert m["position_limit_tolerance"]["s1"] == pytest.approx(band)
    assert u["position_limit_tolerance"] == {"s1": "m", "s2": "m", "s3": "rad"}
    assert m["time_in_saturation_per_joint_s"]["s2"] == pytest.approx(3e-3)
    assert m["time_in_saturation_per_joint_s"]["s1"] == 0.0 and m["time_in_saturation_micro_s"] == pytest.approx(3e-3)


def test_industrial_run_reports_m_and_rad_and_its_stage_at_the_stops(tmp_path, capsys):
    """The robust law at 1 kHz on SAP with +20 % payload (docs/industrial_mechanism.md) drives the
    stage's slides into their +-1 mm stops: the metrics say how long, per joint, and the CLI warns."""
    out = tmp_path / "ind"
    assert main(["simulate", "--mechanism", "industrial", "--controller", "robust", "--plant", "sap",
                 "--duration", "0.3", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    m = json.loads((out / "metrics.json").read_text())
    log = np.load(out / "log.npz")
    phi, torque = log["phi"], log["torque"]
    assert list(log["prismatic"]) == [False, False, False, True, True, False]
    u = m["units"]
    assert u["peak_small_joint_excursion_m"] == "m" and u["peak_small_joint_excursion"] == "rad"
    assert m["peak_small_joint_excursion_m"] == float(np.max(np.abs(phi[:, 3:5])))
    assert m["peak_small_joint_excursion"] == float(np.max(np.abs(phi[:, 5])))
    assert u["peak_small_joint_excursion_per_joint"] == ["m", "m", "rad"]
    assert m["peak_force_norm"] == pytest.approx(np.max(np.linalg.norm(torque[:, 3:5], axis=1)), rel=1e-12)
    assert m["peak_torque_norm"] == pytest.approx(np.max(np.linalg.norm(torque[:, [0, 1, 2, 5]], axis=1)),
                                                  rel=1e-12)
    assert (u["peak_force_norm"], u["peak_torque_norm"], u["peak_error_x"], u["peak_error_theta"]) == (
        "N", "N m", "m", "rad")
    assert 0.9e-3 < m["peak_small_joint_excursion_m"] < 1.0e-3 + 1e-9  # at the stop, not past it
    assert m["peak_small_joint_excursion"] < 1e-3  # theta: 0.42 mrad of its 5
    line = captured.out.strip().splitlines()[-1]
    got = re.search(r"peak small-joint excursion (\S+) rad and (\S+) m, peak torque (\S+) N m, peak force (\S+) N;",
                    line)
    assert got, line
    assert float(got[2]) == pytest.approx(m["peak_small_joint_excursion_m"], rel=1e-3)
    assert float(got[4]) == pytest.approx(m["peak_force_norm"], rel=1e-3)
    # At the stops: stage_y from 0.21 s on (measured 0.091 s), stage_x at the end (0.027 s).
    at = m["time_at_position_limit_per_joint_s"]
    band = POSITION_LIMIT_TOLERANCE * 2e-3
    for j, name in ((3, "stage_x"), (4, "stage_y")):
        assert at[name] == pytest.approx(1e-3 * np.count_nonzero(np.abs(phi[:, j]) >= 1e-3 - band))
    assert 0.05 < at["stage_y"] < 0.15 and 0.01 < at["stage_x"] < at["stage_y"] and at["stage_theta"] == 0.0
    assert m["time_at_position_limit_s"] == pytest.approx(at["stage_y"])
    err = [x for x in captured.err.strip().splitlines() if not x.startswith("compiling")]
    assert err == [f"mami-drake: warning: micro joint stage_y at its position limit for {at['stage_y']:.3g} s of "
                   f"0.3 s, micro joint stage_x for {at['stage_x']:.3g} s"]


def test_a_saturated_joint_is_named_on_the_warning_line(tmp_path, capsys):
    out = tmp_path / "sat"
    assert main(["simulate", "--mechanism", "industrial", "--controller", "robust", "--duration", "0.3",
                 "--torque-limit-micro", "30", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    sat = m["time_in_saturation_per_joint_s"]
    assert sat["stage_x"] > 0.02 and sat["stage_y"] > 0.03 and sat["scara_joint_1"] == 0.0  # 0.031, 0.048 s
    assert m["time_in_saturation_micro_s"] >= max(sat["stage_x"], sat["stage_y"])
    err = [x for x in capsys.readouterr().err.strip().splitlines() if not x.startswith("compiling")]
    assert len(err) == 1 and "at its torque limit for" in err[0], err
    first = max(("stage_x", "stage_y"), key=lambda k: sat[k])
    assert f"micro joint {first} at its torque limit for {sat[first]:.3g} s of 0.3 s" in err[0]


def test_the_industrial_mechanisms_first_simulate_runs_well(tmp_path, capsys):
    """``simulate --mechanism industrial`` without a scenario starts from the mechanism's shipped
    scenario (models/scenarios/industrial.yaml: the adaptive law on the exact plant): the stage
    stays far from its stops (the robust law on SAP above sits at them for 0.09 s of 0.3 s), no
    limit warning, and Theorem 1's V bound holds."""
    out = tmp_path / "ind"
    assert main(["simulate", "--mechanism", "industrial", "--duration", "0.3", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"]["control"]["law"]["law"] == "adaptive" and m["scenario"]["plant"]["kind"] == "exact"
    assert m["time_at_position_limit_s"] == 0.0
    assert m["peak_small_joint_excursion_m"] < 0.1e-3  # a tenth of the 1 mm stroke
    assert m["lyapunov_check"]["holds"]
    assert not [x for x in captured.err.splitlines() if "warning" in x]
