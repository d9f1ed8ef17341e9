"""The controller and the robot as two sides over LCM (mami_drake/robot/, docs/robot.md).

The deterministic tests run both sides in one process over memq:// on one simulated clock
(mami_drake/robot/lockstep.py); the last ones start `mami-drake robot` and `mami-drake control`
as two processes on localhost UDP and kill one. None is timed: they assert what was flagged,
held and kept, never how fast.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mami_drake.robot.lockstep import run_lockstep
from mami_drake.robot.settings import LinkSettings, WatchdogSettings, WireFaults, check_url
from mami_drake.scenario import load_scenario, paper_scenario_path

DURATION = 0.3
"""[s] of the paper's run in the deterministic tests (300 control periods)."""


@pytest.fixture(scope="module")
def paper():
    return load_scenario(paper_scenario_path()).replace(motion={"duration": DURATION})


@pytest.fixture(scope="module")
def one_process(paper):
    from mami_drake.simulation import simulate

    return simulate(paper)


@pytest.fixture(scope="module")
def lockstep(paper):
    return run_lockstep(paper, delay_periods=1)


def _figure(ctl) -> float:
    from mami_drake.metrics import compute_metrics

    return compute_metrics(ctl.log())["peak_position_error"]


def test_url_checks():
    assert check_url("memq://") == "memq://"
    for bad in ("foo://x", "udpm://239.255.76.67", "localhost:7667"):
        with pytest.raises(ValueError, match="lcm-url"):
            check_url(bad)
    assert "ttl=0" in LinkSettings().url  # the default never leaves this host


def test_over_lcm_without_delay_is_the_one_process_run(paper, one_process):
    """The split (the law in one side, the plant in the other, every value through an LCM
    message) changes nothing when the command acts at once: the torques equal simulate's to
    rounding (doubles go over the wire unchanged; 1e-9 N m: the law's time from whole
    microseconds)."""
    r = run_lockstep(paper, delay_periods=0)
    log = r.control.log()
    ref = one_process.log
    n = min(len(log["t"]), len(ref["t"]))
    assert n >= int(DURATION / paper.control.period)
    np.testing.assert_allclose(log["t"][:n], ref["t"][:n], atol=1e-9)
    np.testing.assert_allclose(log["torque"][:n], ref["torque"][:n], atol=1e-9)
    assert _figure(r.control) == pytest.approx(one_process.metrics["peak_position_error"], rel=1e-9)
    assert r.robot.late_commands == 0 and not r.robot.holding and not r.control.tripped


def test_one_period_of_latency_is_flagged_nowhere_and_costs_little(lockstep, one_process):
    """The real-time timing (a command acts from the period after its status): no command is
    late (each is one period old), nothing trips, and the figure stays within 20 % of the
    one-process run's (measured: 0.2565 against 0.2631 mm after 0.3 s)."""
    r = lockstep
    assert r.robot.late_commands == 0 and r.robot.stale_commands == 0
    assert not r.robot.holding and not r.control.tripped
    assert r.control.samples >= int(DURATION / r.robot.period) - 1
    ref = one_process.metrics["peak_position_error"]
    assert _figure(r.control) == pytest.approx(ref, rel=0.2)
    ages = np.asarray(r.robot.log()["command_age"])[1:]
    np.testing.assert_allclose(ages, r.robot.period, atol=1e-9)


def test_delayed_and_dropped_messages_are_flagged_and_nothing_diverges(paper, lockstep):
    """5 ms on every message both ways and 10 % of them lost: the watchdogs (50 ms) stay quiet,
    every loss and late command is counted, and the tracking stays within 2x the undisturbed
    over-LCM run's (the law then acts on 6-12 ms old readings; measured about 1.1x)."""
    faults = WireFaults(delay=0.005, drop=0.1, seed=1)
    r = run_lockstep(paper, to_robot=faults, to_control=WireFaults(delay=0.005, drop=0.1, seed=2))
    robot, ctl = r.robot, r.control
    assert not robot.holding and not ctl.tripped
    assert robot.inbox.dropped > 0 and ctl.statuses.dropped > 0
    # every period runs on a command at least 6 ms old (5 ms on each way, a period of latency)
    ages = np.asarray(robot.log()["command_age"])[20:]
    assert ages.min() >= 0.010 - 1e-9
    assert robot.late_commands >= len(robot.rows["t"]) - 20
    assert ctl.samples < len(robot.rows["t"])  # the lost statuses were not run
    figure = _figure(ctl)
    assert np.isfinite(figure) and figure < 2.0 * _figure(lockstep.control)
    log = ctl.log()
    assert np.all(np.isfinite(log["torque"]))


