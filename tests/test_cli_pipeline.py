"""The command line's checks before a run, vector options, and what its summaries say."""

from __future__ import annotations

import numpy as np
import pytest

from mami_drake import cli
from mami_drake.cli import _join_negative_values, _scenario_from_args, build_parser, main


def _no_run(monkeypatch):
    """Every study's entry point raises if called: a refusal must come before any run."""
    import mami_drake.simulation as simulation
    import mami_drake.studies.comparison as comparison
    import mami_drake.studies.faults as faults
    import mami_drake.studies.montecarlo as montecarlo
    import mami_drake.studies.tradeoff as tradeoff

    def ran(*args, **kwargs):
        raise AssertionError("the run started")

    monkeypatch.setattr(simulation, "simulate", ran)
    for module, name in ((montecarlo, "run_montecarlo"), (tradeoff, "run_tradeoff"), (faults, "run_faults"),
                         (comparison, "reproduce_on_judges"), (comparison, "reproduce")):
        monkeypatch.setattr(module, name, ran)


COMMANDS = {
    "simulate": ["simulate", "--duration", "0.05"],
    "montecarlo": ["montecarlo", "--runs", "2", "--duration", "0.05"],
    "tradeoff": ["tradeoff", "--duration", "0.05"],
    "faults": ["faults", "--duration", "0.05"],
    "reproduce": ["reproduce", "--duration", "0.05"],
}


