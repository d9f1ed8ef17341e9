"""The robot process: the scenario's plant, its sensors and faults, and the end-point stage's 10 kHz
side, stepped one control period at a time; the last command received applied.

:class:`RobotSide` builds one Drake diagram::

    command --> [EndpointStageStep, 10 kHz] --+--> PortSwitch --> plant --> encoders --> StatusPacker
                      ^  ^ end-point sensor   |    (hold torque)   |                     (+ Stage/EndpointPacker)
                      |  +--------------------+--------------------+                      --> LcmPublisherSystem
                      planned motion (the robot's clock)

The stage step is the one :func:`~mami_drake.controller.make_controller` builds (its parts, taken
from the factory's diagram), so the micro loop runs here exactly as in a one-process run, next
to its sensor; the 1 kHz law runs in the control process and reaches it as the command.

A step (:meth:`RobotSide.apply` then :meth:`RobotSide.advance`): the newest command received is
applied over the next control period (the robot's watchdog first: a command older than
``watchdog.command_timeout`` on the robot's clock, or a hold command, latches the hold: micro
torques 0, macro joints braked at their pose); :meth:`RobotSide.publish` publishes the status
of the new instant. A real-time loop (:func:`run_robot`) publishes a status no earlier than its
instant on the wall clock and applies what arrived before it: a command acts from the first
control period that starts after it arrives (one period after its status when the controller
answers within a period).
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from drake import lcmt_iiwa_command, lcmt_iiwa_status
from pydrake.common.value import AbstractValue
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator
from pydrake.systems.framework import DiagramBuilder, TriggerType
from pydrake.systems.lcm import LcmPublisherSystem

from mami_drake.robot.lcmtypes import mami_endpoint_t, mami_stage_t
from mami_drake.robot.messages import US, EndpointPacker, StagePacker, StatusPacker
from mami_drake.robot.settings import HoldSettings, LinkSettings, WatchdogSettings, WireFaults
from mami_drake.robot.wire import Inbox

__all__ = ["RobotSide", "run_robot"]



class RobotSide:
    """The robot process's diagram and its step (module docstring).

    Attributes: ``diagram``, ``simulator``, ``model`` (the controller's model: the encoders'
    layout), ``stage_step`` (the EndpointStageStep or None), ``k`` (control periods done),
    ``holding`` (the hold latched), ``hold_reason``, counters ``late_commands`` (a period
    applied with a command older than the last status), ``stale_commands`` (out-of-order ones
    ignored), and ``rows`` (the log's per-period lists).
    """

    def __init__(self, scenario, *, lcm, link: LinkSettings = LinkSettings(),
                 watchdog: WatchdogSettings = WatchdogSettings(), hold: HoldSettings = HoldSettings(),
                 faults: WireFaults = WireFaults(), clock=None):
        from mami_drake.control.endpoint_stage import stage_from_scenario
        from mami_drake.diagram import _add_plant
        from mami_drake.run import check_before_run, set_initial_state, simulator_config_for

        s = scenario
        check_before_run(s)
        self.scenario, self.link, self.watchdog, self.hold_settings = s, link, watchdog, hold
        self.period = float(s.control.period)
        cm, pm = s.models()
        self.model, self.plant_model = cm, pm
        n = cm.n_phi
        self._n = n
        self._limits = s.torque_limits(cm)[np.asarray(cm.actuator_phi_indices)]
        self._macro = np.asarray(cm.actuator_phi_indices) < cm.n_macro
        stage = stage_from_scenario(s, cm)
        builder = DiagramBuilder()
        parts = _add_plant(builder, s, cm, pm, None, stage)
        self._parts = parts
        from pydrake.systems.primitives import PortSwitch

        switch = builder.AddSystem(PortSwitch(n))
        switch.set_name("command_or_hold")
        control_in = switch.DeclareInputPort("command")
        hold_in = switch.DeclareInputPort("hold")
        builder.Connect(switch.get_output_port(), parts.actuation_port)
        builder.ExportInput(switch.get_port_selector_input_port(), "mode")
        builder.ExportInput(hold_in, "hold_torque")
        self._select = {"command": control_in.get_index(), "hold": hold_in.get_index()}
        nq, nv = cm.num_positions, cm.num_velocities
        status = builder.AddSystem(StatusPacker(nq, nv, n))
        builder.Connect(parts.sensed_state_port, status.encoders_input)
        builder.Connect(switch.get_output_port(), status.applied_input)
        publishers = [(status.status_output, link.status_channel, lcmt_iiwa_status)]
        self.stage_step = self.sensor = None
        if stage is not None:
            from mami_drake.control.endpoint_sensor import EndpointSensor

            seed = s.seed if s.endpoint.sensor.seed is None else s.endpoint.sensor.seed
            sensor = builder.AddSystem(EndpointSensor(settings=stage.sensor, model=pm, seed=seed))
            sensor.set_name("endpoint_sensor")
            builder.Connect(parts.state_port, sensor.state_input)
            self.sensor = sensor
            packer = builder.AddSystem(EndpointPacker(stage.sensor.period))
            builder.Connect(sensor.pose_output, packer.pose_input)
            builder.Connect(sensor.valid_output, packer.valid_input)
            builder.Connect(sensor.stamp_output, packer.stamp_input)
            publishers.append((packer.endpoint_output, link.endpoint_channel, mami_endpoint_t))
            if stage.loop is not None:
                self._add_stage_step(builder, s, cm, pm, stage, parts, sensor, control_in, publishers)
        if self.stage_step is None:
            builder.ExportInput(control_in, "command")
        for port, channel, lcm_type in publishers:
            pub = builder.AddSystem(LcmPublisherSystem.Make(channel=channel, lcm_type=lcm_type, lcm=lcm,
                                                            publish_triggers={TriggerType.kForced}))
            pub.set_name(f"publish_{channel}")
            builder.Connect(port, pub.get_input_port())
        self._state_port = parts.state_port
        diagram = builder.Build()
        diagram.set_name("mami_robot")
        self.diagram = diagram
        self.simulator = Simulator(diagram)
        built = SimpleNamespace(exact_plant=parts.exact, plant=parts.plant, sap_actuation=parts.sap_actuation,
                                controller_model=cm, plant_model=pm, sap=parts.sap, early_holds=[])
        self._built = built
        self._config = simulator_config_for(built, s)
        ApplySimulatorConfig(self._config, self.simulator)
        self.simulator.set_target_realtime_rate(0.0)  # the real-time loop paces the steps
        self.context = self.simulator.get_mutable_context()
        set_initial_state(built, self.context, s)
        self._mode = diagram.GetInputPort("mode")
        self._hold_torque = diagram.GetInputPort("hold_torque")
        self._command = diagram.GetInputPort("command")
        self._mode.FixValue(self.context, AbstractValue.Make(self._select["command"]))
        self._hold_torque.FixValue(self.context, np.zeros(n))
        self._command.FixValue(self.context, np.zeros(n))
        self.simulator.Initialize()
        self._warm_up()
        self._payload_stepped = s.payload.step_time is None
        clock = (lambda: self.context.get_time()) if clock is None else clock
        self.clock = clock
        self.inbox = Inbox(lcm, link.command_channel, lcmt_iiwa_command, clock=clock, faults=faults)
        self.k = 0
        self.command = None
        """The newest command received (lcmt_iiwa_command), None before the first."""
        self.command_arrival = {}
        """command utime -> its arrival time on ``clock`` (latency measurements)."""
        self.holding = False
        self.hold_reason = ""
        self._hold_pose = None
        self.late_commands = self.stale_commands = 0
        self.rows = {name: [] for name in ("t", "state", "encoders", "torque", "hold", "command_utime",
                                           "command_age", "publish_wall", "step_cost")}

    def _add_stage_step(self, builder, s, cm, pm, stage, parts, sensor, control_in, publishers) -> None:
        """The end-point stage's 10 kHz side, as the factory builds it, between the command and the plant."""
        from mami_drake.control.endpoint_step import EndpointStageStep
        from mami_drake.controller import make_controller
        from mami_drake.trajectories import PaperTrajectorySource

        factory = make_controller(s, models=(cm, pm), stage=stage)
        if factory.stage_step is None:
            raise ValueError("the robot process runs the end-point stage's 10 kHz side as one compiled "
                             "EndpointStageStep; this scenario's stage has parts without a compiled path "
                             "(docs/controller.md), which only a one-process simulate runs")
        step = builder.AddSystem(EndpointStageStep(loop=factory.loop, centering=factory.centering,
                                                   compensation=factory.compensation, freshness=factory.freshness))
        step.set_name("endpoint_stage_step")
        self.stage_step = step
        traj = PaperTrajectorySource(builder, s.trajectory, cm.home_pose, {"desired": 0.0})
        builder.Connect(parts.sensed_state_port, step.encoders_input)
        builder.Connect(sensor.pose_output, step.pose_input)
        builder.Connect(sensor.valid_output, step.valid_input)
        builder.Connect(sensor.stamp_output, step.stamp_input)
        builder.Connect(traj.outputs["desired"], step.desired_input)
        builder.ExportInput(step.law_actuation_input, "command")
        builder.Connect(step.actuation_output, control_in)
        reading = step.law_reading_output if step.law_reading_output is not None else parts.sensed_state_port
        packer = builder.AddSystem(StagePacker(reading.size(), step.period_torque_output.size(),
                                               step.payload_regression_output.size()))
        builder.Connect(reading, packer.law_reading_input)
        builder.Connect(step.period_torque_output, packer.period_torque_input)
        builder.Connect(step.payload_regression_output, packer.payload_regression_input)
        publishers.append((packer.stage_output, self.link.stage_channel, mami_stage_t))

    def _warm_up(self) -> None:
        """Two control periods on a scratch copy of the context (nothing published): the first
        real step then does not load the compiled kernels."""
        scratch = Simulator(self.diagram, self.context.Clone())
        ApplySimulatorConfig(self._config, scratch)
        scratch.Initialize()
        scratch.AdvanceTo(2 * self.period)

    # ------------------------------------------------------------------ the step
    @property
    def time(self) -> float:
        return self.k * self.period

    @property
    def done(self) -> bool:
        return self.time >= self.scenario.motion.duration - 0.5 * self.period

    def publish(self, wall: float = float("nan")) -> None:
        """Publishes the status (and the end-point reading, the stage's) of the current instant."""
        self.diagram.ForcedPublish(self.context)
        self.rows["publish_wall"].append(wall)

    def receive(self) -> int:
        """Takes the commands due; keeps the newest (by utime). Returns how many arrived."""
        got = self.inbox.take()
        for arrival, msg in got:
            if msg.num_joints > 0 and not self.holding:
                self._trip("the controller asked for a hold")
            if self.command is not None and msg.utime <= self.command.utime and msg.num_joints == 0:
                self.stale_commands += 1
                continue
            self.command = msg
            self.command_arrival.setdefault(int(msg.utime), arrival)
        return len(got)

    def _trip(self, reason: str) -> None:
        self.holding = True
        self.hold_reason = f"t = {self.time:.4f} s: {reason}"
        x = self._encoders()
        self._hold_pose = self.model.measured(x).phi[np.asarray(self.model.actuator_phi_indices)]

    def _encoders(self) -> np.ndarray:
        return np.array(self._parts.sensed_state_port.Eval(self._parts_context()), dtype=float)

    def _parts_context(self):
        return self._parts.sensed_state_port.get_system().GetMyContextFromRoot(self.context)

    def apply(self) -> None:
        """Chooses what acts over the next control period: the newest command, or the hold
        (the watchdog: no command, or one older than ``command_timeout``, latches it)."""
        t = self.time
        cmd = self.command
        age = np.inf if cmd is None else t - cmd.utime / US
        if not self.holding and age > self.watchdog.command_timeout:
            what = "no command" if cmd is None else f"the last command is {age * 1e3:.1f} ms old"
            self._trip(f"{what} (limit {self.watchdog.command_timeout * 1e3:.0f} ms)")
        if not self.holding and age > 1.5 * self.period:
            self.late_commands += 1
        x = self._encoders()
        if self.holding:
            meas = self.model.measured(x)
            act = np.asarray(self.model.actuator_phi_indices)
            phi, phidot = meas.phi[act], meas.phidot[act]
            h = self.hold_settings
            torque = np.where(self._macro, -h.stiffness * (phi - self._hold_pose) - h.damping * phidot, 0.0)
            torque = np.clip(torque, -self._limits, self._limits)
            self._hold_torque.FixValue(self.context, torque)
            self._mode.FixValue(self.context, AbstractValue.Make(self._select["hold"]))
        else:
            torque = np.clip(np.asarray(cmd.joint_torque, dtype=float), -self._limits, self._limits)
            self._command.FixValue(self.context, torque)
        r = self.rows
        r["t"].append(t)
        r["state"].append(np.array(self._state_port.Eval(
            self._state_port.get_system().GetMyContextFromRoot(self.context)), dtype=float))
        r["encoders"].append(x)
        r["torque"].append(torque)
        r["hold"].append(self.holding)
        r["command_utime"].append(-1 if cmd is None else int(cmd.utime))
        r["command_age"].append(age)

    def initialize_at_first_command(self) -> None:
        """Re-runs the initialization with the first command applied (the stage's loops start
        from the law's torque, as in one process)."""
        if self.command is not None and self.command.num_joints == 0:
            self._command.FixValue(self.context, np.clip(np.asarray(self.command.joint_torque, dtype=float),
                                                         -self._limits, self._limits))
        self.simulator.Initialize()

    def advance(self) -> float:
        """Integrates one control period; returns its cost [s] (wall)."""
        start = time.perf_counter()
        s = self.scenario
        t_next = (self.k + 1) * self.period
        if not self._payload_stepped and t_next >= s.payload.step_time - 1e-12:
            from mami_drake.run import set_payload_mass

            self.simulator.AdvanceTo(s.payload.step_time)
            set_payload_mass(self._built, self.context, self.plant_model.payload_mass * (1.0 + s.payload.step))
            self._payload_stepped = True
        self.simulator.AdvanceTo(t_next)
        self.k += 1
        cost = time.perf_counter() - start
        self.rows["step_cost"].append(cost)
        return cost

    # ------------------------------------------------------------------ the log
    def log(self) -> dict:
        """The robot's rows (one per control period applied) and the commands' arrival times."""
        r = self.rows
        n = len(r["t"])
        out = {name: np.asarray(v[:n]) for name, v in r.items() if name not in ("publish_wall", "step_cost")}
        out["publish_wall"] = np.asarray(r["publish_wall"], dtype=float)
        out["step_cost"] = np.asarray(r["step_cost"], dtype=float)
        out["command_arrival_utime"] = np.array(sorted(self.command_arrival), dtype=np.int64)
        out["command_arrival"] = np.array([self.command_arrival[u] for u in out["command_arrival_utime"]], dtype=float)
        out["phi_labels"] = np.array(self.model.phi_labels)
        return out

    def summary(self) -> dict:
        return dict(steps=len(self.rows["t"]), t_end=self.time, holding=self.holding, hold_reason=self.hold_reason,
                    late_commands=self.late_commands, stale_commands=self.stale_commands,
                    commands_received=self.inbox.received, commands_dropped_by_faults=self.inbox.dropped)


def write_log(out: Path, name: str, log: dict, summary: dict) -> Path:
    """``out/name.npz`` and ``out/name.json``; returns the archive's path."""
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{name}.npz"
    np.savez(path, **log)
    (out / f"{name}.json").write_text(json.dumps(summary, indent=2, default=float) + "\n")
    return path


def _wait_until(lcm, deadline: float, handle) -> None:
    """Handles LCM until the monotonic ``deadline`` (sub-millisecond remainders slept); at least
    once, also past the deadline (a late step still reads what arrived)."""
    lcm.HandleSubscriptions(0)
    handle()
    while True:
        remaining = deadline - time.monotonic()
        if remaining <= 0:
            return
        if remaining > 2e-3:
            lcm.HandleSubscriptions(int(remaining * 1e3) - 1)
        else:
            time.sleep(remaining)
            lcm.HandleSubscriptions(0)
        handle()


def run_robot(scenario, *, link: LinkSettings = LinkSettings(), watchdog: WatchdogSettings = WatchdogSettings(),
              hold: HoldSettings = HoldSettings(), faults: WireFaults = WireFaults(), out: Path,
              say=print) -> dict:
    """The robot process in real time (the ``mami-drake robot`` command): waits at the initial
    state, publishing its status, for the first command; then steps the scenario's duration,
    each status at its instant on the wall clock. Writes ``out/robot.npz`` and ``robot.json``
    (also when interrupted: KeyboardInterrupt propagates after the log is written)."""
    from pydrake.lcm import DrakeLcm

    lcm = DrakeLcm(link.url)
    robot = RobotSide(scenario, lcm=lcm, link=link, watchdog=watchdog, hold=hold, faults=faults,
                      clock=time.monotonic)
    h = robot.period
    say(f"mami-drake robot: at the initial state, publishing on {link.url}; waiting for a command")
    overruns = 0
    wall0 = wall_start = None
    try:
        start = time.monotonic()
        while robot.command is None:  # the initial state, its status every period, until a command
            robot.rows["publish_wall"].clear()
            robot.publish(time.monotonic())
            _wait_until(lcm, time.monotonic() + h, robot.receive)
            if time.monotonic() - start > watchdog.start_timeout:
                raise TimeoutError(f"no command on {link.command_channel} within {watchdog.start_timeout:g} s "
                                   f"(is mami-drake control running on {link.url}?)")
        robot.initialize_at_first_command()
        say(f"mami-drake robot: first command received on {link.url}: running {scenario.motion.duration:g} s")
        wall0 = time.monotonic()  # t = 0: the steps start now
        wall_start = wall0
        was_holding = False
        while not robot.done:
            robot.receive()
            robot.apply()
            if robot.holding and not was_holding:
                say(f"mami-drake robot: holding ({robot.hold_reason}): micro torques 0, macro joints braked")
                was_holding = True
            robot.advance()
            deadline = wall0 + robot.time
            late = time.monotonic() - deadline
            if late > 0:
                # The step ended after its instant: the status goes out late, and the schedule
                # slips by as much (a late robot does not rush its next statuses out).
                overruns += 1
                wall0 += late
                deadline += late
            _wait_until(lcm, deadline, robot.receive)
            robot.publish(time.monotonic())
    finally:
        summary = robot.summary()
        summary.update(overruns=overruns, period=h, url=link.url,
                       wall_time=None if wall_start is None else time.monotonic() - wall_start)
        write_log(Path(out), "robot", robot.log(), summary)
    return summary
