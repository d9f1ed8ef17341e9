"""The micro-stage study's wiring: the 10 kHz micro loop on the end-point sensor, on the exact plant.

These run on the paper's ideal actuators (the rigid plant, ~10 s a run) for a quarter second;
the compliant macro's numbers come from ``mami-drake microstage`` (docs/macro_micro_results.md, docs/micro_stage.md).
"""

import numpy as np
import pytest

from mami_drake.simulation import Scenario
from mami_drake.studies.microstage import SETTLE_TIME, MicrostageCase, run_case, study_cases

DURATION = 0.25
MICRO = {"sensor": {"enabled": True}, "loop": {"enabled": True}}
"""The end-point group of the 40 Hz micro loop alone on the end-point sensor (ideal actuators)."""


def _micro(**groups) -> Scenario:
    """The adaptive law with the micro loop on the rigid exact plant (``groups`` on top)."""
    base = Scenario(plant={"kind": "exact"}, control={"law": "adaptive"}, payload={"error": 0.2},
                    motion={"duration": DURATION}, endpoint=MICRO)
    return base.replace(**groups) if groups else base


@pytest.fixture(scope="module")
def micro_run():
    return run_case(MicrostageCase("macro_micro", _micro()))


def test_the_logged_true_pose_is_the_pose_of_one_sensor_period_before(micro_run):
    """The sensor's true_pose logged at t_k is the pose at t_(k-1) (the loggers publish before
    the updates of t_k): the model's pose of the logged state one row earlier, to 1e-12 m."""
    from mami_drake.mechanisms import load_mechanism

    model = load_mechanism("parallel")
    log = micro_run.log
    # Rows k and k+1 of the same log: row k+1's pose is taken at row k's state's time.
    for k in (10, 500, len(log["t"]) - 2):
        phi = log["phi"][k]
        u = model.step(phi, np.zeros(model.n_phi)).actual.u
        np.testing.assert_allclose(log["pose"][k + 1], u, rtol=0, atol=1e-12)


def test_the_micro_loop_meets_two_micrometres_after_settling_with_a_noisy_sensor(micro_run):
    """1 um sensor noise, 0.1 ms latency: the peak plate error after 0.2 s is below the 2 um
    target, on micro torques within their 8 N m, without touching the stroke limit."""
    m = micro_run.metrics
    assert m["peak_position_error_after_settle"] <= 2e-6
    assert m["peak_micro_torque"] <= 8.0 + 1e-12
    assert m["time_at_stroke_limit_s"] == 0.0


def test_runs_are_reproducible():
    """Same case, same seed: identical logs (the sensor's noise is a function of seed and sample)."""
    case = MicrostageCase("m", _micro(payload={"error": -0.2}, motion={"duration": 0.21}, seed=4))
    a, b = run_case(case), run_case(case)
    np.testing.assert_array_equal(a.log["e_true"], b.log["e_true"])
    np.testing.assert_array_equal(a.log["loop_actuation_total"], b.log["loop_actuation_total"])


def test_a_50_ms_dropout_falls_back_to_the_encoders_and_recovers():
    """The sensor blocked over [0.1, 0.15) s: the loop flags every sample of it, falls back to
    the encoders plus the last offset, and is back under 2 um within 50 ms of the return."""
    r = run_case(MicrostageCase("dropout", _micro(endpoint={"sensor": {"dropouts": [[0.1, 0.05]]}})))
    log = r.log
    t = log["t"]
    # The loop's diagnostics logged at t_k are its sample of t_k - h, which saw the reading
    # taken one latency (h) before that.
    taken = t - 2e-4
    dropped = (taken >= 0.1 - 1e-9) & (taken < 0.15 - 1e-9)
    assert np.all(log["loop_valid"][dropped] == 0.0)
    assert np.all(log["loop_valid"][~dropped] == 1.0)
    e = np.linalg.norm(log["e_true"][:, :2], axis=1)
    back = log["t_pose"] >= 0.2
    assert e[back].max() <= 2e-6


