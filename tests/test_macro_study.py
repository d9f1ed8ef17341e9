"""``mami-drake macro``: the macro study on the study runner (journal, --resume), and its bad input."""

from __future__ import annotations

import json

import pytest

from mami_drake.cli import main
from mami_drake.studies import macro

SHORT = ["--duration", "0.25", "--cases", "0", "--laws", "adaptive", "--payload-errors", "0.2,-0.2"]


def test_a_resumed_macro_study_reuses_every_task_and_writes_the_same_table(tmp_path, capsys):
    out = tmp_path / "macro"
    argv = ["macro", "--out", str(out), *SHORT, "--processes", "1"]
    assert main(argv) == 0
    first = capsys.readouterr()
    assert "macro: 2 runs, 0 failed" in first.out
    journal = out / "macro.journal"
    lines = journal.read_text().splitlines()
    assert json.loads(lines[0])["study"] == "macro" and len(lines) == 3  # the header and one line per task
    table, rows = (out / "macro.md").read_bytes(), (out / "macro.json").read_bytes()
    assert [r["payload_error"] for r in json.loads(rows)] == [0.2, -0.2]
    assert all(r["status"] == "ok" for r in json.loads(rows))
    assert main(argv + ["--resume"]) == 0
    assert f"resuming macro from {journal}: 2 finished runs reused" in capsys.readouterr().err.splitlines()
    assert (out / "macro.md").read_bytes() == table  # the timing columns too: nothing ran again
    assert (out / "macro.json").read_bytes() == rows


def test_each_task_writes_its_actuation_file_in_a_folder_of_its_own(tmp_path):
    case = macro.CASES[1]
    paths = {macro.write_actuation(case, macro.task_folder(tmp_path, law, pe))
             for law in ("adaptive", "robust") for pe in (0.2, -0.2)}
    assert len(paths) == 4  # parallel workers never write the same file
    assert len({open(p).read() for p in paths}) == 1  # the same actuation in each


def test_a_resume_of_another_study_is_refused_in_one_line(tmp_path, capsys):
    out = tmp_path / "macro"
    out.mkdir()
    (out / "macro.journal").write_text(json.dumps({"study": "macro", "params": {"duration": 9.0}}) + "\n")
    assert main(["macro", "--out", str(out), *SHORT, "--processes", "1", "--resume"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot resume" in err[0]


@pytest.mark.parametrize("bad", [
    ["--cases", "99"], ["--cases", "x"], ["--laws", "nonsense"], ["--payload-errors", "-1.5"],
    ["--duration", "0.1"], ["--duration", "nan"], ["--processes", "0"], ["--bogus"],
])
def test_bad_input_is_one_line_and_exit_2_before_anything_is_written(bad, tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["macro", "--out", str(out), *SHORT, *bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mami-drake"), err
    assert not out.exists()


def test_python_m_is_the_same_command_with_the_scripts_space_separated_lists(tmp_path, capsys):
    # the script's old form, a negative value first: read as the list it is, not as a stray 0.2
    argv = ["--out", str(tmp_path / "x"), "--payload-errors", "-0.2", "0.2", "--cases", "0", "99"]
    assert macro.main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"mami-drake: error: cases: no case 99; the cases are 0..{len(macro.CASES) - 1}"]
    assert macro._comma_joined(["--laws", "adaptive", "robust", "--cases", "0", "1", "--duration", "0.3"]) == [
        "--laws=adaptive,robust", "--cases=0,1", "--duration", "0.3"]
