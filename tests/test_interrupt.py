"""Ctrl-C of a study, as a terminal sends it: one line, an intact journal, no worker left, and a
``--resume`` that says how many runs it reused and completes the study; and one line with exit
130 whenever it lands (in the imports, the warm-up, a compiled kernel's call)."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time

import psutil
import pytest

from mami_drake.cli import INTERRUPTED_EXIT

RUNS = 16
STUDY = ["montecarlo", "--runs", str(RUNS), "--duration", "0.2", "--seed", "2"]
KEPT_BEFORE_CTRL_C = 2  # journal records to wait for: the study is under way, far from done


_PROGRESS = re.compile(r"[\w ]+: \d+/\d+ \w+, \d+ s(, about \d+ s left)?( \(done\))?")
"""A study's piped progress line (studies/runner.py's Progress)."""


def _messages(stderr: str) -> list[str]:
    """stderr's lines without the progress ones: the piped progress of a study and the kernels'
    compile lines (warmup.compile_progress)."""
    return [x for x in stderr.strip().splitlines()
            if not _PROGRESS.fullmatch(x) and not x.startswith(("compiling ", "compiled "))]


def _cli(*args: str) -> list[str]:
    return [sys.executable, "-c", "import sys; from mami_drake.cli import main; sys.exit(main())", *args]


def _records(journal) -> list[dict]:
    lines = journal.read_text().splitlines()
    header = json.loads(lines[0])  # every line parses: nothing was cut
    assert header["study"] == "montecarlo"
    return [json.loads(line) for line in lines[1:]]


@pytest.mark.slow
def test_ctrl_c_of_a_study_is_one_line_and_resume_reuses_the_journal(tmp_path):
    out = tmp_path / "mc"
    journal = out / "montecarlo.jsonl"
    # its own session, so that the SIGINT goes to the whole process group, as a terminal's Ctrl-C
    # does: the CLI and the embedded cluster's nanny and worker processes alike
    # SIGINT at its default in the child, as in a terminal: a child inherits an ignored SIGINT
    # (Python then installs no KeyboardInterrupt handler), and the test process may have it
    # ignored (a CI started in the background by a non-interactive shell: the study then ran to
    # its end and exited 0).
    proc = subprocess.Popen(_cli(*STUDY, "--processes", "2", "--out", str(out)), stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    try:
        deadline = time.monotonic() + 900  # a cold start on a loaded 2-core machine is slow
        while not (journal.is_file() and len(journal.read_text().splitlines()) > KEPT_BEFORE_CTRL_C):
            assert proc.poll() is None, proc.communicate()
            assert time.monotonic() < deadline, "the study wrote no journal records"
            time.sleep(0.1)
        workers = psutil.Process(proc.pid).children(recursive=True)
        assert len(workers) >= 2  # the embedded cluster's processes
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == INTERRUPTED_EXIT, stderr
    lines = _messages(stderr)
    assert len(lines) == 1, stderr
    kept = _records(journal)
    assert KEPT_BEFORE_CTRL_C <= len(kept) < RUNS
    assert lines[0] == (f"mami-drake: interrupted: {len(kept)} finished runs kept in {journal}; "
                        "the same command with --resume runs only the rest")
    assert stdout == ""  # no summary of a study that did not finish
    psutil.wait_procs(workers, timeout=30)
    assert not [w.pid for w in workers if w.is_running() and w.status() != psutil.STATUS_ZOMBIE]

    done = subprocess.run(_cli(*STUDY, "--processes", "1", "--out", str(out), "--resume"), capture_output=True,
                          text=True, timeout=900)
    assert done.returncode == 0, done.stderr
    assert f"resuming montecarlo from {journal}: {len(kept)} finished runs reused" in done.stderr.splitlines()
    records = _records(journal)
    assert sorted(r["index"] for r in records) == list(range(RUNS))
    # the runs kept before the interrupt are the ones the resumed study reports, bit for bit
    summary = json.loads((out / "montecarlo.json").read_text())
    by_index = {r["index"]: r["result"] for r in records}
    for r in kept:
        assert by_index[r["index"]] == r["result"]
    assert summary["n_runs"] == RUNS


SIGINT_DELAYS = (0.3, 1.5, 3.0, 6.0, 10.0)
"""When the Ctrl-C lands after the start of ``microstage --short`` [s] (warm kernel cache): in
the imports (0.3 s: numba's and llvmlite's; 1.5 s: pydrake's, whose initialization used to log
"Could not initialize pydrake" with a stack), loading the compiled kernels, and in the study's
runs (numba kernels called from Drake's Calc methods; the study takes about 40 s), where a
KeyboardInterrupt inside a compiled call used to surface as ``SystemError: CPUDispatcher(...)
returned a result with an exception set`` and a 37-line traceback with exit 1. Before the fix
the first two ended in a traceback (exit -2 and 1)."""


INTERRUPTED_LINE = re.compile(r"mami-drake: interrupted(: \d+ finished runs? kept in \S+microstage\.journal; "
                              r"the same command with --resume runs only the rest)?")
"""The one line: the study runs on the runner, so once its journal exists the line says what it kept."""


def test_ctrl_c_at_any_moment_is_one_line_and_exit_130(tmp_path):
    # In this process (--processes 1: the compiled calls run here), and at the last delay on the
    # runner's local Dask workers, which ignore SIGINT and log nothing once the study stops.
    for k, delay in enumerate(SIGINT_DELAYS):
        out = tmp_path / f"ms{k}"
        engine = () if k == len(SIGINT_DELAYS) - 1 else ("--processes", "1")
        proc = subprocess.Popen(_cli("microstage", "--short", "--out", str(out), *engine), stdout=subprocess.PIPE,
                                stderr=subprocess.PIPE, text=True, start_new_session=True,
                                preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        try:
            time.sleep(delay)
            assert proc.poll() is None, proc.communicate()  # still running: the Ctrl-C lands in it
            os.killpg(proc.pid, signal.SIGINT)
            stdout, stderr = proc.communicate(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
        lines = _messages(stderr)
        assert proc.returncode == INTERRUPTED_EXIT, (delay, stderr)
        assert len(lines) == 1 and INTERRUPTED_LINE.fullmatch(lines[0]), (delay, stderr)
        # stdout: at most the line naming the runs (mechanism, plant, duration, motion), no table
        assert all(x.startswith("microstage: 8 cases of parallel") for x in stdout.splitlines()), stdout


@pytest.fixture
def sigint_default():
    """Python's own SIGINT handler for the test (this process may have SIGINT ignored, as a CI
    started in the background does), the previous one put back after."""
    previous = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, previous)


def _report_raising(monkeypatch, body):
    from mami_drake import cli

    monkeypatch.setattr(cli, "_cmd_report", lambda args: body())
    return cli.main(["report"])


def test_a_systemerror_from_a_compiled_call_is_the_interrupt(monkeypatch, capsys):
    """numba's dispatcher returning with the KeyboardInterrupt set: a SystemError caused by it."""

    def body():
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as exc:
            raise SystemError("CPUDispatcher(<function reduced_state_warm>) returned a result with an "
                              "exception set") from exc

    assert _report_raising(monkeypatch, body) == INTERRUPTED_EXIT
    assert capsys.readouterr().err.strip().splitlines() == ["mami-drake: interrupted"]


