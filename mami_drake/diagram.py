"""The simulation diagram of a scenario: :func:`build_diagram` and its :class:`BuiltDiagram`.

The diagram::

    trajectory source --desired--> controller --actuation--> plant (the mechanism's SAP
                                      ^                        MultibodyPlant, or the exact
                                      +---------state--------  ReducedPlant)

    three loggers, one sample per control period: desired, the plant state, and the
    controller's ``diagnostics`` output (every logged controller quantity in one vector)

The sampled wiring (every backend but "reference") runs the deployable controller of
:func:`~mami_drake.controller.make_controller` behind Drake's C++ trajectory source; the
"reference" wiring (a test oracle) runs the feedthrough MamiController behind
zero-order holds and Drake's Saturation. The controller's model has the nominal payload; the
plant's payload is off by ``payload_error``. Nothing here knows the mechanism's sizes or parts.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from mami_drake.control.system import MamiController
from mami_drake.controller import initial_closure, initial_state  # noqa: F401 (re-exported)
from mami_drake.scenario import Scenario
from mami_drake.trajectories import PaperTrajectory

__all__ = ["BuiltDiagram", "build_diagram", "initial_closure", "initial_phi", "initial_state"]


def initial_phi(scenario: Scenario, model) -> np.ndarray:
    """The actuated angles at t = 0 (see :func:`initial_closure`)."""
    return initial_closure(scenario, model).phi


@dataclass
class BuiltDiagram:
    """A scenario's diagram and the handles a run needs (every one a typed field: a new plant
    part, sensor or verdict gets a field here, not a string key)."""

    diagram: object
    plant: object
    """The SAP MultibodyPlant, or the exact plant (:class:`~mami_drake.plants.exact.ReducedPlant`)."""
    controller: object
    """The controller: :class:`~mami_drake.control.sampled.SampledMamiController` (the sampled
    wiring) or the feedthrough :class:`~mami_drake.control.system.MamiController`."""
    trajectory: object
    """The desired motion's source (the reference wiring's PaperTrajectory); None in the sampled
    wiring, where the source sits inside the controller (``controller_system``)."""
    loggers: dict
    """"desired", "state", "diagnostics" -> its VectorLogSink (one sample per control period)."""
    controller_model: object
    plant_model: object
    scenario: Scenario
    torque_limits: np.ndarray
    """Each actuated joint's limit [N m] in phi's order (inf: none)."""
    sap: object = None
    """The SAP plant's parts (mechanism.AddToBuilder's result), on SAP."""
    exact_plant: object = None
    """The ReducedPlant, on the exact plant."""
    sampled_controller: object = None
    """The SampledMamiController (the sampled wiring), else None."""
    early_holds: list = field(default_factory=list)
    """The zero-order holds that sample before the first control instant (set_initial_state
    starts them from the controller's output at t = 0)."""
    diagnostics_lag: bool = False
    """Whether the logged diagnostics of t_k are the evaluation of t_(k-1) (collect_log realigns)."""
    visualizer: object = None
    """The MeshcatVisualizer, when a Meshcat was given."""
    geometry_plant: object = None
    """The exact plant's query-only plant for drawing (kept alive: the pose system holds a reference)."""
    sap_actuation: object = None
    """The SAP plant's actuation system (plants/sap_actuation.py) with a non-ideal actuation, else None."""
    sensed_state_port: object = None
    """The state the controller reads: the motor-side encoders' ``motor_state`` of a plant with
    compliant transmissions, else the plant's ``state`` (plants/actuated.py)."""
    motor_logger: object = None
    """The logger of the exact actuated plant's motor sides (plants/actuated.py), else None."""
    controller_system: object = None
    """The sampled wiring's whole controller (:class:`~mami_drake.controller.MamiControllerDiagram`),
    else None."""
    endpoint: object = None
    """The end-point stage's parts (:class:`~mami_drake.control.endpoint_stage.EndpointParts`)
    when build_diagram was given one, else None."""


@dataclass
class _PlantParts:
    plant: object
    state_port: object
    actuation_port: object
    sap: object = None
    exact: object = None
    visualizer: object = None
    geometry_plant: object = None
    sap_actuation: object = None
    sensed_state_port: object = None
    motor_logger: object = None


def _add_plant(builder, s: Scenario, controller_model, plant_model, meshcat, endpoint=None) -> _PlantParts:
    """The run's plant (SAP or exact) and, with ``meshcat``, its visualizer; an end-point stage's
    ``plant_actuation`` and ``locked_group`` change the exact plant."""
    sap = None
    exact = None
    geometry_plant = visualizer = None
    sap_actuation = motor_logger = None
    if s.plant.kind == "sap":
        from mami_drake.plants.sap_actuation import add_sap_plant

        if endpoint is not None and (endpoint.plant_actuation is not None or endpoint.locked_group is not None):
            raise ValueError("an end-point stage's plant_actuation and locked_group change the exact plant only "
                             f"(plant.kind {s.plant.kind!r})")

        # The mechanism's MultibodyPlant; with a non-ideal actuation (plants/sap_actuation.py) its
        # rotors and the actuation system, whose ports are in the mechanism's layout.
        sap, state_port, actuation_port, sap_parts = add_sap_plant(builder, s, plant_model)
        sap_actuation = sap_parts.get("sap_actuation")
        sensed_state_port = sap_parts.get("sensed_state_port", state_port)
        plant = sap.plant
        scene_graph = sap.scene_graph
    else:
        # The run's initial configuration is the plant's default state too (a context reset
        # to defaults, e.g. by SetRandomContext, starts there). ReducedPlant with ideal
        # actuators, ActuatedPlant with the run's actuation (plants/actuated.py).
        from mami_drake.mechanisms.base import joint_group
        from mami_drake.plants.actuated import add_motor_logger, make_exact_plant
        from mami_drake.plants.actuated import sensed_state_port as sensed_port_of

        welded = s.plant.welded  # plant.welded, or a study's stage's own lock
        plant_actuation = None
        if endpoint is not None:
            welded = endpoint.locked_group if endpoint.locked_group is not None else welded
            plant_actuation = endpoint.plant_actuation
        plant_options = {}
        if welded is not None or plant_actuation is not None:
            plant_options = {"actuation": plant_actuation,
                             "locked_joints": () if welded is None else joint_group(plant_model, welded)}
        exact = builder.AddSystem(make_exact_plant(s, plant_model, initial_phi(s, controller_model), **plant_options))
        exact.set_name("exact_plant")
        plant = exact
        state_port = exact.GetOutputPort("state")
        sensed_state_port = sensed_port_of(s, exact)  # motor-side encoders (or the state)
        motor_logger = add_motor_logger(builder, s, exact).get("motor_logger")  # the motor sides, logged
        actuation_port = exact.GetInputPort("actuation")
        scene_graph = None
        if meshcat is not None:
            # Draw the exact plant: its q through a query-only plant's geometry.
            from pydrake.geometry import SceneGraph
            from pydrake.systems.rendering import MultibodyPositionToGeometryPose

            scene_graph = builder.AddSystem(SceneGraph())
            geometry_plant = plant_model.MakeGeometryPlant(scene_graph)
            to_pose = builder.AddSystem(
                MultibodyPositionToGeometryPose(geometry_plant, input_multibody_state=True)
            )
            builder.Connect(state_port, to_pose.get_input_port())
            builder.Connect(
                to_pose.get_output_port(), scene_graph.get_source_pose_port(geometry_plant.get_source_id())
            )
            # MultibodyPositionToGeometryPose holds only a reference to geometry_plant.
    if meshcat is not None:
        from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams

        vis_params = MeshcatVisualizerParams()
        vis_params.publish_period = max(s.control.period, 1.0 / 60.0)
        visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, vis_params)
    return _PlantParts(plant, state_port, actuation_port, sap, exact, visualizer, geometry_plant,
                       sap_actuation, sensed_state_port, motor_logger)


