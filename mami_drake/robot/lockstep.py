"""Both processes' sides in one process over ``memq://``, stepped in turn on one simulated clock:
the deterministic form of a run over LCM (the tests, and the benchmark's explanation of a real-time
run's figure).

Each control period: the robot integrates and publishes its status; then, with ``delay_periods``
1 (what the real-time loop does), the robot takes the commands that arrived before its status
and applies the newest, and only then does the controller answer (its command acts from the next
period); with 0 the controller answers first and its command acts at once (the one-process
timing). The wire's faults (delay, loss) apply on the one clock; a side "killed" at a time stops
publishing and answering from then on, and the other side's watchdog sees it.
"""

from __future__ import annotations

from dataclasses import dataclass

from mami_drake.robot.settings import HoldSettings, LinkSettings, WatchdogSettings, WireFaults

__all__ = ["LockstepResult", "run_lockstep"]


@dataclass
class LockstepResult:
    robot: object
    """The :class:`~mami_drake.robot.robot_side.RobotSide`."""
    control: object
    """The :class:`~mami_drake.robot.control_side.ControlSide`."""
    control_trip_time: float | None
    """When the controller's watchdog tripped (the shared clock [s]), else None."""


def run_lockstep(scenario, *, delay_periods: int = 1, to_robot: WireFaults = WireFaults(),
                 to_control: WireFaults = WireFaults(), kill_control_at: float | None = None,
                 kill_robot_at: float | None = None, watchdog: WatchdogSettings = WatchdogSettings(),
                 hold: HoldSettings = HoldSettings()) -> LockstepResult:
    """Runs ``scenario``'s duration over ``memq://`` (module docstring); returns both sides."""
    from pydrake.lcm import DrakeLcm

    from mami_drake.robot.control_side import ControlSide
    from mami_drake.robot.robot_side import RobotSide

    if delay_periods not in (0, 1):
        raise ValueError(f"delay_periods must be 0 or 1, got {delay_periods!r}")
    link = LinkSettings(url="memq://")
    lcm = DrakeLcm(link.url)
    clock = {"now": 0.0}

    def now():
        return clock["now"]

    robot = RobotSide(scenario, lcm=lcm, link=link, watchdog=watchdog, hold=hold, faults=to_robot, clock=now)
    ctl = ControlSide(scenario, lcm=lcm, link=link, watchdog=watchdog, faults=to_control, clock=now)
    h = robot.period
    trip = None

    def controller_turn():
        nonlocal trip
        lcm.HandleSubscriptions(0)
        if kill_control_at is not None and now() >= kill_control_at - 0.5 * h:
            ctl.statuses.take()  # a dead process reads nothing
            return
        ctl.receive()
        ctl.step()
        if ctl.check_watchdog(now()):
            trip = now() if trip is None else trip
            ctl.publish_hold()

    robot.publish()
    controller_turn()
    lcm.HandleSubscriptions(0)
    robot.receive()
    while robot.command is None:  # as the real-time robot: its status of t = 0 until a first command
        if clock["now"] > watchdog.start_timeout:
            raise TimeoutError(f"no command within {watchdog.start_timeout:g} s")
        clock["now"] += h
        robot.publish()
        controller_turn()
        lcm.HandleSubscriptions(0)
        robot.receive()
    start = clock["now"]
    robot.initialize_at_first_command()
    robot_alive = True
    while not robot.done and not (ctl.tripped and now() - trip > watchdog.stop_after):
        if robot_alive and kill_robot_at is not None and robot.time >= kill_robot_at - 0.5 * h:
            robot_alive = False
        if robot_alive:
            if delay_periods == 0 and robot.k > 0:
                controller_turn()  # answers the status of now: its command acts at once
            lcm.HandleSubscriptions(0)
            robot.receive()
            robot.apply()
            if delay_periods == 1:
                controller_turn()  # answers after the robot chose: its command acts from the next period
            robot.advance()
            clock["now"] = start + robot.time
            robot.publish()
        else:
            clock["now"] += h
            controller_turn()
    if delay_periods == 0 and robot_alive and not ctl.done:
        controller_turn()
    return LockstepResult(robot, ctl, trip)
