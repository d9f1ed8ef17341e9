"""The deployable controller: :func:`make_controller` builds the whole controller a scenario describes.

One factory for every controller: the 1 kHz law alone, the macro robot with its own end-point
loop (a), or the macro-micro pair (b) with its macro compensation, its centring loop and its
10 kHz micro loop cancelling the gears' transmission error. The result is one Drake
:class:`~pydrake.systems.framework.Diagram`, :class:`MamiControllerDiagram`, with named,
exported ports. It reads what a real controller reads (the motor-side encoders and a
time-stamped end-point pose with its validity flag), never the simulated state, and the
end-point sensor is a system on the plant's side. The project's own simulation
(:func:`mami_drake.diagram.build_diagram`) wires plant -> sensor -> this controller -> plant,
and a lab wires its robot or its own simulator the same way.

Ports of :class:`MamiControllerDiagram` (by name; handles kept as attributes):

- ``encoders`` (input, ``controller.encoders_input``): the plant's full state vector (q, v) in
  the model's order as the encoders give it (``model.num_positions + model.num_velocities``):
  on a plant with compliant gears the motor-side encoders divided by the gear ratio; only the
  actuated coordinates phi, phidot are read, the passive coordinates warm-start the closure.
- ``endpoint_pose`` (input, 3; with an end-point loop): the end-point sensor's reading
  (x [m], y [m], theta [rad]) of the plate in the world.
- ``endpoint_valid`` (input, 1): 1 when the reading is fresh, 0 in a dropout.
- ``endpoint_stamp`` (input, 1): the time [s] at which the reading was taken. A reading older
  than the sensor's declared latency (plus half a period), or from the future, is treated as a
  dropout (:class:`EndpointFreshness`).
- ``desired`` (input, 9; ``control.desired_motion: input`` only): (u_d, u_d_dot, u_d_ddot) now;
  with ``desired_ahead`` (hold compensation) the same at t + period / 2. By default
  (``internal``) the scenario's planned motion is a source inside the controller.
- ``encoder_noise`` (input, n_phi; a simulated encoder noise only, ``sensors.noise`` > 0).
- ``actuation`` (output, n_phi): the torque to apply, clipped to the torque limits, in the
  plant's actuator order: ``actuation[i]`` drives ``phi[controller.actuator_phi_indices[i]]``.
- ``desired`` (output, 9; the internal motion only), ``diagnostics`` (the law's logged
  quantities, :meth:`~mami_drake.control.sampled.SampledMamiController.diagnostics_slices`),
  and with an end-point stage ``loop_diagnostics``, ``centering_diagnostics``, ``law_reading``
  (the encoders corrected for the deflection, what the law reads) and ``feedforward``.

The initial state: a controller starts from its context's defaults and its initialization
events, which evaluate the law at the first encoder reading. The plant starts at the
scenario's assembled configuration, :func:`initial_closure` (the end effector at home plus
``motion.initial_offset``, micro joints at nominal, at rest): ``sol.q`` for a MultibodyPlant's
positions, ``sol.phi`` for the actuated angles; :func:`initial_state` is the full state (q, v)
at rest, what the encoders read at t = 0.

A loop outside Drake's Simulator (the law alone, ``control.desired_motion: input``; every law)::

    from mami_drake.controller import initial_state, make_controller

    controller = make_controller(scenario)
    model = controller.model
    x = initial_state(scenario, model)                  # the encoders at t = 0 (q, v)
    traj, home = scenario.trajectory, model.home_pose
    context = controller.CreateDefaultContext()
    controller.encoders_input.FixValue(context, x)
    controller.desired_input.FixValue(context, traj.evaluate(0.0, home))
    if controller.desired_ahead_input is not None:
        controller.desired_ahead_input.FixValue(context, traj.evaluate(0.5 * scenario.control.period, home))
    controller.ExecuteInitializationEvents(context)   # the held value before the first sample
    state = context.get_discrete_state().Clone()
    for k in range(1, n):
        torque = controller.actuation_output.Eval(context)  # send to the actuators
        ...                                                  # wait one period, measure x
        context.SetTime(k * scenario.control.period)
        controller.encoders_input.FixValue(context, x)
        controller.desired_input.FixValue(context, traj.evaluate(context.get_time(), home))
        ...                                                  # desired_ahead the same, at t + h / 2
        controller.CalcForcedDiscreteVariableUpdate(context, state)
        context.SetDiscreteState(state)

(``tests/test_controller_factory.py`` runs this snippet for every law, and drives the
macro-micro controller (b) around a bare SAP plant of its own, matching ``simulate``.)
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, Diagram, DiagramBuilder, LeafSystem

from mami_drake.mechanisms import ClosureError, ClosureSolution

__all__ = ["EndpointFreshness", "MamiControllerDiagram", "initial_closure", "initial_state", "make_controller",
           "make_law"]

DESIRED_MOTIONS = ("internal", "input")


def initial_closure(scenario, model) -> ClosureSolution:
    """The assembled configuration at t = 0: the end effector at home plus the initial
    offset, small joints at nominal, at rest (the mechanism's inverse kinematics)."""
    offset = scenario.initial_offset  # the paper's motion.initial_offset; a plan's start plus its own
    u0 = model.home_pose + np.asarray(offset, dtype=float)
    try:
        return model.inverse(u0)
    except ClosureError as exc:
        where = f"the initial offset {tuple(offset)} is outside the workspace: "
        raise exc.prefixed(where) from exc


def initial_state(scenario, model) -> np.ndarray:
    """The plant's full state (q, v) at t = 0 in the model's order (see :func:`initial_closure`):
    the assembled configuration at rest, what the encoders of a plant at rest read."""
    sol = initial_closure(scenario, model)
    return np.concatenate([np.asarray(sol.q, dtype=float), np.zeros(model.num_velocities)])


def make_law(scenario, *, models=None, offset: float = 0.0, initial_desired=None,
             applied_torque_input: bool = False, forced_at_samples: float | None = None):
    """The sampled 1 kHz law of ``scenario`` alone
    (:class:`~mami_drake.control.sampled.SampledMamiController`): the law, its control period,
    hold compensation, torque limits and encoder models.

    Args:
        models: (controller's model, plant's model), default ``scenario.models()``; the
            plant's model is read only by a law with oracle bounds.
        offset: the first periodic sample's time [s] (a simulation's sampler timing; 0 on a robot).
        initial_desired: the desired motion at which the held value before the first sample is
            evaluated (at initialization); None: the ``desired`` input.
        applied_torque_input: declare the ``applied_torque`` input (the payload estimator
            regresses on it, e.g. an end-point loop's period torque, instead of its own torque).
        forced_at_samples: a forced update runs the law only at its own instants, within this
            time [s] (SampledMamiController; None: at every forced update).

    Raises:
        ValueError: the scenario's controller is not a sampled one (the "reference" backend or
            a continuous controller on the exact plant).
    """
    from mami_drake.control.sampled import SampledMamiController

    s = scenario
    if not s.sampled_wiring:
        raise ValueError(
            "make_controller needs a sampled controller: control.backend 'compiled' or 'python' and, on the "
            f"exact plant, control.sampling 'sampled' (got control.backend {s.control.backend!r}, "
            f"control.sampling {s.control.sampling!r})"
        )
    controller_model, plant_model = s.models() if models is None else models
    law = SampledMamiController(
        settings=s.control.law,
        model=controller_model,
        true_model=plant_model,
        period=s.control.period,
        offset=offset,
        hold=s.control.period if s.compensates_hold else None,
        torque_limits=s.torque_limits(controller_model),
        sensors=s.sensors,
        backend="python" if s.control.backend == "python" else "compiled",
        initial_desired=initial_desired,
        applied_torque_input=applied_torque_input,
        forced_at_samples=forced_at_samples,
    )
    law.set_name(f"{s.control.law.name}_controller")
    return law


class EndpointFreshness(LeafSystem):
    """The end-point reading's validity as the loops use it: the sensor's flag, and 0 for a stale
    reading or one stamped in the future (treated as a dropout).

    .. pydrake_system::

        name: EndpointFreshness
        input_ports:
        - valid
        - stamp
        output_ports:
        - valid

    - ``valid`` (input, 1): the sensor's flag; ``stamp`` (input, 1): when the reading was taken [s].
    - ``valid`` (output, 1): the flag, and 0 when t - stamp > latency + period / 2 or
      stamp > t + period / 2 (half a period: the sample instants' rounding, far below a period).

    Args: latency, period: the sensor's declared latency and sample period [s].
    """

    def __init__(self, *, latency: float, period: float):
        super().__init__()
        self.max_age = float(latency) + 0.5 * float(period)
        self.max_lead = 0.5 * float(period)
        self.valid_input = self.DeclareVectorInputPort("valid", 1)
        self.stamp_input = self.DeclareVectorInputPort("stamp", 1)
        self.valid_output = self.DeclareVectorOutputPort("valid", BasicVector(1), self._calc)

    def _calc(self, context, output) -> None:
        valid = self.valid_input.Eval(context)[0]
        age = context.get_time() - self.stamp_input.Eval(context)[0]
        fresh = -self.max_lead <= age <= self.max_age
        output.SetAtIndex(0, valid if fresh else 0.0)


class MamiControllerDiagram(Diagram):
    """The whole controller of a scenario (module docstring): the law, and with an end-point
    stage the macro compensation, the centring loop and the last end-point loop.

    .. pydrake_system::

        name: MamiControllerDiagram
        input_ports:
        - encoders
        - endpoint_pose (with an end-point loop)
        - endpoint_valid (with an end-point loop)
        - endpoint_stamp (with an end-point loop)
        - desired (control.desired_motion input)
        - desired_ahead (control.desired_motion input, hold compensation)
        - encoder_noise (simulated encoder noise)
        output_ports:
        - actuation
        - desired (control.desired_motion internal)
        - diagnostics
        - loop_diagnostics (with an end-point loop)
        - centering_diagnostics (with a centring loop)
        - law_reading (with the compensation)
        - feedforward (with the compensation)

    Attributes: the systems inside (``law``, ``compensation``, ``centering``, ``loop``, ``freshness``;
    None when absent; where the end-point stage's 10 kHz side runs as one compiled system,
    ``stage_step``, an :class:`~mami_drake.control.endpoint_step.EndpointStageStep`, the last
    four are the parts it is made of, outside the diagram), ``model`` (the controller's), ``stage`` (the
    :class:`~mami_drake.control.endpoint_stage.EndpointStage` or None), ``torque_limits`` (phi
    order), ``actuator_phi_indices``, and a handle per exported port (``encoders_input``, ...,
    ``actuation_output``; None when absent).
    """

    def __init__(self, scenario, *, models=None, offset: float = 0.0, desired_shift: float = 0.0,
                 initial_desired=None, stage=None, reference: bool = False):
        super().__init__()
        self.reference = bool(reference)
        self._offset = float(offset)
        self.stage_step = None
        from mami_drake.control.endpoint_stage import stage_from_scenario

        s = scenario
        controller_model, plant_model = s.models() if models is None else models
        if stage is None:
            stage = stage_from_scenario(s, controller_model)
        self.model = controller_model
        self.stage = stage
        self.scenario = s
        limits = s.torque_limits(controller_model)
        self.torque_limits = limits
        self.actuator_phi_indices = tuple(controller_model.actuator_phi_indices)
        builder = DiagramBuilder()
        has_loop = stage is not None and stage.loop is not None
        # With an end-point loop a loop by hand forces every 10 kHz sample: the law then updates
        # at its own instants only (within half a loop period: the two clocks' rounding).
        forced = 0.5 * stage.loop.period if has_loop else None
        law = builder.AddSystem(make_law(s, models=(controller_model, plant_model), offset=offset,
                                         initial_desired=initial_desired, applied_torque_input=has_loop,
                                         forced_at_samples=forced))
        self.law = law
        exported_in = {}

        def export_in(port, name):
            if name in exported_in:
                builder.ConnectInput(name, port)
            else:
                exported_in[name] = builder.ExportInput(port, name)

        # The desired motion: the scenario's planned motion inside, or an input.
        if s.control.desired_motion == "internal":
            from mami_drake.motions import add_motion_source

            shifts = {"desired": 0.0, "desired_control": desired_shift}
            if s.compensates_hold:
                shifts["desired_ahead"] = desired_shift + 0.5 * s.control.period
            traj = add_motion_source(builder, s.trajectory, controller_model.home_pose, shifts)

            def connect_desired(port, control=False):
                builder.Connect(traj["desired_control" if control else "desired"], port)

            def connect_ahead(port):
                builder.Connect(traj["desired_ahead"], port)
        else:
            if desired_shift:
                raise ValueError("a desired-motion input takes no time shift (the caller gives the motion it wants)")
            traj = None

            def connect_desired(port, control=False):
                export_in(port, "desired")

            def connect_ahead(port):
                export_in(port, "desired_ahead")

        connect_desired(law.desired_input, control=True)
        if law.desired_ahead_input is not None:
            connect_ahead(law.desired_ahead_input)
        if law.encoder_noise_input is not None:
            export_in(law.encoder_noise_input, "encoder_noise")
        outputs = {}
        self.compensation = self.centering = self.loop = self.freshness = self.servo = None
        if stage is None:
            export_in(law.state_input, "encoders")
            outputs["actuation"] = law.actuation_output
        else:
            outputs.update(self._add_stage(builder, stage, s, law, controller_model, limits, export_in,
                                           connect_desired))
        if traj is not None:
            outputs["desired"] = traj["desired"]
        outputs["diagnostics"] = law.diagnostics_output
        exported_out = {name: builder.ExportOutput(port, name) for name, port in outputs.items()}
        builder.BuildInto(self)
        self.set_name(f"{s.control.law.name}_controller" if stage is None else "mami_controller")

        def in_port(name):
            return self.GetInputPort(name) if name in exported_in else None

        def out_port(name):
            return self.GetOutputPort(name) if name in exported_out else None

        self.encoders_input = in_port("encoders")
        self.endpoint_pose_input = in_port("endpoint_pose")
        self.endpoint_valid_input = in_port("endpoint_valid")
        self.endpoint_stamp_input = in_port("endpoint_stamp")
        self.desired_input = in_port("desired")
        self.desired_ahead_input = in_port("desired_ahead")
        self.encoder_noise_input = in_port("encoder_noise")
        self.actuation_output = out_port("actuation")
        self.desired_output = out_port("desired")
        self.diagnostics_output = out_port("diagnostics")
        self.loop_diagnostics_output = out_port("loop_diagnostics")
        self.centering_diagnostics_output = out_port("centering_diagnostics")
        self.law_reading_output = out_port("law_reading")
        self.feedforward_output = out_port("feedforward")

    def _add_stage(self, builder, stage, s, law, model, limits, export_in, connect_desired) -> dict:
        """The end-point stage's systems inside the controller; returns the outputs to export.

        Wiring (the law's sample of t_k reaches the plant at t_k through both loops: each latches
        only its own correction; control/micro_loop.py, "Timing")::

            encoders -> [compensation] -> law -> [servo] -> [centering] -> loop -> actuation
        """
        from mami_drake.control.micro_loop import EndpointLoop

        outputs = {}
        servo = self._add_servo(builder, stage, s, law, model, connect_desired)
        law_torque = law.actuation_output if servo is None else servo.actuation_output
        compensation = None
        if stage.compensation is not None:
            from mami_drake.control.macro_compensation import MacroCompensation

            c = s.endpoint.compensation
            compensation = MacroCompensation(
                model=model, actuation=stage.compensation, rotor_feedback=c.rotor_feedback,
                observer_ratio=c.observer_ratio, period=s.control.period,
                forced_at_samples=0.5 * stage.loop.period if stage.loop is not None else None)
        if stage.loop is not None and not self.reference:
            from mami_drake.control.endpoint_step import fusable

            loop = EndpointLoop(settings=stage.loop, sensor=stage.sensor, model=model, torque_limits=limits)
            centering = None if stage.centering is None else EndpointLoop(
                settings=stage.centering, sensor=stage.sensor, model=model, torque_limits=limits)
            if fusable(loop, centering, compensation):
                return self._add_fused(builder, stage, law, loop, centering, compensation, export_in,
                                       connect_desired, law_torque)
        if compensation is not None:
            compensation = builder.AddSystem(compensation)
            compensation.set_name("macro_compensation")
            if self.reference:
                compensation.compiled = None
            export_in(compensation.motor_state_input, "encoders")
            connect_desired(compensation.desired_input)
            builder.Connect(law_torque, compensation.law_actuation_input)  # rotor feedback
            encoders = compensation.link_state_output
            builder.Connect(encoders, law.state_input)
            if servo is not None:
                builder.Connect(encoders, servo.reading_input)
            outputs["law_reading"] = encoders
            outputs["feedforward"] = compensation.feedforward_output
        else:
            export_in(law.state_input, "encoders")
            encoders = None
        self.compensation = compensation

        def connect_encoders(port):
            if encoders is None:
                export_in(port, "encoders")
            else:
                builder.Connect(encoders, port)

        loop_settings = stage.loop
        if loop_settings is None:
            # No end-point loop (the laws alone): the sensor only observes; the controller reads no pose.
            outputs["actuation"] = law.actuation_output
            return outputs
        freshness = builder.AddSystem(EndpointFreshness(latency=stage.sensor.latency, period=stage.sensor.period))
        freshness.set_name("endpoint_freshness")
        export_in(freshness.valid_input, "endpoint_valid")
        export_in(freshness.stamp_input, "endpoint_stamp")
        self.freshness = freshness
        loop = builder.AddSystem(EndpointLoop(settings=loop_settings, sensor=stage.sensor, model=model,
                                              torque_limits=limits))
        loop.set_name(f"endpoint_loop_{loop_settings.joints}")
        self.loop = loop
        if self.reference:
            loop.compiled = None
        connect_encoders(loop.state_input)
        law_port = law_torque
        centering = None
        if stage.centering is not None:
            # The first loop adds its correction to the law's torque; the second reads the sum.
            centering = builder.AddSystem(EndpointLoop(settings=stage.centering, sensor=stage.sensor, model=model,
                                                       torque_limits=limits))
            centering.set_name(f"endpoint_centering_{stage.centering.joints}")
            if self.reference:
                centering.compiled = None
            connect_encoders(centering.state_input)
            builder.Connect(law_torque, centering.law_actuation_input)
            connect_desired(centering.desired_input)
            export_in(centering.pose_input, "endpoint_pose")
            builder.Connect(freshness.valid_output, centering.valid_input)
            law_port = centering.actuation_output
            builder.Connect(centering.interval_actuation_output, loop.law_interval_input)
            outputs["centering_diagnostics"] = centering.diagnostics_output
        self.centering = centering
        builder.Connect(law_port, loop.law_actuation_input)
        connect_desired(loop.desired_input)
        export_in(loop.pose_input, "endpoint_pose")
        builder.Connect(freshness.valid_output, loop.valid_input)
        if compensation is not None:
            builder.Connect(loop.actuation_output, compensation.applied_input)
            builder.Connect(compensation.feedforward_output, loop.feedforward_input)
        if law.applied_torque_input is not None:
            builder.Connect(loop.period_torque_output, law.applied_torque_input)
        if law.endpoint_regression_input is not None:
            # The payload estimator's end-point regression (control/estimation.py): the link angles
            # the loop reconstructs from the end-point reading, with the torque over each period.
            builder.Connect(loop.payload_regression_output, law.endpoint_regression_input)
        outputs["loop_diagnostics"] = loop.diagnostics_output
        outputs["actuation"] = loop.actuation_output
        return outputs


    def _add_servo(self, builder, stage, s, law, model, connect_desired):
        """The motor-side joint loops (``endpoint.servo``; control/joint_servo.py) between the law
        and the end-point stage, or None; its ``reading`` is connected with the law's."""
        cfg = s.endpoint.servo
        if not cfg.joints:
            return None
        from mami_drake.control.joint_servo import JointServo

        if stage.compensation is None:
            raise ValueError("endpoint.servo needs endpoint.compensation (the nominal actuation)")
        servo = builder.AddSystem(JointServo(
            model=model, actuation=stage.compensation, settings=cfg.settings(s.control.period),
            offset=self._offset, forced_at_samples=0.5 * stage.loop.period if stage.loop is not None else None))
        servo.set_name("joint_servo")
        connect_desired(servo.desired_input, control=True)
        builder.Connect(law.actuation_output, servo.law_actuation_input)
        self.servo = servo
        return servo

    def _add_fused(self, builder, stage, law, loop, centering, compensation, export_in, connect_desired,
                   law_torque) -> dict:
        """The end-point stage's 10 kHz side as one system (control/endpoint_step.py), wired as
        the separate systems are; returns the outputs to export."""
        from mami_drake.control.endpoint_step import EndpointStageStep

        freshness = EndpointFreshness(latency=stage.sensor.latency, period=stage.sensor.period)
        step = builder.AddSystem(EndpointStageStep(loop=loop, centering=centering, compensation=compensation,
                                                   freshness=freshness))
        step.set_name("endpoint_stage_step")
        self.loop, self.centering, self.compensation, self.freshness = loop, centering, compensation, freshness
        self.stage_step = step
        export_in(step.encoders_input, "encoders")
        export_in(step.pose_input, "endpoint_pose")
        export_in(step.valid_input, "endpoint_valid")
        export_in(step.stamp_input, "endpoint_stamp")
        connect_desired(step.desired_input)
        builder.Connect(law_torque, step.law_actuation_input)
        if self.servo is not None:
            builder.Connect(step.law_reading_output, self.servo.reading_input)
        if compensation is not None:
            builder.Connect(step.law_reading_output, law.state_input)
        else:
            export_in(law.state_input, "encoders")
        if law.applied_torque_input is not None:
            builder.Connect(step.period_torque_output, law.applied_torque_input)
        if law.endpoint_regression_input is not None:
            builder.Connect(step.payload_regression_output, law.endpoint_regression_input)
        outputs = {"actuation": step.actuation_output, "loop_diagnostics": step.loop_diagnostics_output}
        if compensation is not None:
            outputs["law_reading"] = step.law_reading_output
            outputs["feedforward"] = step.feedforward_output
        if centering is not None:
            outputs["centering_diagnostics"] = step.centering_diagnostics_output
        return outputs


def make_controller(scenario, *, models=None, offset: float = 0.0, desired_shift: float = 0.0,
                    initial_desired=None, stage=None, reference: bool = False) -> MamiControllerDiagram:
    """The whole controller of ``scenario`` as one Diagram (see the module docstring for its ports).

    Args:
        scenario: a :class:`~mami_drake.scenario.Scenario` whose wiring is sampled
            (``control.backend`` "compiled" or "python", and on the exact plant
            ``control.sampling`` "sampled").
        models: (controller's model, plant's model), default ``scenario.models()``; the
            plant's model is read only by a law with oracle bounds.
        offset: the law's first periodic sample's time [s] (a simulation's sampler timing; 0 on a robot).
        desired_shift: the time shift [s] of the law's desired motion (a simulation's sampler
            timing on SAP; 0 on a robot).
        initial_desired: the desired motion at which the law's held value before the first
            sample is evaluated; None: its ``desired`` input.
        stage: an :class:`~mami_drake.control.endpoint_stage.EndpointStage` in place of the
            scenario's ``endpoint`` group (a study's variant); None: the scenario's.
        reference: the end-point stage as its separate systems on their Python paths (the
            reference the tests compare with); False: its 10 kHz side as one compiled system
            (:class:`~mami_drake.control.endpoint_step.EndpointStageStep`) where its parts
            have compiled paths, else the separate systems.

    Raises:
        ValueError: the scenario's controller is not a sampled one.
    """
    return MamiControllerDiagram(scenario, models=models, offset=offset, desired_shift=desired_shift,
                                 initial_desired=initial_desired, stage=stage, reference=reference)