def _saturated(builder, port, limits: np.ndarray, name: str):
    """``port`` through Drake's Saturation at +-limits (C++), or ``port`` when none is finite."""
    if not np.any(np.isfinite(limits)):
        return port
    from pydrake.systems.primitives import Saturation

    sat = builder.AddSystem(Saturation(-limits, limits))
    sat.set_name(name)
    builder.Connect(port, sat.get_input_port())
    return sat.get_output_port()


def _sampler_timing(s: Scenario) -> tuple[float, float]:
    """(shift, sample offset) of the control samplers.

    Drake steps the SAP plant before it runs the other discrete updates of the same
    instant, so a sampler (the hold, the estimator) updating at t sees the state of
    t + time_step. On SAP the samplers therefore fire one plant step before each control
    instant t_k, where they see x(t_k), and the controller is given the desired motion of
    the state's time (shifted by one plant step); the torque then acts from t_k exactly.
    """
    shift = s.plant.time_step if (s.plant.kind == "sap" and (s.held or s.sampled_wiring)) else 0.0
    return shift, (s.control.period - shift if shift else 0.0)


def build_diagram(scenario: Scenario, *, meshcat=None, endpoint=None) -> BuiltDiagram:
    """The simulation diagram of a scenario (plant, controller, trajectory, loggers).

    Args:
        endpoint: an :class:`~mami_drake.control.endpoint_stage.EndpointStage` (an end-point
            sensor and loop between the controller and the plant; the sampled wiring only), or None.
    """
    if scenario.sampled_wiring:
        return _build_sampled_diagram(scenario, meshcat=meshcat, endpoint=endpoint)
    if endpoint is not None:
        raise ValueError("an end-point stage needs the sampled wiring (controller_backend 'compiled' or 'python', "
                         f"controller_sampling 'sampled'); got controller_backend {scenario.control.backend!r}")
    s = scenario
    builder = DiagramBuilder()
    controller_model, plant_model = s.models()
    limits = s.torque_limits(controller_model)
    limits_act = limits[np.asarray(controller_model.actuator_phi_indices)]
    hold = s.control.period if s.compensates_hold else None
    shift, sample_offset = _sampler_timing(s)
    traj = builder.AddSystem(
        PaperTrajectory(
            s.trajectory,
            origin=controller_model.home_pose,
            lookahead=None if hold is None else 0.5 * hold,
            control_shift=shift,
        )
    )
    traj.set_name("paper_trajectory")
    controller = builder.AddSystem(
        MamiController(
            settings=s.control.law,
            model=controller_model,
            true_model=plant_model,
            hold=hold,
        )
    )
    controller.set_name(f"{s.control.law.name}_controller")
    parts = _add_plant(builder, s, controller_model, plant_model, meshcat)
    state_port, actuation_port = parts.state_port, parts.actuation_port
    builder.Connect(traj.desired_control_output, controller.desired_input)
    estimator = None
    if s.control.law.estimates_payload:
        # The law's payload estimator, sampled at the control period beside it.
        estimator = builder.AddSystem(
            s.control.law.make_estimator(controller_model, period=s.control.period, offset=sample_offset)
        )
        estimator.set_name("payload_estimator")
        builder.Connect(parts.sensed_state_port, estimator.state_input)
        # Anti-windup: the estimator regresses on the torque the plant receives.
        builder.Connect(
            _saturated(builder, controller.torque_output, limits, "estimator_torque_saturation"),
            estimator.torque_input,
        )
        builder.Connect(estimator.estimate_output, controller.law_inputs["payload_estimate"])
    if hold is not None:
        builder.Connect(traj.desired_ahead_output, controller.desired_ahead_input)
    builder.Connect(parts.sensed_state_port, controller.state_input)
    if s.held:
        from pydrake.systems.primitives import ZeroOrderHold

        zoh = builder.AddSystem(ZeroOrderHold(s.control.period, controller_model.n_phi, sample_offset))
        zoh.set_name("control_sample_and_hold")
        builder.Connect(controller.actuation_output, zoh.get_input_port())
        builder.Connect(_saturated(builder, zoh.get_output_port(), limits_act, "torque_limits"), actuation_port)
        holds = [zoh]
    else:
        builder.Connect(_saturated(builder, controller.actuation_output, limits_act, "torque_limits"), actuation_port)
        holds = []
    period = s.control.period
    diagnostics_port = controller.diagnostics_output
    if shift:
        # Log what the hold sampled (the same evaluation as the applied torque), not a
        # second evaluation of the controller at the logging instant.
        size = diagnostics_port.size()
        diag_hold = builder.AddSystem(ZeroOrderHold(s.control.period, size, sample_offset))
        diag_hold.set_name("diagnostics_sample_and_hold")
        builder.Connect(controller.diagnostics_output, diag_hold.get_input_port())
        diagnostics_port = diag_hold.get_output_port()
        holds.append(diag_hold)
    # The holds that sample before the first control instant start from the controller's
    # output at t = 0 (set_initial_state), not from Drake's default zeros.
    return _finish_diagram(
        builder, s, (traj.desired_output, state_port, diagnostics_port), period, limits, parts,
        controller=controller, trajectory=traj, models=(controller_model, plant_model),
        early_holds=holds if shift else [],
    )


