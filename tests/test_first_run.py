"""The first run speaks, and refuses bad input before it compiles anything.

- a line per kernel numba compiles (with its estimate), and one when it is done, whatever the
  stream (a pipe here);
- a study's progress as a line every few seconds when stderr is not a terminal;
- ``microstage`` compiles only the laws its cases run;
- a bad ``--out`` or payload is refused before the warm-up;
- ``check``'s V-bound line says what happened: a margin when it holds.
"""

from __future__ import annotations

import argparse
import io
import time
from pathlib import Path

import pytest

from mami_drake import cli, warmup
from mami_drake.kernels.jit import njit


class Stop(Exception):
    pass


def test_compile_progress_writes_a_line_per_outermost_kernel_and_its_time():
    @njit
    def inner(x):
        return x + 1.0

    @njit
    def outer(x):
        return inner(x) * 2.0

    out = io.StringIO()
    with warmup.compile_progress(out):
        assert outer(1.0) == 4.0
        assert outer(2.0) == 6.0  # compiled already: no line
    lines = out.getvalue().splitlines()
    assert len(lines) == 2, lines  # inner compiles inside outer: one pair of lines
    assert lines[0].startswith("compiling outer (no estimate; once, then cached)")
    assert lines[1].startswith("compiled outer in ") and lines[1].endswith(" s")
    out = io.StringIO()

    @njit
    def after(x):
        return x

    after(1.0)  # outside the block: nothing is written anywhere
    assert out.getvalue() == ""


def test_a_law_period_is_named_by_its_law_with_its_estimate():
    assert warmup._describe("control_period_into__adaptive").startswith("the adaptive law's control period")
    assert warmup._estimate("control_period_into__adaptive") == warmup.ESTIMATES_S["control_period_into"]
    first = warmup._estimate("control_period_into__adaptive", first_period=True)
    assert first == warmup.ESTIMATES_S["control_period_into (first)"] > warmup.ESTIMATES_S["control_period_into"]
    assert warmup._estimate("no_such_kernel") is None


def test_a_piped_study_prints_a_progress_line_every_interval_and_at_the_end():
    from mami_drake.studies.runner import Progress

    out = io.StringIO()  # not a terminal
    bar = Progress(4, enabled=True, desc="montecarlo", unit="run", stream=out, interval=0.05)
    bar.update(1)
    time.sleep(0.3)
    bar.update(3)
    bar.close()
    lines = out.getvalue().splitlines()
    assert len(lines) >= 3, lines
    assert lines[0].startswith("montecarlo: 1/4 runs, ") and "left" in lines[0]
    assert lines[-1].startswith("montecarlo: 4/4 runs, ") and lines[-1].endswith("(done)")
    quiet = io.StringIO()
    Progress(4, enabled=False, desc="x", stream=quiet, interval=0.01).close()
    assert quiet.getvalue() == ""


def test_microstage_warms_only_the_laws_of_its_cases(monkeypatch, tmp_path):
    calls = []

    def record(**kw):
        calls.append(kw["laws"])
        raise Stop

    monkeypatch.setattr(warmup, "warm_up", record)
    with pytest.raises(Stop):
        cli.main(["microstage", "--short", "--out", str(tmp_path / "ms")])
    assert calls == [["adaptive", "robust"]]  # the study's cases, not every registered law


def _no_warm_up(**kw):
    raise AssertionError("warmed up before refusing the input")


def _subcommands() -> dict[str, argparse.ArgumentParser]:
    """Every command of the CLI, from its parser (a new command is covered the day it is added)."""
    (sub,) = [a for a in cli.build_parser()._actions if isinstance(a, argparse._SubParsersAction)]
    return dict(sub.choices)


ROOT = Path(__file__).resolve().parents[1]
NEEDS = {"montecarlo": ["--runs", "2"], "microstage": ["--short"],
         "iso9283": ["--scenario", str(ROOT / "models" / "scenarios" / "parallel_macro_micro.yaml")]}
"""What a command needs besides --out to get as far as its --out check."""
WITH_OUT = sorted(n for n, p in _subcommands().items() if any("--out" in a.option_strings for a in p._actions))


def test_the_commands_with_an_out_are_found():
    assert {"simulate", "montecarlo", "microstage", "diagram", "report", "iso9283"} <= set(WITH_OUT)


@pytest.mark.skipif(not __import__("os").path.isdir("/sys/kernel"), reason="needs a Linux /sys")
@pytest.mark.parametrize("command", WITH_OUT)
def test_an_out_the_file_system_refuses_is_refused_before_the_warm_up(command, monkeypatch, capsys):
    """/sys passes the permission bits for root but refuses a new directory (a run used to end
    in a traceback there, its results lost): every command refuses it first, in one line."""
    monkeypatch.setattr(warmup, "warm_up", _no_warm_up)
    out = "/sys/mami-drake-test/out" + (".png" if command == "diagram" else "")
    rc = cli.main([command, *NEEDS.get(command, []), "--out", out])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert err.startswith(f"mami-drake: error: --out {out}: cannot write in"), err
    assert err.count("error") == 1  # the prefix once