def test_controller_killed_the_robot_holds(paper):
    """The controller dies at 0.1 s: the robot's watchdog holds command_timeout later (to one
    period), says why, brakes the macro joints and zeroes the micro torques, and its log runs to
    the end of the run."""
    w = WatchdogSettings()
    r = run_lockstep(paper, kill_control_at=0.1)
    robot = r.robot
    assert robot.holding and "command" in robot.hold_reason
    log = robot.log()
    hold = np.asarray(log["hold"], dtype=bool)
    t_hold = log["t"][np.argmax(hold)]
    assert t_hold == pytest.approx(0.1 + w.command_timeout, abs=2 * robot.period)
    assert log["t"][-1] == pytest.approx(DURATION - robot.period)
    macro = np.asarray(robot.model.actuator_phi_indices) < robot.model.n_macro
    held = log["torque"][hold]
    assert np.all(held[:, ~macro] == 0.0)
    # braked: the macro joints stop near the pose of the trip (their speed 0.43 rad/s at the
    # trip; measured 27 mrad of travel, the plate's momentum against the hold; 50 mrad bounds it) and slow down
    # (measured to 0.08 rad/s 0.15 s later; 0.3 x bounds it). The micro joints coast: zero torque.
    m = robot.model
    meas = [m.measured(x) for x in log["encoders"]]
    act = np.asarray(m.actuator_phi_indices)
    phi = np.array([mm.phi[act] for mm in meas])[:, macro]
    phidot = np.array([mm.phidot[act] for mm in meas])[:, macro]
    i = np.argmax(hold)
    assert np.abs(phi[i:] - phi[i]).max() < 0.05
    assert np.linalg.norm(phidot[-1]) < 0.3 * np.linalg.norm(phidot[i])
    assert np.all(np.isfinite(log["encoders"]))


def test_robot_killed_the_controller_holds(paper):
    """The robot dies at 0.1 s: the controller's watchdog trips status_timeout later, publishes
    the hold, and keeps the log of what it saw up to the robot's last status."""
    w = WatchdogSettings()
    r = run_lockstep(paper, kill_robot_at=0.1)
    ctl = r.control
    assert ctl.tripped and "no status" in ctl.trip_reason
    assert r.control_trip_time == pytest.approx(0.1 + w.status_timeout, abs=2 * r.robot.period)
    log = ctl.log()
    assert log["t"][-1] == pytest.approx(0.1, abs=r.robot.period)
    assert np.all(np.isfinite(log["torque"]))


@pytest.fixture(scope="module")
def macro_micro():
    """The pair (b): its 10 kHz stage in the robot side, the adaptive law in the control side."""
    s = load_scenario(paper_scenario_path().parent / "parallel_macro_micro.yaml").replace(motion={"duration": 0.05})
    from mami_drake.simulation import simulate

    return s, simulate(s), run_lockstep(s, delay_periods=0)


def test_macro_micro_split_matches_the_one_process_run_after_its_first_sample(macro_micro):
    """(b) split over LCM (the stage's law_reading, period_torque and payload_regression in a
    mami_stage_t): the one difference is the first sample, where one process initializes the
    law and the stage together (the stage's reading at t = 0 includes the law's first torque;
    the robot's first reading is taken before any command): 12 % on the first torque, decaying
    (measured 0.17 % after 10 ms, 0.04 % after 50 ms). Bounds: 3 % from 10 ms, 0.5 % from 40 ms."""
    s, ref, r = macro_micro
    assert r.robot.stage_step is not None and r.control.has_stage
    log, ref = r.control.log(), ref.log
    n = min(len(log["t"]), len(ref["t"]))
    assert n == int(round(s.motion.duration / s.control.period)) + 1
    rel = np.abs(log["torque"][:n] - ref["torque"][:n]).max(axis=1) / np.abs(ref["torque"][:n]).max(axis=1)
    assert rel[0] > 0.05  # the first sample's difference is real (not a test that cannot fail)
    assert rel[10:].max() < 0.03 and rel[40:].max() < 0.005
    assert not r.robot.holding and not r.control.tripped and r.robot.late_commands == 0


