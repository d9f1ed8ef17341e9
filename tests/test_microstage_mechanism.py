"""The micro-stage study on another mechanism (``mami-drake microstage --mechanism industrial``):
the cases carry the mechanism through the scenario, and nothing in the study knows its parts."""

from __future__ import annotations

from mami_drake.studies.microstage import SETTLE_TIME, case_stage, run_case, study_cases


def test_the_cases_run_the_mechanism_they_are_given():
    cases = study_cases(duration=SETTLE_TIME + 0.05, mechanism="industrial")
    assert len(cases) == 8  # (c) two paper laws, (a), (b), at +-20 %
    for case in cases:
        assert case.scenario.mechanism == "industrial"
        s, stage = case_stage(case)
        assert s.mechanism == "industrial" and s.models()[0].name == "industrial"
    # The default stays the paper's mechanism.
    assert {c.scenario.mechanism for c in study_cases(duration=SETTLE_TIME + 0.05)} == {"parallel"}


def test_the_industrial_macro_alone_has_its_stage_welded_at_nominal():
    """(a) on the industrial mechanism: the two prismatic joints and the theta joint of the
    flexure stage welded at nominal; the metrics report the sliders in m apart from theta."""
    case = next(c for c in study_cases(duration=0.21, rigid=True, payload_errors=(0.2,), mechanism="industrial")
                if c.name.startswith("macro_alone"))
    m = run_case(case).metrics
    assert m["micro_stroke_used_m"] == 0.0 and m["micro_stroke_used"] == 0.0  # welded: not a servo
    assert m["micro_stroke_available_m"] == 1e-3 and m["micro_stroke_available"] == 5e-3
    assert m["peak_position_error"] > 0.0


def _description_with(tmp_path, loops_text: str):
    """The industrial description copied to ``tmp_path`` with its ``study_loops`` replaced by
    ``loops_text`` (its model and actuation files named by absolute path)."""
    import re

    from mami_drake.mechanisms import mechanism_description_path

    src = mechanism_description_path("industrial")
    text = src.read_text()
    text = text.replace("model: industrial_scara_stage.sdf", f"model: {src.parent / 'industrial_scara_stage.sdf'}")
    text = text.replace("study_actuation: scara_strain_wave.actuation.yaml",
                        f"study_actuation: {src.parent / 'scara_strain_wave.actuation.yaml'}")
    text, n = re.subn(r"study_loops:\n(  .*\n)+", loops_text, text)
    assert n == 1
    path = tmp_path / "industrial_copy.yaml"
    path.write_text(text)
    return path


def test_each_mechanism_runs_b_with_its_own_loops():
    """(b), (d) and the fault rows take the loops the mechanism's description sets (the industrial
    one: centring at 3 Hz, the micro loop at 60 Hz with its observer at 5x), the paper's mechanism
    the study's defaults (1 Hz, 50 Hz, 3x); a bandwidth given to the study (the CLI's
    --centering-bandwidth) overrides the mechanism's."""
    from mami_drake.studies.microstage import (
        CENTERING_BANDWIDTH,
        MICRO_BANDWIDTH,
        MICRO_OBSERVER_RATIO,
        StudyLoops,
        centering_loop,
        fault_cases,
        sap_cases,
        study_loops,
    )

    assert study_loops("parallel") == StudyLoops(CENTERING_BANDWIDTH, MICRO_BANDWIDTH, MICRO_OBSERVER_RATIO)
    assert (CENTERING_BANDWIDTH, MICRO_BANDWIDTH, MICRO_OBSERVER_RATIO) == (1.0, 50.0, 4.0)
    industrial = study_loops("industrial")
    assert industrial == StudyLoops(centering_bandwidth=3.0, micro_bandwidth=60.0, micro_observer_ratio=5.0)
    for mechanism, loops in (("parallel", study_loops("parallel")), ("industrial", industrial)):
        cases = [c for c in study_cases(duration=0.3, payload_errors=(0.2, -0.2), mechanism=mechanism)
                 if c.name.startswith("macro_micro")]
        cases += sap_cases(duration=0.3, payload_errors=(0.2,), mechanism=mechanism)
        cases += fault_cases(duration=0.3, mechanism=mechanism)
        assert len(cases) == 8
        for c in cases:
            assert c.centering == centering_loop(loops.centering_bandwidth), c.name
            assert (c.loop.bandwidth, c.loop.observer_ratio) == (loops.micro_bandwidth, loops.micro_observer_ratio)
    (b,) = [c for c in study_cases(duration=0.3, payload_errors=(0.2,), mechanism="industrial",
                                   centering_bandwidth=2.0) if c.name == "macro_micro+20%"]
    assert b.centering == centering_loop(2.0)


def test_a_bad_study_loops_entry_is_refused_by_name(tmp_path):
    import pytest

    from mami_drake.mechanisms.base import MechanismError
    from mami_drake.mechanisms.description import load_mechanism_description
    from mami_drake.studies.microstage import study_loops

    ok = load_mechanism_description(_description_with(tmp_path, "study_loops:\n  micro_bandwidth: 60\n"))
    assert ok.study_loops == (("micro_bandwidth", 60.0),)
    for text, match in (
        ("study_loops:\n  centering_bandwidth: -1.0\n", r"study_loops\.centering_bandwidth.*positive finite"),
        ("study_loops:\n  centering_bandwidth: .nan\n", r"study_loops\.centering_bandwidth.*positive finite"),
        ("study_loops:\n  centring_bandwidth: 3.0\n", r"study_loops.*unknown key 'centring_bandwidth'"),
        ("study_loops: 3.0\n", r"study_loops.*must be a mapping"),
    ):
        with pytest.raises(MechanismError, match=match):
            load_mechanism_description(_description_with(tmp_path, text))
    # Positive but more than the 10 kHz loop can place (observer 3 x 1000 Hz: omega h > 1).
    fast = _description_with(tmp_path, "study_loops:\n  micro_bandwidth: 1000\n")
    with pytest.raises(ValueError, match=r"study_loops.*micro_bandwidth.*omega h < 1"):
        study_loops(str(fast))