@pytest.mark.parametrize("command", list(COMMANDS))
@pytest.mark.parametrize("place", ["an existing file", "below a file"])
def test_a_bad_out_is_refused_before_the_run(command, place, tmp_path, monkeypatch, capsys):
    _no_run(monkeypatch)
    blocker = tmp_path / "results.txt"
    blocker.write_text("a user's file")
    out = blocker if place == "an existing file" else blocker / "run"
    assert main([*COMMANDS[command], "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--out" in err and str(blocker) in err
    assert "is an existing file" in err if place == "an existing file" else "is a file" in err
    assert blocker.read_text() == "a user's file"


def test_diagram_and_html_files_are_checked_before_the_run(tmp_path, monkeypatch, capsys):
    _no_run(monkeypatch)
    assert main(["diagram", "--out", str(tmp_path)]) == 2
    assert "is an existing directory, not a file" in capsys.readouterr().err
    assert main(["simulate", "--duration", "0.05", "--out", str(tmp_path / "o"), "--html", str(tmp_path)]) == 2
    assert "--html" in capsys.readouterr().err


VECTOR_OPTIONS = {
    "simulate": (["simulate", "--path-direction", "-1,-1,0", "--initial-offset", "-0.001,0,0", "--out", "X"],
                 dict(path_direction=(-1.0, -1.0, 0.0), initial_offset=(-0.001, 0.0, 0.0))),
    "montecarlo": (["montecarlo", "--runs", "1", "--max-offset", "-0.001,0,0", "--out", "X"],
                   dict(max_offset=(-0.001, 0.0, 0.0))),
    "tradeoff": (["tradeoff", "--scales", "-1e4,2e4", "--time-steps", "-1e-3", "--payload-errors", "-0.2,0.2",
                  "--out", "X"], dict(scales=(-1e4, 2e4), time_steps=(-1e-3,), payload_errors=(-0.2, 0.2))),
    "check": (["check", "log.npz", "--lambdas", "-1,2,3,4,5,6"], dict(lambdas=(-1.0, 2.0, 3.0, 4.0, 5.0, 6.0))),
}


@pytest.mark.parametrize("command", list(VECTOR_OPTIONS))
def test_negative_numbers_work_in_every_vector_option(command):
    argv, expected = VECTOR_OPTIONS[command]
    args = build_parser().parse_args(_join_negative_values(argv))
    for name, value in expected.items():
        assert getattr(args, name) == value, name
    if command == "simulate":
        s = _scenario_from_args(args)
        assert s.motion.path_direction == [-1.0, -1.0, 0.0] and s.motion.initial_offset == [-0.001, 0.0, 0.0]
    # every option that takes comma-separated numbers is covered here
    covered = {a for argv, _ in VECTOR_OPTIONS.values() for a in argv if a.startswith("--")} - {"--runs", "--out"}
    assert covered == cli._VECTOR_OPTIONS


def test_the_summary_names_a_violated_verdict_and_chattering(tmp_path, capsys):
    # s = 1e6 at 1 kHz: the robust term saturates and flips sign each sample (measured: TV
    # 3480 N m in 0.3 s, 59x the planned motion's 59 N m) and V leaves its bound.
    assert main(["simulate", "--q-scale", "1e6", "--duration", "0.3", "--out", str(tmp_path / "a")]) == 0
    line = capsys.readouterr().out.strip()
    assert "V bound (Eq. 94) VIOLATED" in line and "the torque chatters" in line
    # the paper's s = 2e4: neither (TV 1.2x the planned motion's)
    assert main(["simulate", "--duration", "0.3", "--out", str(tmp_path / "b")]) == 0
    line = capsys.readouterr().out.strip()
    assert "VIOLATED" not in line and "chatters" not in line
    # and check on that run's log: "holds" is never beside a headroom above the bound, except
    # within the stated tolerance
    assert main(["check", str(tmp_path / "b" / "log.npz")]) == 0
    for text in capsys.readouterr().out.splitlines():
        if "holds" in text and "above the bound" in text.split(";")[0]:
            assert "within tolerance" in text, text
        assert "margin -" not in text, text


def test_scenario_text_goes_on_top_of_the_file_and_under_the_shortcuts(tmp_path, capsys):
    from mami_drake.scenario import paper_scenario_path

    argv = ["simulate", "--scenario", str(paper_scenario_path()),
            "--scenario-text",
            "{plant: {kind: exact}, simulator: {accuracy: 1.0e-9}, control: {law: !Robust {bounds: interval}}}",
            "--q-scale", "1e4", "--out", "X"]
    s = _scenario_from_args(build_parser().parse_args(argv))
    assert s.plant.kind == "exact" and s.simulator.accuracy == 1e-9
    assert s.simulator.integration_scheme == "runge_kutta3"  # a nested mapping sets only what it names
    assert s.control.law.bounds == "interval" and s.control.law.q_scale == 1e4  # the shortcut on top
    assert s.plant.time_step == 1e-3 and s.control.law.form == "weighted"  # the file's, kept
    s = _scenario_from_args(build_parser().parse_args([*argv[:-4], "--plant", "sap", "--out", "X"]))
    assert s.plant.kind == "sap"
    # a bad field: one line naming the option and the field, exit 2, before any run
    assert main(["simulate", "--scenario-text", "{simulator: {acuracy: 1}}", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "--scenario-text" in err and "acuracy" in err and "'simulator'" in err


SHORTCUT_VALUES = {
    "--mechanism": ["serial"], "--actuation": ["ideal"],
    "--payload-error": ["0.1"], "--frequency": ["0.4"], "--amplitude": ["0.1"],
    "--path-direction": ["0,1,0"], "--duration": ["0.4"], "--time-step": ["5e-4"], "--control-period": ["2e-3"],
    "--robust-form": ["paper"], "--bounds": ["interval"], "--q-scale": ["1e4"], "--relative-uncertainty": ["0.3"],
    "--hold-compensation": [], "--seed": ["7"], "--plant": ["exact"], "--controller-sampling": ["continuous"],
    "--encoder-counts": ["4096"], "--encoder-noise": ["1e-6"], "--velocity-estimate": ["difference"],
    "--payload-step-time": ["1.0"], "--payload-step": ["0.1", "--payload-step-time", "1.0"],
    "--torque-limit-macro": ["100"], "--torque-limit-micro": ["5"], "--controller-backend": ["python"],
    "--integrator-accuracy": ["1e-9"], "--initial-offset": ["0.001,0,0"],
}


def test_every_shortcut_reaches_its_scenario_field():
    # One table (cli._SHORTCUTS): each row's option sets the field it names, and nothing else.
    from mami_drake.scenario import Scenario

    build_parser()
    assert {flag for flag, _, _ in cli._SHORTCUTS} == set(SHORTCUT_VALUES)
    for flag, target, _ in cli._SHORTCUTS:
        args = build_parser().parse_args(["simulate", flag, *SHORTCUT_VALUES[flag], "--out", "X"])
        s = _scenario_from_args(args)
        def at(scenario, path=target):
            for name in path.split("."):
                scenario = getattr(scenario, name)
            return scenario

        given = getattr(args, cli._dest(flag))
        assert at(s) == (list(given) if isinstance(given, tuple) else given) and at(s) != at(Scenario()), flag
        # nothing else changed: the same scenario with that one field put back is the default
        owner_path, _, leaf = target.rpartition(".")
        owner = at(s, owner_path) if owner_path else s
        setattr(owner, leaf, at(Scenario()))
        if flag == "--payload-step":
            s.payload.step_time = None
        assert s == Scenario(), flag


def _v_leaving_log(compliant: bool) -> dict:
    """A log whose V leaves its bound (Eq. 94): eps_x grows from rest to 0.3 m in 0.2 s (V0 = 0,
    V_bound <= 1/(4 delta_m) = 0.126, V reaches 8x that); with ``compliant_joints`` the log of a
    plant on compliant gears."""
    t = np.linspace(0.0, 0.2, 201)
    eps, eps_dot = np.zeros((t.size, 6)), np.zeros((t.size, 6))
    eps[:, 0] = 0.3 * (t / 0.2) ** 2
    eps_dot[:, 0] = 0.6 * t / 0.2**2
    log = {"t": t, "eps": eps, "eps_dot": eps_dot}
    if compliant:
        log["compliant_joints"] = np.array([0, 1, 2])
    return log


@pytest.mark.parametrize("compliant", [False, True])
def test_check_on_compliant_gears_says_the_rigid_v_bound_is_not_applicable(tmp_path, capsys, compliant):
    """Theorem 1 is of the rigid plant of Eq. (1). On compliant gears V left its bound on every (b)
    run and `check` exited 3 for it; its hypotheses do not hold there, so the verdict is "not
    applicable (compliant gears ...)" and the exit 0 (as the a-posteriori certificate's). The same
    log on a rigid plant is a violation, exit 3."""
    from mami_drake.analysis import check_lyapunov_log
    from mami_drake.control.gains import FeedbackGains

    log = _v_leaving_log(compliant)
    r = check_lyapunov_log(log, FeedbackGains())
    assert not r.holds and r.worst_relative_violation > 1.0  # V is far above its bound either way
    assert r.compliant_gears is compliant and r.assumptions_hold is not compliant
    np.savez(tmp_path / "log.npz", **log)
    code = main(["check", str(tmp_path / "log.npz")])
    out = capsys.readouterr().out
    line = next(x for x in out.splitlines() if x.startswith("  Theorem 1 V bound:"))
    if compliant:
        assert code == 0 and line.startswith("  Theorem 1 V bound: not applicable (compliant gears")
        assert "V left its bound" in line and "VIOLATED" not in line
    else:
        assert code == 3 and "VIOLATED" in line


def test_the_simulate_summary_on_compliant_gears_does_not_call_v_leaving_its_bound_a_violation():
    """The summary of a run whose V left its bound: VIOLATED on the rigid plant, "not applicable
    on compliant gears" on a (b) plant (the log's compliant_joints), the worst violation named in both."""
    from mami_drake.analysis import check_lyapunov_log
    from mami_drake.control.gains import FeedbackGains
    from mami_drake.simulation import Scenario

    for compliant in (False, True):
        check = check_lyapunov_log(_v_leaving_log(compliant), FeedbackGains()).as_dict()
        metrics = {"peak_position_error": 1e-3, "peak_small_joint_excursion": 0.01, "peak_torque_norm": 100.0,
                   "lyapunov_check": check}
        line = cli._summary(Scenario(), metrics)
        assert f"{check['worst_relative_violation']:.3g}" in line
        assert ("VIOLATED" in line) is not compliant
        assert ("not applicable on compliant gears" in line) is compliant


@pytest.mark.parametrize(("word", "code"), [("holds", 0), ("VIOLATED", 3), ("HYPOTHESIS FAILED", 4)])
def test_check_exits_with_the_a_priori_tiers_verdict(tmp_path, capsys, monkeypatch, word, code):
    """The a-priori tier's verdict sets check's exit as the (b) tier's does: a failed hypothesis
    (the envelope does not apply to the run) 4, a violated envelope 3 (on a log whose other checks
    pass: the compliant log's rigid V bound is not applicable, so it alone would exit 0)."""
    line = f"  certificate (a priori): {word}" + (" (the a-priori envelope does not apply to this run)"
                                                 if word == "HYPOTHESIS FAILED" else "")
    monkeypatch.setattr(cli, "_a_priori_comparison", lambda log, metrics: [line])
    np.savez(tmp_path / "log.npz", **_v_leaving_log(compliant=True))
    assert main(["check", str(tmp_path / "log.npz")]) == code
    assert line in capsys.readouterr().out