def test_the_drives_joint_loops_run_in_the_control_process():
    """The industrial (b) runs the drives' joint loops (endpoint.servo) beside its law: over LCM
    they sit in the control process, on the law's reading, and the command is the law's torque
    plus theirs; the split then matches one process after the first sample's difference (1.1 %
    here) has decayed, which the stiff joint loops stretch: measured 0.15 % at 10 ms, 0.77 % at
    40 ms, 0.17 % at 60 ms, 0.03 % at 80 ms (without the loops 0.16 % at 40 ms). Bounds: 3 % from
    10 ms, 0.5 % from 60 ms."""
    from mami_drake.simulation import simulate

    s = load_scenario(paper_scenario_path().parent / "industrial_macro_micro.yaml").replace(motion={"duration": 0.08})
    assert s.endpoint.servo.joints
    ref, r = simulate(s).log, run_lockstep(s, delay_periods=0)
    assert r.control.servo is not None
    log = r.control.log()
    n = min(len(log["t"]), len(ref["t"]))
    assert n == int(round(s.motion.duration / s.control.period)) + 1
    rel = np.abs(log["torque"][:n] - ref["torque"][:n]).max(axis=1) / np.abs(ref["torque"][:n]).max(axis=1)
    assert rel[10:].max() < 0.03 and rel[60:].max() < 0.005
    assert not r.robot.holding and not r.control.tripped


def test_stale_or_out_of_order_endpoint_sample_is_a_dropout(macro_micro):
    """An end-point reading over the wire counts only when it is valid, fresh (no older than the
    sensor's latency plus half a control period at its status) and newer than the last one."""
    from mami_drake.robot.lcmtypes import mami_endpoint_t

    _, _, r = macro_micro
    ctl = r.control
    t = 1.0
    latency = ctl.stage.sensor.latency

    def reading(sequence, age, valid=True):
        msg = mami_endpoint_t()
        msg.sequence, msg.sample_utime, msg.valid = sequence, int(round((t - age) * 1e6)), valid
        msg.pose = [0.0, 0.0, 0.0]
        return msg

    before = ctl.endpoint_dropouts
    ctl._last_sequence = 100
    cases = [(reading(101, latency), True), (reading(101, latency), False),  # repeated
             (reading(100, latency), False),  # out of order
             (reading(102, latency + ctl.period), False),  # stale
             (reading(103, latency, valid=False), False),  # the sensor's own dropout
             (reading(104, latency), True)]
    for msg, used in cases:
        ctl._log_endpoint(t, msg)
        assert ctl.rows["endpoint_used"][-1] is used
    assert ctl.endpoint_dropouts - before == 3  # repeated, out of order, stale (the invalid one is the sensor's)


# ---------------------------------------------------------------------------- two processes, UDP

def _start(command, scenario_text, out, *extra):
    # Generous watchdogs: a shared test machine stalls a process for tens of ms; the kill is
    # seen all the same.
    args = [sys.executable, "-m", "mami_drake.cli", command, "--scenario", str(paper_scenario_path()),
            "--scenario-text", scenario_text, "--out", str(out), "--command-timeout" if command == "robot"
            else "--status-timeout", "0.5", *extra]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    return subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)


class _Lines:
    """A process's output lines as they come (a reader thread per stream)."""

    def __init__(self, process):
        import threading

        self.out, self.err = [], []
        for stream, lines in ((process.stdout, self.out), (process.stderr, self.err)):
            threading.Thread(target=lambda st=stream, li=lines: li.extend(iter(st.readline, "")), daemon=True).start()

    def wait_for(self, text, timeout=180.0) -> bool:
        start = time.monotonic()
        while time.monotonic() - start < timeout:
            if any(text in line for line in self.out):
                return True
            time.sleep(0.1)
        return False


def _udp_multicast_works(url: str) -> bool:
    """Whether this host delivers LCM's UDP multicast to itself (a host without a multicast
    route, e.g. no network at all, does not: LCM's docs, "UDP Multicast Setup")."""
    from pydrake.lcm import DrakeLcm

    try:
        a, b = DrakeLcm(url), DrakeLcm(url)
    except RuntimeError:
        return False
    got = []
    b.Subscribe("MAMI_PROBE", got.append)
    a.Publish("MAMI_PROBE", b"probe")
    b.HandleSubscriptions(500)
    return bool(got)