def _takes_a_value(action) -> bool:
    return bool(action.option_strings) and action.nargs is None and not isinstance(
        action, (argparse._StoreTrueAction, argparse._StoreFalseAction, argparse._HelpAction))


@pytest.mark.parametrize("command", sorted(_subcommands()))
def test_an_argument_error_names_the_program_and_the_command_once(command, capsys):
    """mami-drake: error: COMMAND: argument --X: expected one argument (the prefix was doubled:
    "mami-drake: error: mami-drake simulate: ...")."""
    option = next(o for a in _subcommands()[command]._actions if _takes_a_value(a) for o in a.option_strings)
    assert cli.main([command, option]) == 2
    err = capsys.readouterr().err.strip()
    assert err == f"mami-drake: error: {command}: argument {option}: expected one argument", err


PAYLOAD_REFUSED = {c: "payload.error 5 makes the plant's payload 180 kg" for c in
                   ("simulate", "reproduce", "faults", "robot", "control", "certificate")}
PAYLOAD_REFUSED.update({c: "--payload-error is simulate's" for c in ("montecarlo", "tradeoff", "microstage")})
"""Each command that takes --payload-error and runs on it (refused: the plant's payload is more than
its actuators move along the plan), or replaces it in every run (refused: it would be ignored)."""


@pytest.mark.parametrize("command", sorted(PAYLOAD_REFUSED))
def test_a_payload_error_the_actuators_cannot_carry_is_refused_before_the_warm_up(command, monkeypatch, capsys,
                                                                                   tmp_path):
    monkeypatch.setattr(warmup, "warm_up", _no_warm_up)
    rc = cli.main([command, *NEEDS.get(command, []), "--payload-error", "5", "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert err.startswith("mami-drake: error: ") and PAYLOAD_REFUSED[command] in err, err
    assert not (tmp_path / "run").exists()
    if command == "simulate":
        rc = cli.main(["simulate", "--payload-error", "-1", "--out", str(tmp_path / "run")])
        assert rc == 2 and "non-positive" in capsys.readouterr().err


def test_every_command_that_takes_a_payload_error_is_judged_above():
    """A command with --payload-error that runs simulations is in PAYLOAD_REFUSED; the others
    compute without running one (report: the model at that payload; diagram: the picture;
    certify: the a-priori bound)."""
    takes = {n for n, p in _subcommands().items() if any("--payload-error" in a.option_strings for a in p._actions)}
    assert takes - set(PAYLOAD_REFUSED) == {"report", "diagram", "certify"}


def _d(**kw):
    d = {"holds": True, "v_margin": 0.5, "atol": 1e-12, "worst_relative_violation": -0.25, "rtol": 1e-6}
    d.update(kw)
    return d


def test_the_v_bound_line_says_what_happened():
    text = cli._v_bound_text(_d())
    assert text == "holds, 0.5 below the bound at the closest sample, smallest relative margin 0.25"
    assert "violation" not in text
    text = cli._v_bound_text(_d(v_margin=-3e-13, worst_relative_violation=-1e-14))
    assert text == "holds within tolerance (atol 1e-12): 3e-13 above the raw bound at the closest sample, within atol"
    text = cli._v_bound_text(_d(v_margin=-2e-7, worst_relative_violation=4e-7))
    assert text.endswith("2e-07 above the raw bound at the closest sample, 4e-07 relative (<= rtol 1e-06)")
    text = cli._v_bound_text(_d(holds=False, v_margin=-0.1, worst_relative_violation=0.02))
    assert text == "VIOLATED, 0.1 above the bound at the closest sample, worst relative violation 0.02 (> rtol 1e-06)"


def test_the_monte_carlo_speaks_when_piped(capsys, tmp_path, monkeypatch):
    """Its progress is a line every few seconds and one at the end when stderr is not a
    terminal (capsys is not one), where it used to print nothing until the end."""
    import mami_drake.studies.runner as runner

    monkeypatch.setattr(runner, "PIPED_INTERVAL_S", 0.5)
    rc = cli.main(["montecarlo", "--runs", "2", "--duration", "0.05", "--processes", "1", "--out",
                   str(tmp_path / "mc")])
    err = capsys.readouterr().err
    assert rc == 0, err
    progress = [x for x in err.splitlines() if x.startswith("monte carlo: ")]
    assert progress and progress[-1].startswith("monte carlo: 2/2 runs, ") and progress[-1].endswith("(done)"), err