def test_the_study_has_the_four_cases_per_payload():
    cases = study_cases(duration=SETTLE_TIME + 0.05, rigid=True)
    names = [c.name for c in cases]
    assert names == [
        "paper_adaptive+20%", "paper_robust_interval+20%", "macro_alone+20%", "macro_micro+20%",
        "paper_adaptive-20%", "paper_robust_interval-20%", "macro_alone-20%", "macro_micro-20%",
    ]
    assert all(c.scenario.plant.actuation == "ideal" and not c.scenario.endpoint.compensation.enabled for c in cases)
    alone = [c for c in cases if c.name.startswith("macro_alone")]
    # The baseline's micro joints are welded in the plant, not held by a servo fighting the law.
    loops = [c.scenario.endpoint.loop for c in alone]
    assert all(c.scenario.plant.welded == "micro" for c in alone)
    assert all(loop.lock_micro and not loop.lock_servo and loop.joints == "macro" for loop in loops)
    assert all(c.scenario.plant.welded is None for c in cases if c not in alone)


def test_the_macro_sweep_is_the_baseline_at_each_bandwidth():
    from mami_drake.studies.microstage import macro_sweep_cases

    cases = macro_sweep_cases(duration=0.3, bandwidths=(2.0, 14.0))
    assert [c.name for c in cases] == ["macro_alone_2Hz", "macro_alone_14Hz"]
    assert [c.scenario.endpoint.loop.bandwidth for c in cases] == [2.0, 14.0]
    assert all(c.scenario.plant.welded == "micro" and c.scenario.endpoint.compensation.enabled
               and c.scenario.plant.actuation.endswith(".actuation.yaml") for c in cases)


def test_a_case_becomes_a_scenario_and_an_endpoint_stage():
    """The study runs on the pipeline: a case is a scenario, whose plant carries the fault's
    friction (plant.deviation) and whose compensation its stiffness (endpoint.compensation)."""
    from mami_drake.plants.actuated import scenario_actuation
    from mami_drake.studies.microstage import case_stage, fault_cases

    rows = {c.name: c for c in fault_cases(duration=0.4)}
    s, stage = case_stage(rows["fault_friction_x2"])
    assert stage.locked_group is None and stage.plant_actuation is None  # the plant is the scenario's
    model = s.models()[0]
    j0 = scenario_actuation(s, model).joints[0]
    assert j0.friction.coulomb == 2.0 * stage.compensation.joints[0].friction.coulomb
    s, stage = case_stage(rows["fault_stiffness+30%"])
    k_model, k_plant = (a.joints[0].compliance.stiffness[0] for a in (stage.compensation,
                                                                      scenario_actuation(s, model)))
    assert k_model == 1.3 * k_plant


def test_fault_rows_scale_the_models_they_name():
    """Stiffness +-30 % in the compensation's model only, friction x2 in the plant's only."""
    from mami_drake.mechanisms import load_mechanism
    from mami_drake.plants.transmission import load_actuation, strain_wave_32_path
    from mami_drake.studies.microstage import fault_cases, scaled_actuation

    model = load_mechanism("parallel")
    a = load_actuation(strain_wave_32_path(), model)
    b = scaled_actuation(a, stiffness=1.3, friction=2.0)
    for ja, jb in zip(a.joints, b.joints, strict=True):
        if ja.compliance.active:
            np.testing.assert_allclose(jb.compliance.stiffness, 1.3 * np.array(ja.compliance.stiffness), rtol=1e-15)
            # The same deflection at each breakpoint: a uniformly stiffer gear.
            np.testing.assert_allclose(jb.compliance.deflection(1.3 * 50.0), ja.compliance.deflection(50.0),
                                       rtol=1e-12)
        if ja.friction.active:
            np.testing.assert_allclose(jb.friction.torque(0.3), 2.0 * ja.friction.torque(0.3), rtol=1e-12)
    rows = {c.name: c.scenario for c in fault_cases(duration=0.4)}
    assert rows["fault_stiffness+30%"].endpoint.compensation.stiffness_scale == 1.3
    assert rows["fault_stiffness-30%"].endpoint.compensation.stiffness_scale == 0.7
    assert rows["fault_friction_x2"].plant.deviation.friction == 2.0
    assert rows["fault_dropout_50ms"].endpoint.sensor.dropouts == [[0.25, 0.05]]
    assert rows["fault_stroke_limit"].endpoint.loop.stroke_fraction == 0.05
    assert all(s.endpoint.centering.enabled for s in rows.values())  # the controller of (b)