@pytest.mark.parametrize("victim", ["control", "robot"])
def test_two_processes_on_udp_kill_one(tmp_path, victim):
    """Both commands on localhost UDP (a URL of its own port, so that parallel runs do not
    meet); SIGTERM to one mid-run: it exits 130 with one line naming its kept log; the other
    holds, says so in one line, and exits 3 with its log."""
    url = f"udpm://239.255.76.67:{7700 + os.getpid() % 200}?ttl=0"
    if not _udp_multicast_works(url):
        pytest.skip("this host has no multicast route: LCM's UDP cannot reach itself (the memq tests ran)")
    text = "{motion: {duration: 20.0}}"  # long: the kill comes first
    robot = _start("robot", text, tmp_path / "r", "--lcm-url", url)
    control = _start("control", text, tmp_path / "c", "--lcm-url", url)
    lines = {"robot": _Lines(robot), "control": _Lines(control)}
    try:
        assert lines["robot"].wait_for("first command received"), (lines["robot"].out, lines["robot"].err)
        time.sleep(1.0)  # a second of the run
        killed, other = (control, robot) if victim == "control" else (robot, control)
        assert killed.poll() is None and other.poll() is None
        killed.send_signal(signal.SIGTERM)
        killed.wait(timeout=60)
        if victim == "control":
            assert lines["robot"].wait_for("holding", timeout=30)
            other.send_signal(signal.SIGTERM)  # the robot would hold to t = 20 s
        other.wait(timeout=60)
        time.sleep(0.5)  # the reader threads' last lines
    finally:
        for p in (robot, control):
            if p.poll() is None:
                p.kill()
    k_err = "".join(lines[victim].err)
    o_out = "".join(lines["robot" if victim == "control" else "control"].out)
    o_err = "".join(lines["robot" if victim == "control" else "control"].err)
    k_out = "".join(lines[victim].out)
    assert killed.returncode == 130, (k_out, k_err)
    assert k_err.strip().count("\n") == 0 and "log kept" in k_err, k_err
    name = "log.npz" if victim == "control" else "robot.npz"
    kept = tmp_path / ("c" if victim == "control" else "r") / name
    assert kept.exists()
    assert len(np.load(kept)["t"]) > 0
    if victim == "control":
        assert "holding" in o_out and ("no command" in o_out or "ms old" in o_out), o_out
        summary = json.loads((tmp_path / "r" / "robot.json").read_text())
        assert summary["holding"]
    else:
        assert other.returncode == 3, (o_out, o_err)
        assert "no status" in o_out and "holding" in o_out, o_out
        assert (tmp_path / "c" / "log.npz").exists()


@pytest.mark.parametrize("argv, words", [
    (["robot", "--lcm-url", "tcpq://localhost:7700"], "unknown LCM provider"),
    (["control", "--lcm-url", "udpm://239.255.76.67"], "names its multicast group and port"),
    (["control", "--wire-drop", "1.5"], "wire drop"),
])
def test_bad_lcm_input_is_one_line_and_exit_2(argv, words, capsys):
    from mami_drake.cli import main

    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err, err


def test_lcm_config_file_sets_the_settings_and_a_bad_one_is_one_line(tmp_path, capsys):
    from mami_drake.cli import main
    from mami_drake.robot.settings import load_lcm_config

    good = tmp_path / "lcm.yaml"
    good.write_text("watchdog: {status_timeout: 0.02}\nhold: {damping: 50.0}\nlink: {url: 'memq://'}\n")
    groups = load_lcm_config(good)
    assert groups["watchdog"] == WatchdogSettings(status_timeout=0.02)
    assert groups["hold"].damping == 50.0 and groups["hold"].stiffness == 2000.0
    assert groups["link"].url == "memq://"
    bad = tmp_path / "bad.yaml"
    bad.write_text("watchdog: {status_timeut: 0.02}\n")
    assert main(["control", "--lcm-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "status_timeut" in err
    bad.write_text("watchdog: {status_timeout: -1}\n")
    assert main(["robot", "--lcm-config", str(bad)]) == 2
    assert "watchdog.status_timeout" in capsys.readouterr().err