def _finish_diagram(builder, s: Scenario, logged_ports, period, limits, parts: _PlantParts, *, controller,
                    trajectory, models, **fields) -> BuiltDiagram:
    """Both wirings' last steps: log (desired, state, diagnostics) at ``period`` and build."""
    loggers = {
        name: LogVectorOutput(port, builder, period)
        for name, port in zip(("desired", "state", "diagnostics"), logged_ports, strict=True)
    }
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name("mami_simulation")
    return BuiltDiagram(
        diagram, parts.plant, controller, trajectory, loggers, *models, scenario=s, torque_limits=limits,
        sap=parts.sap, exact_plant=parts.exact, visualizer=parts.visualizer, geometry_plant=parts.geometry_plant,
        sap_actuation=parts.sap_actuation, sensed_state_port=parts.sensed_state_port, motor_logger=parts.motor_logger,
        **fields,
    )


def _build_sampled_diagram(s: Scenario, *, meshcat=None, endpoint=None) -> BuiltDiagram:
    """The diagram with the scenario's whole controller (:func:`~mami_drake.controller.make_controller`:
    the law, and with an end-point stage its compensation and loops, one Diagram), the plant, and
    on the plant's side the encoders' noise and the end-point sensor; everything outside the
    controller's Python systems is Drake's C++. The controller clips its own torque."""
    from mami_drake.control.endpoint_stage import stage_from_scenario
    from mami_drake.controller import make_controller

    builder = DiagramBuilder()
    controller_model, plant_model = s.models()
    limits = s.torque_limits(controller_model)
    shift, sample_offset = _sampler_timing(s)
    stage = stage_from_scenario(s, controller_model) if endpoint is None else endpoint
    controller = builder.AddSystem(
        make_controller(
            s,
            models=(controller_model, plant_model),
            offset=sample_offset,
            desired_shift=shift,
            # With a sample at every SAP step, the first step is the reference wiring's
            # feedthrough evaluation: at the desired motion of t = 0, not of the next step.
            initial_desired=(
                s.trajectory.evaluate(0.0, controller_model.home_pose) if s.plant.kind == "sap" and not s.held else None
            ),
            stage=stage,
        )
    )
    if controller.desired_input is not None:
        raise ValueError("control.desired_motion 'input' is a controller for a lab's own loop; a simulation runs the "
                         "scenario's planned motion (control.desired_motion: internal)")
    parts = _add_plant(builder, s, controller_model, plant_model, meshcat, stage)
    builder.Connect(parts.sensed_state_port, controller.encoders_input)
    if controller.encoder_noise_input is not None:
        # The encoders' noise: a seeded Gaussian source sampled at the control period (C++).
        from pydrake.common import RandomDistribution
        from pydrake.systems.primitives import Gain, RandomSource

        n = controller_model.n_phi
        source = builder.AddSystem(RandomSource(RandomDistribution.kGaussian, n, s.control.period))
        source.set_name("encoder_noise_source")
        gain = builder.AddSystem(Gain(s.sensors.noise, n))
        gain.set_name("encoder_noise")
        builder.Connect(source.get_output_port(0), gain.get_input_port())
        builder.Connect(gain.get_output_port(), controller.encoder_noise_input)
    builder.Connect(controller.actuation_output, parts.actuation_port)
    parts_endpoint = None
    if stage is not None:
        from mami_drake.control.endpoint_stage import add_endpoint_sensor

        seed = s.seed if s.endpoint.sensor.seed is None or endpoint is not None else s.endpoint.sensor.seed
        parts_endpoint = add_endpoint_sensor(
            builder, stage, seed=seed, state_port=parts.state_port, encoder_port=parts.sensed_state_port,
            controller=controller, plant_model=plant_model,
        )
    # On the exact plant the loggers publish at t_k before the update of t_k: the logged
    # diagnostics of t_k are the evaluation of t_(k-1) (collect_log realigns them).
    return _finish_diagram(
        builder, s, (controller.desired_output, parts.state_port, controller.diagnostics_output), s.control.period,
        limits, parts, controller=controller.law, trajectory=None, models=(controller_model, plant_model),
        sampled_controller=controller.law, diagnostics_lag=s.plant.kind == "exact", endpoint=parts_endpoint,
        controller_system=controller,
    )