@pytest.mark.parametrize("argv, match", [
    (["--duration", "0.1"], "longer than the 0.2 s"),
    (["--scenario-text", "{endpoint: {loop: {enabled: false}, centering: {enabled: false}, "
      "compensation: {enabled: false}}}"], "needs a macro-micro scenario"),
    (["--frequency", "-1"], "frequency"),
    (["--payload-error", "0.1"], "--payload-errors"),
    (["--payload-errors", "a,b"], "payload-errors"),
    (["--macro-sweep", "2,x"], "macro-sweep"),
    (["--macro-sweep", "2000"], "cannot place it"),
    (["--faults", "--macro-sweep", "2"], "two different studies"),
    (["--cases", "nope"], "unknown case"),
    (["--centering-bandwidth", "0"], "centering-bandwidth"),
    (["--centering-bandwidth", "nan"], "centering-bandwidth"),
])
def test_cli_refuses_bad_options_with_one_line(argv, match, tmp_path, capsys):
    from mami_drake.cli import main

    assert main(["microstage", "--out", str(tmp_path), *argv]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and match in err[0]


def test_the_macro_alone_baseline_runs_with_its_micro_joints_welded():
    """(a) on the rigid plant: the micro joints do not move at all (a weld, not a servo: no
    stroke used, not even rounding), and with ideal actuators the end-point loop on the macro
    joints tracks the plate to micrometres (nothing compliant between its motors and the plate)."""
    case = next(c for c in study_cases(duration=0.21, rigid=True, payload_errors=(0.2,))
                if c.name == "macro_alone+20%")
    r = run_case(case)
    assert r.metrics["micro_stroke_used"] == 0.0
    assert r.metrics["peak_position_error_after_settle"] <= 2e-6


def test_micro_metrics_report_each_unit_apart():
    """A stage of two prismatic joints [m, N] and a revolute one [rad, N m]: no max over both."""
    from mami_drake.studies.microstage import case_metrics

    k = 5
    phi0 = np.zeros(6)
    phi = np.zeros((k, 6))
    phi[:, 3] = 1e-3  # 1 mm on a prismatic joint
    phi[:, 5] = 2e-3  # 2 mrad on the revolute one
    tot = np.zeros((k, 6))
    tot[:, 3], tot[:, 5] = 40.0, 3.0  # 40 N, 3 N m
    log = {"e_true": np.zeros((k, 3)), "t_pose": np.linspace(0.0, 0.4, k), "n_macro": np.array(3), "phi": phi,
           "phi0": phi0, "phi_lower": np.array([-9, -9, -9, -1e-3, -1e-3, -5e-3]),
           "phi_upper": np.array([9, 9, 9, 1e-3, 1e-3, 5e-3]), "prismatic": np.array([0, 0, 0, 1, 1, 0], dtype=bool),
           "loop_actuation_total": tot, "loop_at_stroke_limit": np.zeros(k), "loop_saturated": np.zeros(k)}
    m = case_metrics(log, None)
    assert (m["micro_stroke_used"], m["micro_stroke_available"]) == (2e-3, 5e-3)
    assert (m["micro_stroke_used_m"], m["micro_stroke_available_m"]) == (1e-3, 1e-3)
    assert (m["peak_micro_torque"], m["peak_micro_force"]) == (3.0, 40.0)
    # The paper's laws alone (no end-point loop): the law's torque is the whole actuation.
    law_only = {k: v for k, v in log.items() if not k.startswith("loop_")}
    law_only["law_torque"] = np.where(np.arange(6) == 4, -55.0, 0.5) * np.ones((k, 6))
    m_law = case_metrics(law_only, None)
    assert (m_law["peak_micro_torque"], m_law["peak_micro_force"], m_law["peak_macro_torque"]) == (0.5, 55.0, 0.5)
    # The table shows both units, and a dash, never a NaN, for what a run did not produce.
    from mami_drake.studies.microstage import format_table

    rows = {name: {"label": name, "payload_error": 0.2, "wall_time_s": 1.0, "refused": None,
                   "peak_position_error": 1e-6, "peak_position_error_after_settle": 1e-6,
                   "rms_position_error_after_settle": 1e-7, **metrics}
            for name, metrics in (("stage", m), ("bare", {}))}
    stage, bare = format_table(rows).splitlines()[4:]
    assert "0.002 / 0.005; 1 / 1 mm" in stage and "3; 40 N" in stage
    assert "nan" not in (stage + bare).lower()
    assert [c.strip() for c in bare.split("|")][6:9] == ["-", "-", "-"]


def test_the_sap_case_runs_the_scenarios_actuation_and_refuses_exact_only_changes():
    import dataclasses

    from mami_drake.studies.microstage import case_stage, sap_cases

    (case,) = sap_cases(duration=0.3, payload_errors=(0.2,))
    s, stage = case_stage(case)
    assert s.plant.kind == "sap" and s.plant.time_step == 1e-4 and s.plant.actuation.endswith(".actuation.yaml")
    assert stage.plant_actuation is None and stage.compensation is not None  # the SAP plant loads the file
    with pytest.raises(ValueError, match="exact plant only"):
        s.replace(plant={"welded": "micro"})
    del dataclasses


def test_the_centring_macro_loop_offloads_the_micro_stroke():
    """(b) on the rigid plant: the macro loop on the virtual end effector keeps the micro
    joints nearer nominal than the micro loop alone does, at the same plate error (2 um)."""
    import dataclasses

    case = next(c for c in study_cases(duration=0.21, rigid=True, payload_errors=(0.2,))
                if c.name == "macro_micro+20%")
    centering = case.scenario.endpoint.centering
    assert centering.enabled and centering.track == "virtual"
    # At 5 Hz: the study's 1 Hz loop needs longer than these 0.21 s to re-centre (a 1 Hz double
    # pole's time constant is 0.16 s; here it uses 0.54 mrad against the micro loop alone's 0.38);
    # over the whole 2 s it is what keeps the stage off its stroke limit.
    case = dataclasses.replace(case, scenario=case.scenario.replace(endpoint={"centering": {"bandwidth": 5.0}}))
    with_centring = run_case(case).metrics
    off = case.scenario.replace(endpoint={"centering": {"enabled": False}})
    without = run_case(dataclasses.replace(case, scenario=off)).metrics
    assert with_centring["micro_stroke_used"] < 0.5 * without["micro_stroke_used"]
    assert with_centring["peak_position_error_after_settle"] <= 2e-6


def test_a_slow_centring_loop_leaves_the_gears_mode_alone():
    """(b) on the compliant exact plant over 0.3 s at +20 %: with the centring macro loop at the
    macro-alone loop's 5 Hz the pair rings the gears' 18-23 Hz torsional mode into the macro
    torque limits (saturated about 0.11 s, 68 um after 0.2 s); at the study's 1 Hz it stays off
    the limits, the deflection stays 3x smaller and the plate meets the 2 um target here (1.20 um
    measured with the 50 Hz micro loop cancelling the transmission error; over the whole 2 s it is
    1.57 um, docs/micro_stage.md section 5). Deterministic runs (no
    sensor noise draw differs between them: same seed), so the comparisons are exact numbers."""
    import dataclasses

    case = next(c for c in study_cases(duration=0.3, payload_errors=(0.2,), paper_laws=False)
                if c.name == "macro_micro+20%")
    assert case.scenario.endpoint.centering.bandwidth == 1.0  # the shipped scenario's
    slow = run_case(case).metrics
    fast_s = case.scenario.replace(endpoint={"centering": {"bandwidth": 5.0}})
    fast = run_case(dataclasses.replace(case, scenario=fast_s)).metrics
    assert fast["time_saturated_s"] > 0.05 and fast["peak_macro_torque"] == 250.0
    assert slow["time_saturated_s"] == 0.0 and slow["peak_macro_torque"] < 250.0
    assert slow["peak_unseen_deflection"] < 0.5 * fast["peak_unseen_deflection"]
    assert slow["peak_position_error_after_settle"] <= 2e-6  # the target (b), not loosened


def test_a_refused_case_is_a_row_of_the_table_and_the_study_goes_on(tmp_path):
    """A case the plant refuses (here the resolved-acceleration law from a 0.3 rad initial error
    drives leg 2's micro joint past its 0.5 rad range within 0.1 s) is written as a row with its
    one-line reason and the time it names, and the study runs the cases after it."""
    import json

    from mami_drake.studies.microstage import run_study

    base = Scenario(plant={"kind": "exact"}, control={"law": "resolved_acceleration"}, payload={"error": 0.2},
                    motion={"duration": 0.21, "initial_offset": [0.05, 0.0, 0.3]},
                    endpoint={"sensor": {"enabled": True}})
    after = _micro(motion={"duration": 0.21})
    cases = [MicrostageCase("paper_adaptive+20%", base, label="(c) resolved acceleration"),
             MicrostageCase("macro_micro+20%", after, label="(b) after it")]
    summary = run_study(tmp_path, cases=cases)
    row = summary["paper_adaptive+20%"]
    assert "small_joint reached" in row["refused"] and "outside its range" in row["refused"]
    assert 0.0 < row["refused_at_s"] < 0.21
    assert f"at t = {row['refused_at_s']:g} s" in row["refused"]  # the time is the one the reason names
    assert "peak_position_error" not in row  # no metric of a motion that did not run
    assert summary["macro_micro+20%"]["refused"] is None
    assert summary["macro_micro+20%"]["peak_position_error_after_settle"] <= 2e-6
    table = (tmp_path / "microstage.md").read_text().splitlines()[2:]  # below the line naming the runs
    refused_line = next(line for line in table if line.startswith("| (c) resolved acceleration"))
    assert f"refused at {row['refused_at_s']:.3g} s:" in refused_line and "exact_plant" not in refused_line
    assert len(refused_line.split("|")) == len(table[0].split("|"))  # the table's columns
    assert json.loads((tmp_path / "microstage.json").read_text())["paper_adaptive+20%"]["refused"] == row["refused"]
    assert (tmp_path / "macro_micro+20%.npz").exists() and not (tmp_path / "paper_adaptive+20%.npz").exists()
    assert (tmp_path / "error_norm_macro_alone_vs_macro_micro.png").exists()  # the refusal drawn as its time


def test_the_figures_legends_keep_the_whole_label():
    from mami_drake.studies.microstage import _legend, study_cases

    labels = [c.label for c in study_cases(duration=0.3, payload_errors=(0.2,))]
    assert max(len(label) for label in labels) > 48  # what the legends used to cut at
    for label in labels:
        assert _legend(label).replace("\n", " ") == label


def test_a_refusal_without_a_time_keeps_its_reason():
    from mami_drake.studies.microstage import refusal

    assert refusal(RuntimeError("no loop closes")) == {"refused": "no loop closes", "refused_at_s": None}
    assert refusal(RuntimeError("x: diverged at t = 1.25 s (step)\ndetail"))["refused_at_s"] == 1.25


def test_the_micro_loop_cancels_the_gears_transmission_error_and_the_baseline_is_unchanged():
    """(b), (d) and the fault rows cancel the harmonics the actuation file names (twice per
    wave-generator turn on each macro joint: phase 2 N theta); (a) and the rigid plant's (b) have
    none (nothing to cancel: ideal actuators), and (a)'s loop is the one it was."""
    from mami_drake.studies.microstage import case_stage, fault_cases, sap_cases

    def loop(case):
        return case_stage(case)[1].loop

    cases = {c.name: c for c in study_cases(duration=0.3, payload_errors=(0.2,))}
    te = ((0, 200.0), (1, 200.0), (2, 200.0))
    assert loop(cases["macro_micro+20%"]).harmonics == te
    assert loop(cases["macro_micro+20%"]).bandwidth == 50.0  # the shipped scenario's micro loop
    assert all(loop(c).harmonics == te for c in sap_cases(duration=0.3) + fault_cases(duration=0.3))
    alone = loop(cases["macro_alone+20%"])
    assert alone.harmonics == () and alone.bandwidth == 5.0 and alone.joints == "macro"
    rigid = {c.name: c for c in study_cases(duration=0.3, payload_errors=(0.2,), rigid=True)}
    assert loop(rigid["macro_micro+20%"]).harmonics == ()


def test_stroke_limit_recoveries_time_each_exit_until_the_plate_is_back():
    """Exits from the stroke limit, timed until ||e_xy|| < 2 um; None when the stage is back at
    the limit first (a wound-up loop shows as a slow or no recovery)."""
    from mami_drake.studies.microstage import RECOVERY_LEVEL, stroke_limit_recoveries

    t = np.arange(12) * 0.01
    at = np.array([0, 1, 1, 0, 0, 0, 0, 1, 0, 1, 1, 1], dtype=bool)
    e = np.full(12, 10 * RECOVERY_LEVEL)
    e[5] = 0.5 * RECOVERY_LEVEL  # back two samples after the first exit (t = 0.03)
    rec = stroke_limit_recoveries(t, e, at)
    assert len(rec) == 2
    assert rec[0][0] == 0.03 and abs(rec[0][1] - 0.02) < 1e-15
    assert rec[1] == [0.08, None]  # at the limit again at 0.09 s before the plate came back
    assert stroke_limit_recoveries(t, e, np.zeros(12, dtype=bool)) == []


def test_the_stroke_figure_puts_each_joint_against_its_own_range():
    """A stage of two slides [m] and a rotation [rad]: each joint as a fraction of its range, named
    with it, the usable stroke at the loop's fraction (a single axis in rad would mix units)."""
    from mami_drake.studies.microstage import stroke_fractions

    phi = np.zeros((2, 6))
    phi[1, 3:] = (0.5e-3, -0.25e-3, 4e-3)
    log = {"n_macro": np.array(3), "phi": phi, "phi0": np.zeros(6),
           "phi_lower": np.array([-9, -9, -9, -1e-3, -1e-3, -5e-3]), "phi_upper": np.array([9, 9, 9, 1e-3, 1e-3, 5e-3]),
           "prismatic": np.array([0, 0, 0, 1, 1, 0], dtype=bool),
           "joint_names": np.array(["j1", "j2", "j3", "stage_x", "stage_y", "stage_theta"]),
           "stroke_upper": 0.8 * np.array([1e-3, 1e-3, 5e-3])}
    fractions, labels, usable = stroke_fractions(log)
    np.testing.assert_allclose(fractions[1], [0.5, 0.25, 0.8], rtol=1e-12)
    assert labels == ["stage_x (range +-1 mm)", "stage_y (range +-1 mm)", "stage_theta (range +-0.005 rad)"]
    np.testing.assert_allclose(usable, 0.8, rtol=1e-12)