def test_an_error_raised_while_an_interrupt_is_pending_is_the_interrupt(monkeypatch, capsys, sigint_default):
    """The chain lost (a library re-raised its own error): SIGINT's handler noted the Ctrl-C."""

    def body():
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)  # the handler runs here
        except KeyboardInterrupt:
            pass  # swallowed, as a library's cleanup might
        raise RuntimeError("an error with no chain")

    before = signal.getsignal(signal.SIGINT)
    assert _report_raising(monkeypatch, body) == INTERRUPTED_EXIT
    assert capsys.readouterr().err.strip().splitlines() == ["mami-drake: interrupted"]
    assert signal.getsignal(signal.SIGINT) is before  # main(argv) leaves the caller's handler in place


def test_an_interrupt_the_command_swallowed_still_ends_it_as_interrupted(monkeypatch, capsys, sigint_default):
    def body():
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)
        except KeyboardInterrupt:
            pass
        return 0

    assert _report_raising(monkeypatch, body) == INTERRUPTED_EXIT
    assert capsys.readouterr().err.strip().splitlines() == ["mami-drake: interrupted"]


def test_an_unrelated_internal_error_still_propagates(monkeypatch):
    def body():
        raise SystemError("a real bug")

    with pytest.raises(SystemError, match="a real bug"):
        _report_raising(monkeypatch, body)
