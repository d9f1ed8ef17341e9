"""The command line: outputs of a run, and one-line errors with exit code 2."""

from __future__ import annotations

import argparse
import json
import subprocess
import sys

import numpy as np
import pytest

from mami_drake.cli import main
from mami_drake.simulation import LOG_FIELDS


def test_simulate_writes_log_metrics_and_plot(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(
        [
            "simulate",
            "--controller",
            "robust",
            "--payload-error",
            "0.2",
            "--frequency",
            "0.5",
            "--amplitude",
            "0.15",
            "--duration",
            "0.3",
            "--time-step",
            "1e-3",
            "--out",
            str(out),
            "--robust-form",
            "weighted",
            "--bounds",
            "interval",
            "--q-scale",
            "1e4",
            "--seed",
            "3",
        ]
    )
    assert rc == 0
    log = np.load(out / "log.npz")
    assert set(LOG_FIELDS) <= set(log.files)
    n = len(log["t"])
    assert n == 301  # samples at 0, 1 ms, ..., 0.3 s
    assert log["phi"].shape == (n, 6) and log["eps"].shape == (n, 6) and log["torque"].shape == (n, 6)
    metrics = json.loads((out / "metrics.json").read_text())
    for key in (
        "peak_error_x",
        "rms_error_theta",
        "peak_small_joint_excursion",
        "peak_torque_norm",
        "rms_torque_norm",
        "torque_total_variation",
        "wall_time_s",
    ):
        assert np.isfinite(metrics[key]), key
    ctrl = metrics["scenario"]["control"]["law"]
    assert ctrl["bounds"] == "interval" and ctrl["q_scale"] == 1e4
    np.testing.assert_allclose(metrics["peak_error_x"], np.max(np.abs(log["e"][:, 0])))
    assert (out / "run.png").stat().st_size > 10_000
    out_text = capsys.readouterr().out
    assert "peak position error" in out_text
    # The paper's mechanism turns only: every phi in rad, every effort in N m.
    units = metrics["units"]
    assert units["peak_small_joint_excursion"] == "rad" and units["peak_torque_norm"] == "N m"
    assert units["peak_small_joint_excursion_per_joint"] == ["rad"] * 3
    assert "peak_force_norm" not in metrics and "peak_small_joint_excursion_m" not in metrics
    assert f"peak small-joint excursion {metrics['peak_small_joint_excursion']:.4g} rad, peak torque " in out_text
    assert metrics["time_at_position_limit_s"] == 0.0


BAD = [
    (["simulate", "--controller", "pid", "--out", "X"], "invalid choice: 'pid'"),
    (["simulate", "--duration", "two", "--out", "X"], "invalid float value: 'two'"),
    (["simulate", "--payload-error", "-1.5", "--out", "X"], "makes the plant's payload mass non-positive"),
    # +500 %: the plant's 180 kg plate needs 13.56 N m of a small joint's 8 at t = 0 (it failed at
    # t = 0.174 s, Assumption 1, before it was checked up front)
    (["simulate", "--payload-error", "5", "--out", "X"],
     "payload.error 5 makes the plant's payload 180 kg (nominal 30 kg), more than its actuators move along the "
     "planned motion: the planned motion needs 13.56 N m at leg1_small_joint (limit 8 N m) at t=0 s"),
    (["simulate", "--mechanism", "industrial", "--payload-error", "0.2", "--torque-limit-micro", "5", "--out", "X"],
     "the planned motion needs 5.478 N at stage_x (limit 5 N)"),  # a slide's effort in N
    (["simulate", "--time-step", "0", "--out", "X"], "time_step must be a positive finite number"),
    (["simulate", "--time-step=-1e-3", "--out", "X"], "time_step must be a positive finite number"),
    (["simulate", "--duration", "0", "--out", "X"], "duration must be a positive finite number"),
    (["simulate", "--duration", "nan", "--out", "X"], "duration must be a positive finite number"),
    (["simulate", "--q-scale", "-1", "--out", "X"], "q_scale must be positive and finite"),
    (
        ["simulate", "--amplitude", "1.5", "--out", "X"],
        "leaves the workspace at t=0.325 s: leg 2 cannot reach",
    ),
    (["simulate", "--initial-offset", "0.1,0.2", "--out", "X"], "expected DX,DY,DTHETA"),
    (["simulate", "--initial-offset", "2,0,0", "--out", "X"],
     "the initial offset (2.0, 0.0, 0.0) is outside the workspace: leg 1 cannot reach"),
    (
        ["simulate", "--robust-form", "paper", "--duration", "0.05", "--out", "X"],
        "Assumption 1 of Theorem 1 fails at t=0 s",
    ),
    (["simulate", "--frobnicate", "--out", "X"], "unrecognized arguments: --frobnicate"),
    (["launch"], "invalid choice: 'launch'"),
]


@pytest.mark.parametrize("argv,message", BAD, ids=[" ".join(a[:3]) for a, _ in BAD])
def test_bad_input_is_one_line_and_exit_2(argv, message, capsys, tmp_path):
    argv = [str(tmp_path / "o") if a == "X" else a for a in argv]
    rc = main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2
    assert len(err.splitlines()) == 1, err
    assert err.startswith("mami-drake: error:")
    assert message in err


def test_entry_point_exits_2_without_traceback(tmp_path):
    proc = subprocess.run(
        [sys.executable, "-m", "mami_drake.cli", "simulate", "--controller", "nope", "--out", str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.strip().splitlines()[-1].startswith("mami-drake: error:")


def test_exact_plant_options_reach_the_scenario(tmp_path):
    out = tmp_path / "exact"
    rc = main(["simulate", "--plant", "exact", "--controller-sampling", "continuous",
               "--integrator-accuracy", "1e-7", "--duration", "0.1", "--out", str(out)])
    assert rc == 0
    scenario = json.loads((out / "metrics.json").read_text())["scenario"]
    assert (scenario["plant"]["kind"], scenario["control"]["sampling"], scenario["simulator"]["accuracy"]) == (
        "exact", "continuous", 1e-7)


def test_failure_during_the_run_is_one_line_and_exit_2(monkeypatch, capsys, tmp_path):
    """An error raised inside a Calc after t = 0 crosses pybind with its type intact."""
    from mami_drake.control import sampled
    from mami_drake.mechanisms.base import ClosureError

    real = sampled.SampledMamiController._update

    def failing(self, context, state):
        t = context.get_time()
        if t > 0.05:  # a loop that stops closing mid-run
            raise ClosureError(f"at t={t:.4g} s: loop of leg 2 cannot close", loop=2, residual=0.01,
                               phi=np.zeros(6))
        return real(self, context, state)

    monkeypatch.setattr(sampled.SampledMamiController, "_update", failing)
    rc = main(["simulate", "--duration", "0.1", "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1
    assert "at t=0.051 s: loop of leg 2 cannot close" in err


def test_an_argument_error_names_the_program_once(capsys):
    assert main(["simulate", "--controller", "pid", "--out", "X"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mami-drake: error: simulate: argument --controller: invalid choice: 'pid'"), err
    assert err.count("mami-drake") == 1
    assert main(["launch"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("mami-drake: error: argument command: invalid choice: 'launch'"), err
    assert err.count("mami-drake") == 1


@pytest.mark.skipif(not __import__("os").path.isdir("/sys/kernel"), reason="needs a Linux /sys")
def test_an_out_the_file_system_refuses_is_refused_before_the_run(monkeypatch, capsys):
    """/sys passes the permission bits for root but refuses a new directory: found by making it
    and writing a probe file, before any run (which would have lost its results)."""
    import mami_drake.simulation

    def no_run(*args, **kwargs):
        raise AssertionError("the run started")

    monkeypatch.setattr(mami_drake.simulation, "simulate", no_run)
    rc = main(["simulate", "--duration", "0.05", "--out", "/sys/mami-drake-test/run"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1, err
    assert err.startswith("mami-drake: error: --out /sys/mami-drake-test/run"), err
    assert "cannot write in" in err or "not writable" in err, err


def test_the_out_probe_leaves_a_writable_directory_as_it_was(tmp_path):
    from mami_drake.cli import _writable_place

    out = tmp_path / "a" / "b"
    assert _writable_place(str(out), what="--out", directory=True) == out
    assert list(tmp_path.iterdir()) == []  # the folders it made for the probe removed again
    out.mkdir(parents=True)
    assert _writable_place(str(out), what="--out", directory=True) == out
    assert out.is_dir() and list(out.iterdir()) == []  # an existing one kept, the probe removed
    html = tmp_path / "c" / "anim.html"
    assert _writable_place(str(html), what="--html", directory=False) == html
    assert not (tmp_path / "c").exists()


@pytest.mark.parametrize("mechanism", ["serial", "industrial"])
def test_a_mechanisms_first_simulate_starts_from_its_shipped_scenario_and_runs_well(mechanism, tmp_path, capsys):
    """``simulate --mechanism NAME`` without --scenario starts from models/scenarios/NAME.yaml
    where one ships (the adaptive law on the exact plant for both): Theorem 1's V bound holds,
    the torque does not chatter, no joint sits at a limit (with the parallel type's robust
    default the serial type chatters and violates its V bound, the industrial one pins its stage
    at its stops: docs/scenario.md). ``--controller`` still picks another law."""
    import json

    out = tmp_path / "run"
    assert main(["simulate", "--mechanism", mechanism, "--duration", "0.2", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"]["control"]["law"]["law"] == "adaptive" and m["scenario"]["mechanism"] == mechanism
    assert m["lyapunov_check"]["holds"] and not m["chattering"]["chattering"]
    assert m["time_at_position_limit_s"] == 0.0 and m["time_in_saturation_s"] == 0.0
    assert "warning" not in capsys.readouterr().err


def _subcommands():
    from mami_drake.cli import build_parser

    parser = build_parser()
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return sorted(action.choices)


@pytest.mark.parametrize("command", _subcommands())
def test_every_subcommand_help_prints(command, capsys):
    # argparse formats each help string with %: a literal "%" in a help text (e.g. "stiff+30%")
    # makes --help itself fail with "unsupported format character".
    from mami_drake.cli import build_parser

    with pytest.raises(SystemExit) as exc:
        build_parser().parse_args([command, "--help"])
    assert exc.value.code == 0
    assert f"usage: mami-drake {command}" in capsys.readouterr().out
