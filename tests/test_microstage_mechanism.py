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


def test_each_mechanism_runs_b_with_its_own_loops():
    """(b), (d) and the fault rows take the loops of the mechanism's shipped (b) scenario (the
    industrial one: centring at 3 Hz, the micro loop at 70 Hz with its observer at 5x; the paper's
    mechanism: 1 Hz, 50 Hz, 4x); a bandwidth given to the study (the CLI's --centering-bandwidth)
    overrides the scenario's; a description without a shipped scenario runs the paper mechanism's."""
    from mami_drake.studies.microstage import fault_cases, sap_cases, shipped_scenario_path

    for mechanism, loops in (("parallel", (1.0, 50.0, 4.0)), ("industrial", (3.0, 70.0, 5.0))):
        cases = [c for c in study_cases(duration=0.3, payload_errors=(0.2, -0.2), mechanism=mechanism)
                 if c.name.startswith("macro_micro")]
        cases += sap_cases(duration=0.3, payload_errors=(0.2,), mechanism=mechanism)
        cases += fault_cases(duration=0.3, mechanism=mechanism)
        assert len(cases) == 8
        for c in cases:
            e = c.scenario.endpoint
            assert (e.centering.bandwidth, e.loop.bandwidth, e.loop.observer_ratio) == loops, c.name
            assert e.centering.enabled and e.centering.track == "virtual" and e.centering.joints == "macro"
    (b,) = [c for c in study_cases(duration=0.3, payload_errors=(0.2,), mechanism="industrial",
                                   centering_bandwidth=2.0) if c.name == "macro_micro+20%"]
    assert b.scenario.endpoint.centering.bandwidth == 2.0
    assert shipped_scenario_path("serial").name == "serial_macro_micro.yaml"
    assert shipped_scenario_path("my_robot").name == "parallel_macro_micro.yaml"  # a description without one


def test_the_shipped_macro_alone_scenarios_are_the_ones_the_study_derives():
    """models/scenarios/<mechanism>_macro_alone.yaml is (a) as the study derives it from (b): the
    same plant welded, the same law, sensor and compensation, the 5 Hz macro loop."""
    from mami_drake.scenario import load_scenario
    from mami_drake.studies.microstage import macro_alone_scenario, macro_micro_scenario, shipped_scenario_path

    for mechanism in ("parallel", "industrial", "serial", "parallel-drake"):
        assert shipped_scenario_path(mechanism, "macro_alone").name == f"{mechanism}_macro_alone.yaml"
        shipped = load_scenario(shipped_scenario_path(mechanism, "macro_alone"))
        assert shipped == macro_alone_scenario(macro_micro_scenario(mechanism)), mechanism
