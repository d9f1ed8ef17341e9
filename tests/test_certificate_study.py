"""``mami-drake certificate``: the three laws' runs on the study runner (journal, --resume)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mami_drake.cli import main
from mami_drake.studies import certificate


def test_a_resumed_certificate_study_reuses_every_run_and_writes_the_same_outputs(tmp_path, capsys):
    out = tmp_path / "cert"
    argv = ["certificate", "--out", str(out), "--duration", "0.25", "--processes", "1"]
    assert main(argv) == 0
    capsys.readouterr()
    journal = out / "certificate.journal"
    lines = journal.read_text().splitlines()
    assert json.loads(lines[0])["study"] == "certificate" and len(lines) == 1 + len(certificate.LAWS)
    written = {name: (out / name).read_bytes() for name in ("certificate.md", "certificate.json")}
    assert set(json.loads(written["certificate.json"])["runs"]) == set(certificate.LAWS)
    assert main(argv + ["--resume"]) == 0
    captured = capsys.readouterr()
    assert f"resuming certificate from {journal}: 3 finished runs reused" in captured.err.splitlines()
    for name, data in written.items():
        assert (out / name).read_bytes() == data, name
    assert (out / "certificate_envelopes.png").stat().st_size > 0


def test_the_journal_gives_back_the_check_bit_for_bit(tmp_path):
    out = tmp_path / "j"
    fresh = certificate.certificate_runs(duration=0.25, laws=("robust, oracle bounds",), journal=out)
    again = certificate.certificate_runs(duration=0.25, laws=("robust, oracle bounds",), journal=out, resume=True)
    a, b = fresh["robust, oracle bounds"], again["robust, oracle bounds"]
    assert a.as_dict() == b.as_dict()
    for name in ("t", "measured", "envelope", "envelope_l1", "envelope_ellipsoid", "envelope_sampled_theorem1"):
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None and y is None) or np.array_equal(x, y), name
    assert all(np.array_equal(a.continuous[k], b.continuous[k]) for k in a.continuous)
    assert np.array_equal(a.inputs.W, b.inputs.W) and a.inputs.H == b.inputs.H
    assert a.sampled_theorem1 == b.sampled_theorem1  # its tuples restored from the journal's lists


@pytest.mark.parametrize("bad", [["--duration", "0.1"], ["--processes", "0"], ["--payload-error", "-2"],
                                 ["--bogus"]])
def test_bad_input_is_one_line_and_exit_2(bad, tmp_path, capsys):
    out = tmp_path / "x"
    assert main(["certificate", "--out", str(out), *bad]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mami-drake"), err
    assert not out.exists()  # refused before anything (the journal) is written
