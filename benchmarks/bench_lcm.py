"""The two LCM processes in real time on this host: loop jitter, message latency, missed deadlines,
and the tracking figure against the same scenario in one process (docs/robot.md, "Measured").

Run by hand (not a test: its figures depend on the machine and its load)::

    .venv/bin/python benchmarks/bench_lcm.py --scenario models/scenarios/paper.yaml --duration 2 --out /tmp/bench_lcm

It starts ``mami-drake robot`` and ``mami-drake control`` on a localhost UDP URL of its own,
joins their logs by ``utime`` (both use the host's monotonic clock) and prints:

- the control loop's period (the wall time between successive law samples) p50 / p99 / p99.9,
  and the robot's status period likewise;
- the one-way latency status -> controller and command -> robot, and the round trip;
- the controller's missed deadlines (a command later than one period after its status), the
  robot's late commands (a period run on a command older than the last status) and overruns;
- the cost of a robot period (plant, sensors and the 10 kHz stage) and of a law sample;
- the tracking figure (peak position error, the law's reading) of the run over LCM, of the same
  scenario simulated in one process, and of the deterministic run over memq:// with the real-time
  loop's one period of latency (mami_drake/robot/lockstep.py): the last explains the first.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _percentiles(x) -> dict:
    x = np.asarray(x, dtype=float)
    x = x[np.isfinite(x)]
    if len(x) == 0:
        return {}
    p = np.percentile(x, [50, 99, 99.9])
    return {"p50": float(p[0]), "p99": float(p[1]), "p99.9": float(p[2]), "max": float(x.max()), "n": int(len(x))}


def _us(d: dict) -> str:
    return " / ".join(f"{d[k] * 1e6:.0f}" for k in ("p50", "p99", "p99.9", "max")) if d else "-"


def _machine() -> str:
    model = ""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    load = os.getloadavg()
    return (f"{platform.node()}: {os.cpu_count()} cores ({model}), Linux {platform.release()}, Python "
            f"{platform.python_version()}; load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}")


def run_pair(scenario: str, duration: float, out: Path, url: str) -> tuple[dict, dict]:
    text = f"{{motion: {{duration: {duration}}}}}"
    common = ["--scenario", scenario, "--scenario-text", text, "--lcm-url", url]
    exe = [sys.executable, "-m", "mami_drake.cli"]
    robot = subprocess.Popen([*exe, "robot", *common, "--out", str(out / "robot")])
    time.sleep(0.5)
    control = subprocess.Popen([*exe, "control", *common, "--out", str(out / "control")])
    control.wait()
    robot.wait()
    r = dict(np.load(out / "robot" / "robot.npz"))
    c = dict(np.load(out / "control" / "log.npz"))
    return r, c


def figures(r: dict, c: dict, period: float) -> dict:
    us = 1e6
    # the robot's statuses: publish_wall[k] is the status of t = k period
    pub = r["publish_wall"]
    ctl_utime = np.round(c["t"] * us).astype(np.int64)
    k = np.round(ctl_utime / (period * us)).astype(int)
    ok = k < len(pub)
    status_latency = c["lcm_status_arrival"][ok] - pub[k[ok]]
    sent = dict(zip(ctl_utime.tolist(), c["lcm_command_sent"].tolist(), strict=True))
    arrivals = dict(zip(r["command_arrival_utime"].tolist(), r["command_arrival"].tolist(), strict=True))
    command_latency = [arrivals[u] - sent[u] for u in arrivals if u in sent]
    round_trip = [arrivals[u] - pub[int(round(u / (period * us)))] for u in arrivals
                  if int(round(u / (period * us))) < len(pub)]
    return {
        "control_period": _percentiles(np.diff(c["lcm_command_sent"])),
        "robot_period": _percentiles(np.diff(pub)),
        "status_latency": _percentiles(status_latency),
        "command_latency": _percentiles(command_latency),
        "round_trip": _percentiles(round_trip),
        "law_sample_cost": _percentiles(c["lcm_compute"]),
        "robot_period_cost": _percentiles(r["step_cost"]),
        "missed_deadlines": int(np.sum(c["lcm_deadline_missed"])),
        "samples": int(len(c["t"])),
    }


def stage_cost(scenario, periods: int = 50) -> dict:
    """The robot process's 10 kHz stage against the rest of a robot period, by profiling
    ``periods`` control periods of the robot side (over memq://, nothing answering: the law's
    torque held at zero, which costs the stage as much as any other)."""
    import cProfile
    import pstats

    from pydrake.lcm import DrakeLcm

    from mami_drake.robot.messages import command_message
    from mami_drake.robot.robot_side import RobotSide
    from mami_drake.robot.settings import LinkSettings

    robot = RobotSide(scenario, lcm=DrakeLcm("memq://"), link=LinkSettings(url="memq://"))
    if robot.stage_step is None:
        return {}
    robot.command = command_message(0, [0.0] * robot.model.n_phi)
    robot.apply()
    profile = cProfile.Profile()
    start = time.perf_counter()
    profile.enable()
    for _ in range(periods):
        robot.command.utime = int(round(robot.time * 1e6))
        robot.apply()
        robot.advance()
    profile.disable()
    wall = time.perf_counter() - start
    stats = pstats.Stats(profile)
    update = [v for k, v in stats.stats.items() if k[2] == "_update" and "endpoint_step" in k[0]]
    calls, cum = (update[0][1], update[0][3]) if update else (0, 0.0)
    return {"periods": periods, "period_cost": wall / periods, "stage_samples": int(calls),
            "stage_sample_cost": cum / max(calls, 1), "stage_share": cum / wall}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--scenario", default=str(Path(__file__).resolve().parents[1] / "models/scenarios/paper.yaml"))
    p.add_argument("--duration", type=float, default=2.0)
    p.add_argument("--out", default="/tmp/bench_lcm")
    p.add_argument("--url", default=f"udpm://239.255.76.67:{7800 + os.getpid() % 100}?ttl=0")
    p.add_argument("--no-reference", action="store_true", help="skip the one-process and memq runs")
    args = p.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    before = _machine()
    r, c = run_pair(args.scenario, args.duration, out, args.url)
    after = _machine()
    robot_summary = json.loads((out / "robot" / "robot.json").read_text())
    control_summary = json.loads((out / "control" / "control.json").read_text())
    metrics = json.loads((out / "control" / "metrics.json").read_text())
    from mami_drake.scenario import load_scenario

    s = load_scenario(args.scenario).replace(motion={"duration": args.duration})
    f = figures(r, c, s.control.period)
    f.update(robot=robot_summary, control=control_summary, machine_before=before, machine_after=after,
             scenario=args.scenario, duration=args.duration)
    f["figure_over_lcm"] = metrics["peak_position_error"]
    if not args.no_reference:
        from mami_drake.metrics import compute_metrics
        from mami_drake.robot.lockstep import run_lockstep
        from mami_drake.simulation import simulate

        f["figure_one_process"] = simulate(s).metrics["peak_position_error"]
        f["figure_memq_one_period"] = compute_metrics(run_lockstep(s, delay_periods=1).control.log())[
            "peak_position_error"]
        # every command one period later still (a wire delay of 1.5 periods): what a late command costs
        from mami_drake.robot.settings import WireFaults

        late = run_lockstep(s, delay_periods=1, to_robot=WireFaults(delay=1.5 * s.control.period))
        f["figure_memq_two_periods"] = compute_metrics(late.control.log())["peak_position_error"]
    f["stage"] = stage_cost(s)
    (out / "bench_lcm.json").write_text(json.dumps(f, indent=2) + "\n")
    print(f"machine: {before}\n     after: {after}")
    print(f"scenario {args.scenario}, {args.duration:g} s, URL {args.url}; the robot's {robot_summary['steps']} "
          f"periods took {robot_summary['wall_time']:.2f} s of wall time")
    print("[us] p50 / p99 / p99.9 / max")
    for key in ("control_period", "robot_period", "status_latency", "command_latency", "round_trip",
                "law_sample_cost", "robot_period_cost"):
        print(f"  {key:18s} {_us(f[key])}")
    print(f"  missed deadlines (controller) {f['missed_deadlines']} of {f['samples']}; robot late commands "
          f"{robot_summary['late_commands']}, overruns {robot_summary['overruns']} of {robot_summary['steps']}; "
          f"incomplete samples {control_summary['skipped']}; watchdog: robot {robot_summary['holding']}, "
          f"controller {control_summary['tripped']}")
    if f["stage"]:
        g = f["stage"]
        print(f"  robot period (profiled, {g['periods']} periods): {g['period_cost'] * 1e6:.0f} us, of which the "
              f"10 kHz stage {g['stage_share'] * 100:.0f} % ({g['stage_samples']} samples, "
              f"{g['stage_sample_cost'] * 1e6:.1f} us each, profiler included)")
    line = f"  peak position error: over LCM {f['figure_over_lcm'] * 1e3:.4f} mm"
    if "figure_one_process" in f:
        line += (f", one process {f['figure_one_process'] * 1e3:.4f} mm; memq with one period of latency "
                 f"{f['figure_memq_one_period'] * 1e3:.4f} mm, with two {f['figure_memq_two_periods'] * 1e3:.4f} mm")
    print(line)
    return 0


if __name__ == "__main__":
    sys.exit(main())
