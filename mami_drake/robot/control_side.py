"""The control process: the factory's 1 kHz law, run on the robot's clock at each status it receives.

:class:`ControlSide` holds the law of :func:`~mami_drake.controller.make_law` (as
:class:`~mami_drake.controller.MamiControllerDiagram` builds it, with its planned motion in
Drake's C++ systems) and drives it by hand, as docs/controller.md's loop outside a Simulator
does: at a status of time t (``utime``), with the stage's message of the same t when the
scenario has an end-point loop (the law then reads its ``law_reading``, ``period_torque`` and
``payload_regression``: the 10 kHz side runs in the robot process), it sets the context's time
to t, runs the law's update and publishes its torque in a command that echoes t.

Faults of the wire: a sample whose status or stage message is missing is skipped (counted; the
robot keeps its last command); a status older than the last one done is ignored (counted); an
end-point reading that is stale (older than the sensor's latency plus half a control period at
its status) or out of order (its sample counter does not grow) is logged as a dropout, as
:class:`~mami_drake.controller.EndpointFreshness` treats one. The watchdog: no new status within
``watchdog.status_timeout`` of wall time and the controller publishes the hold command
(:func:`~mami_drake.robot.messages.hold_message`), says so in one line, and after
``watchdog.stop_after`` writes its log and stops. A sample whose command leaves later than one
control period after its status arrived is a missed deadline (counted and logged).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
from drake import lcmt_iiwa_status
from pydrake.systems.framework import DiagramBuilder

from mami_drake.robot.lcmtypes import mami_endpoint_t, mami_stage_t
from mami_drake.robot.messages import US, command_message, hold_message
from mami_drake.robot.settings import LinkSettings, WatchdogSettings, WireFaults
from mami_drake.robot.wire import Inbox

__all__ = ["ControlSide", "run_control"]


class ControlSide:
    """The law and its loop on received messages (module docstring).

    Attributes: ``law`` (the SampledMamiController), ``has_stage`` (the law reads the stage's
    message), counters ``samples``, ``skipped`` (incomplete samples), ``stale_status``,
    ``missed_deadlines``, ``endpoint_dropouts`` (stale or out-of-order readings), ``tripped``
    and ``trip_reason``.
    """

    def __init__(self, scenario, *, lcm, link: LinkSettings = LinkSettings(),
                 watchdog: WatchdogSettings = WatchdogSettings(), faults: WireFaults = WireFaults(), clock):
        from mami_drake.control.endpoint_stage import stage_from_scenario
        from mami_drake.controller import make_law
        from mami_drake.run import check_before_run
        from mami_drake.trajectories import PaperTrajectorySource

        s = scenario
        check_before_run(s)
        self.scenario, self.link, self.watchdog, self.lcm = s, link, watchdog, lcm
        self.period = float(s.control.period)
        cm, pm = s.models()
        self.model, self.plant_model = cm, pm
        stage = stage_from_scenario(s, cm)
        self.stage = stage
        self.has_stage = stage is not None and stage.loop is not None
        self.has_endpoint = stage is not None
        builder = DiagramBuilder()
        law = builder.AddSystem(make_law(s, models=(cm, pm), applied_torque_input=self.has_stage))
        self.law = law
        shifts = {"desired": 0.0}
        if law.desired_ahead_input is not None:
            shifts["desired_ahead"] = 0.5 * self.period
        traj = PaperTrajectorySource(builder, s.trajectory, cm.home_pose, shifts)
        builder.Connect(traj.outputs["desired"], law.desired_input)
        if law.desired_ahead_input is not None:
            builder.Connect(traj.outputs["desired_ahead"], law.desired_ahead_input)
        builder.ExportOutput(traj.outputs["desired"], "desired")
        reading = builder.ExportInput(law.state_input, "reading")
        # The drives' joint loops (endpoint.servo) run at the law's rate on the law's reading, here
        # beside the law; the command is the law's torque plus theirs (as make_controller wires it).
        self.servo = None
        actuation = law.actuation_output
        if s.endpoint.servo.joints:
            from mami_drake.control.joint_servo import JointServo

            servo = builder.AddSystem(JointServo(model=cm, actuation=stage.compensation,
                                                 settings=s.endpoint.servo.settings(self.period)))
            builder.ConnectInput(reading, servo.reading_input)
            builder.Connect(traj.outputs["desired"], servo.desired_input)
            builder.Connect(law.actuation_output, servo.law_actuation_input)
            self.servo, actuation = servo, servo.actuation_output
        builder.ExportOutput(actuation, "actuation")
        for port, name in ((law.applied_torque_input, "applied_torque"),
                           (law.endpoint_regression_input, "endpoint_regression"),
                           (law.encoder_noise_input, "encoder_noise")):
            if port is not None:
                builder.ExportInput(port, name)
        self.diagram = builder.Build()
        self.diagram.set_name("mami_control")
        self.context = self.diagram.CreateDefaultContext()
        self._law_context = law.GetMyMutableContextFromRoot(self.context)
        self._desired = self.diagram.GetOutputPort("desired")
        self._actuation = self.diagram.GetOutputPort("actuation")
        if law.encoder_noise_input is not None:  # a simulation's encoder noise: none on the wire
            self.diagram.GetInputPort("encoder_noise").FixValue(self.context, np.zeros(cm.n_phi))
        self._state = self.context.get_discrete_state().Clone()
        self._slices = law.diagnostics_slices()
        self._endpoint_max_age = None if stage is None else stage.sensor.latency + 0.5 * self.period
        self._warm_up()
        self.statuses = Inbox(lcm, link.status_channel, lcmt_iiwa_status, clock=clock, faults=faults)
        self.stages = Inbox(lcm, link.stage_channel, mami_stage_t, clock=clock, faults=faults) if self.has_stage \
            else None
        self.endpoints = Inbox(lcm, link.endpoint_channel, mami_endpoint_t, clock=clock, faults=faults) \
            if self.has_endpoint else None
        self.clock = clock
        self._pending: dict[int, dict] = {}
        self.last_utime = None
        self.last_status_arrival = None
        self._last_sequence = -1
        self.samples = self.skipped = self.stale_status = self.missed_deadlines = self.endpoint_dropouts = 0
        self.tripped = False
        self.trip_reason = ""
        self.last_phi = None
        self.rows = {name: [] for name in ("t", "encoders", "reading", "u_d", "diagnostics", "actuation",
                                           "status_arrival", "command_sent", "compute", "deadline_missed",
                                           "endpoint_pose", "endpoint_valid", "endpoint_used", "endpoint_stamp")}

    def _warm_up(self) -> None:
        """One law update on a scratch context at the initial state, before anything is received:
        the first real sample then does not load the compiled kernels (tens of ms)."""
        from mami_drake.controller import initial_state

        context = self.context.Clone()
        x = initial_state(self.scenario, self.model)
        self.diagram.GetInputPort("reading").FixValue(context, x)
        n = self.model.n_phi
        if self.has_stage:
            self.diagram.GetInputPort("applied_torque").FixValue(context, np.zeros(n))
            if self.law.endpoint_regression_input is not None:
                size = self.law.endpoint_regression_input.size()
                self.diagram.GetInputPort("endpoint_regression").FixValue(context, np.zeros(size))
        self.diagram.ExecuteInitializationEvents(context)
        state = context.get_discrete_state().Clone()
        context.SetTime(self.period)
        self.diagram.CalcForcedDiscreteVariableUpdate(context, state)
        self._actuation.Eval(context)

    # ------------------------------------------------------------------ receiving
    def receive(self) -> None:
        """Files the messages due by utime (a sample completes when all its messages are in)."""
        for inbox, key in ((self.statuses, "status"), (self.stages, "stage"), (self.endpoints, "endpoint")):
            if inbox is None:
                continue
            for arrival, msg in inbox.take():
                u = int(msg.utime)
                if self.last_utime is not None and u <= self.last_utime:
                    if key == "status":
                        self.stale_status += 1
                    continue
                entry = self._pending.setdefault(u, {})
                entry[key] = msg
                if key == "status":
                    entry["arrival"] = arrival
                    self.last_status_arrival = arrival if self.last_status_arrival is None else max(
                        self.last_status_arrival, arrival)

    def _complete(self, entry) -> bool:
        return "status" in entry and (not self.has_stage or "stage" in entry)

    def step(self) -> int:
        """Runs the law on the newest complete sample (older pending ones are skipped); returns
        the number of samples run (0 or 1)."""
        if self.tripped:
            return 0
        ready = [u for u, e in self._pending.items() if self._complete(e)]
        if not ready:
            return 0
        u = max(ready)
        entry = self._pending.pop(u)
        for old in [v for v in self._pending if v < u]:
            del self._pending[old]
            self.skipped += 1
        self._run(u, entry)
        return 1

    def _run(self, utime: int, entry: dict) -> None:
        status = entry["status"]
        start = self.clock()
        t = utime / US
        x = np.concatenate([status.joint_position_measured, status.joint_velocity_estimated])
        reading = x
        if self.has_stage:
            stage = entry["stage"]
            reading = np.asarray(stage.law_reading, dtype=float)
            self.diagram.GetInputPort("applied_torque").FixValue(self.context, np.asarray(stage.period_torque))
            if self.law.endpoint_regression_input is not None:
                self.diagram.GetInputPort("endpoint_regression").FixValue(
                    self.context, np.asarray(stage.payload_regression))
        self.context.SetTime(t)
        self.diagram.GetInputPort("reading").FixValue(self.context, reading)
        if self.last_utime is None:
            # The law's held value before its first sample (at the first reading), then that sample,
            # as a Simulator runs them at the start.
            self.diagram.ExecuteInitializationEvents(self.context)
        self.diagram.CalcForcedDiscreteVariableUpdate(self.context, self._state)
        self.context.SetDiscreteState(self._state)
        torque = np.array(self._actuation.Eval(self.context), dtype=float)
        self.lcm.Publish(self.link.command_channel, command_message(utime, torque).encode())
        sent = self.clock()
        arrival = entry["arrival"]
        missed = (sent - arrival) > self.period
        self.missed_deadlines += int(missed)
        self.last_utime = utime
        self.samples += 1
        act = np.asarray(self.model.actuator_phi_indices)
        self.last_phi = self.model.measured(x).phi[act]
        r = self.rows
        r["t"].append(t)
        r["encoders"].append(x)
        r["reading"].append(reading)
        r["u_d"].append(np.array(self._desired.Eval(self.context), dtype=float))
        r["diagnostics"].append(np.array(self.law.diagnostics_output.Eval(self._law_context), dtype=float))
        r["actuation"].append(torque)
        r["status_arrival"].append(arrival)
        r["command_sent"].append(sent)
        r["compute"].append(sent - start)
        r["deadline_missed"].append(missed)
        self._log_endpoint(t, entry.get("endpoint"))

    def _log_endpoint(self, t: float, msg) -> None:
        if not self.has_endpoint:
            return
        r = self.rows
        if msg is None:  # lost on the wire: a dropout
            self.endpoint_dropouts += 1
            r["endpoint_pose"].append(np.full(3, np.nan))
            r["endpoint_valid"].append(False)
            r["endpoint_used"].append(False)
            r["endpoint_stamp"].append(np.nan)
            return
        stamp = msg.sample_utime / US
        fresh = (t - stamp) <= self._endpoint_max_age and stamp <= t + 0.5 * self.period
        in_order = msg.sequence > self._last_sequence
        used = bool(msg.valid) and fresh and in_order
        if not (fresh and in_order):
            self.endpoint_dropouts += 1
        if in_order:
            self._last_sequence = msg.sequence
        r["endpoint_pose"].append(np.asarray(msg.pose, dtype=float))
        r["endpoint_valid"].append(bool(msg.valid))
        r["endpoint_used"].append(used)
        r["endpoint_stamp"].append(stamp)

    # ------------------------------------------------------------------ the watchdog
    def check_watchdog(self, now: float) -> bool:
        """Trips (once) when no status arrived within ``status_timeout`` of ``now``; returns tripped."""
        if self.tripped or self.last_status_arrival is None:
            return self.tripped
        silence = now - self.last_status_arrival
        if silence > self.watchdog.status_timeout:
            self.tripped = True
            self.trip_reason = (f"no status for {silence * 1e3:.0f} ms (limit {self.watchdog.status_timeout * 1e3:.0f} "
                                f"ms) after t = {self.last_utime / US if self.last_utime is not None else 0:.4f} s")
        return self.tripped

    def run_ended(self, now: float) -> bool:
        """Whether the statuses stopped because the robot's run ended: silent for
        ``status_timeout`` after a status within ``status_timeout`` of the scenario's duration
        (a robot lost in its last ``status_timeout`` looks the same, and its run was over)."""
        if self.tripped or self.last_status_arrival is None or self.last_utime is None:
            return False
        end = self.scenario.motion.duration - self.watchdog.status_timeout
        return self.last_utime / US >= end and now - self.last_status_arrival > self.watchdog.status_timeout

    def publish_hold(self) -> None:
        pose = np.zeros(self.model.n_phi) if self.last_phi is None else self.last_phi
        utime = 0 if self.last_utime is None else self.last_utime
        self.lcm.Publish(self.link.command_channel, hold_message(utime, pose).encode())

    @property
    def done(self) -> bool:
        return self.last_utime is not None and self.last_utime / US >= self.scenario.motion.duration - 0.5 * self.period

    # ------------------------------------------------------------------ the log
    def log(self) -> dict:
        """What the controller saw, in the project's log format (:data:`mami_drake.log.LOG_FIELDS`,
        one row per sample run) with the wire's rows (``lcm_*``) and the end-point's (``endpoint_*``)."""
        r = self.rows
        m = self.model
        n = len(r["t"])
        t = np.asarray(r["t"], dtype=float)
        nq = m.num_positions
        enc = np.asarray(r["encoders"], dtype=float).reshape(n, nq + m.num_velocities)
        reading = np.asarray(r["reading"], dtype=float).reshape(enc.shape)
        meas = [m.measured(x) for x in reading]
        log = {"t": t, "q": reading[:, :nq],
               "phi": np.array([mm.phi for mm in meas]).reshape(n, m.n_phi),
               "phidot": np.array([mm.phidot for mm in meas]).reshape(n, m.n_phi),
               "u_d": np.asarray(r["u_d"], dtype=float).reshape(n, -1)[:, : m.task_dim]}
        diag = np.asarray(r["diagnostics"], dtype=float).reshape(n, -1)
        for name, sl in self._slices.items():
            col = diag[:, sl]
            log[name] = col[:, 0] if sl.stop - sl.start == 1 else col
        s = self.scenario
        log["torque_limit"] = np.asarray(s.torque_limits(m), dtype=float)
        log["saturated"] = np.any(np.abs(log["torque"]) > log["torque_limit"], axis=1) if n else np.zeros(0, bool)
        log["state_from_sensors"] = np.array(True)
        log["e"] = log["eps"][:, 0: m.task_dim]
        log["e_bar"] = log["eps"][:, m.task_dim: 2 * m.task_dim]
        log["n_macro"] = np.array(m.n_macro)
        log["payload_mass_nominal"] = np.array(m.payload_mass)
        log["payload_mass_true"] = np.array(self.plant_model.payload_mass)
        truth = np.full(n, float(self.plant_model.payload_mass))
        if s.payload.step_time is not None:
            truth[t >= s.payload.step_time - 1e-12] *= 1.0 + s.payload.step
        log["payload_mass_true_at"] = truth
        log["phi_labels"] = np.array(m.phi_labels)
        prismatic = set(getattr(m, "prismatic_joints", ()))
        log["prismatic"] = np.array([name in prismatic for name in m.actuator_names], dtype=bool)
        log["phi_lower"] = np.asarray(m.phi_lower, dtype=float)
        log["phi_upper"] = np.asarray(m.phi_upper, dtype=float)
        log["lcm_encoders"] = enc
        log["lcm_actuation"] = np.asarray(r["actuation"], dtype=float).reshape(n, -1)
        for name in ("status_arrival", "command_sent", "compute"):
            log[f"lcm_{name}"] = np.asarray(r[name], dtype=float)
        log["lcm_deadline_missed"] = np.asarray(r["deadline_missed"], dtype=bool)
        if self.has_endpoint:
            log["endpoint_lcm_pose"] = np.asarray(r["endpoint_pose"], dtype=float).reshape(n, 3)
            log["endpoint_lcm_valid"] = np.asarray(r["endpoint_valid"], dtype=bool)
            log["endpoint_lcm_used"] = np.asarray(r["endpoint_used"], dtype=bool)
            log["endpoint_lcm_stamp"] = np.asarray(r["endpoint_stamp"], dtype=float)
        return log

    def summary(self) -> dict:
        return dict(samples=self.samples, skipped=self.skipped, stale_status=self.stale_status,
                    missed_deadlines=self.missed_deadlines, endpoint_dropouts=self.endpoint_dropouts,
                    tripped=self.tripped, trip_reason=self.trip_reason,
                    statuses_received=self.statuses.received, statuses_dropped_by_faults=self.statuses.dropped,
                    t_end=None if self.last_utime is None else self.last_utime / US)


def run_control(scenario, *, link: LinkSettings = LinkSettings(), watchdog: WatchdogSettings = WatchdogSettings(),
                faults: WireFaults = WireFaults(), out: Path, say=print) -> dict:
    """The control process in real time (the ``mami-drake control`` command): runs the law on
    each status until the scenario's duration, or holds and stops when the statuses stop. Writes
    ``out/log.npz`` (the project's log format), ``out/metrics.json`` and ``out/control.json``
    (also when interrupted: KeyboardInterrupt propagates after the log is written)."""
    from pydrake.lcm import DrakeLcm

    from mami_drake.robot.robot_side import write_log

    lcm = DrakeLcm(link.url)
    ctl = ControlSide(scenario, lcm=lcm, link=link, watchdog=watchdog, faults=faults, clock=time.monotonic)
    say(f"mami-drake control: waiting for a status on {link.url}")
    start = time.monotonic()
    tripped_at = None
    metrics = None
    try:
        while not ctl.done:
            lcm.HandleSubscriptions(1)
            ctl.receive()
            ctl.step()
            now = time.monotonic()
            if ctl.last_status_arrival is None and now - start > watchdog.start_timeout:
                raise TimeoutError(f"no status on {link.status_channel} within {watchdog.start_timeout:g} s "
                                   f"(is mami-drake robot running on {link.url}?)")
            if ctl.run_ended(now):
                break
            if ctl.check_watchdog(now):
                if tripped_at is None:
                    tripped_at = now
                    say(f"mami-drake control: {ctl.trip_reason}: holding (micro torques 0, macro joints braked "
                        "at their last pose)")
                ctl.publish_hold()
                if now - tripped_at > watchdog.stop_after:
                    break
    finally:
        log = ctl.log()
        summary = ctl.summary()
        summary.update(url=link.url, period=ctl.period)
        if len(log["t"]) > 1:
            from mami_drake.metrics import compute_metrics

            try:
                metrics = compute_metrics(log)
            except Exception as exc:  # a log too short for a figure: the log is still kept
                summary["metrics_error"] = f"{type(exc).__name__}: {exc}"
        write_log(Path(out), "log", log, summary)
        Path(out, "log.json").rename(Path(out, "control.json"))
        if metrics is not None:
            import json

            Path(out, "metrics.json").write_text(json.dumps(metrics, indent=2, default=float) + "\n")
    summary["metrics"] = metrics
    return summary
