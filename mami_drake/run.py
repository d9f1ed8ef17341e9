"""Running a scenario: the up-front checks, the simulator, the payload step, the log.

:func:`simulate` is the pipeline of every study (scenario -> :func:`~mami_drake.diagram.build_diagram`
-> run -> :func:`~mami_drake.log.collect_log` -> :func:`~mami_drake.metrics.compute_metrics`):
the comparison, the trade-off, the fault catalogue and the Monte Carlo all call it. Runs are
deterministic: the same scenario gives identical logs.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
from pydrake.systems.analysis import ApplySimulatorConfig, Simulator

from mami_drake.diagram import BuiltDiagram, build_diagram, initial_closure
from mami_drake.log import collect_log
from mami_drake.metrics import compute_metrics
from mami_drake.scenario import Scenario
from mami_drake.trajectories import check_conditioning, check_planned_torque, check_workspace

__all__ = [
    "SimulationDiverged",
    "SimulationResult",
    "check_before_run",
    "check_motion",
    "make_simulator",
    "set_initial_state",
    "set_payload_mass",
    "simulate",
]


class SimulationDiverged(RuntimeError):
    """The motion ran away: the exact plant's error-controlled integrator could not go on."""


@dataclass
class SimulationResult:
    scenario: Scenario
    log: dict
    metrics: dict
    wall_time: float
    built: BuiltDiagram | None = None
    stage: object = None
    """The run's end-point stage (:class:`~mami_drake.control.endpoint_stage.EndpointStage`), else None."""
    endpoint: dict | None = None
    """With an end-point stage: its arrays (:func:`~mami_drake.endpoint_metrics.endpoint_rows`:
    the plate's true error at the sensor's period, the loop's diagnostics), whose figures are
    ``metrics["endpoint"]``; else None."""


def set_initial_state(built: BuiltDiagram, context, scenario: Scenario) -> None:
    """Installs the run's initial state (:func:`initial_closure`) in a diagram context."""
    sol0 = initial_closure(scenario, built.controller_model)
    if scenario.plant.kind == "sap":
        plant_context = built.plant.GetMyMutableContextFromRoot(context)
        actuation = built.sap_actuation  # rotors too (plants/sap_actuation.py)
        built.plant.SetPositions(plant_context, sol0.q if actuation is None else actuation.plant_positions(sol0.q))
        built.plant.SetVelocities(plant_context, np.zeros(built.plant.num_velocities()))
    else:
        exact_context = built.exact_plant.GetMyMutableContextFromRoot(context)
        built.exact_plant.SetPhiState(exact_context, sol0.phi, np.zeros(built.controller_model.n_phi))
    for hold in built.early_holds:
        # The held value over [0, first sample): the controller at the initial state.
        value = hold.get_input_port().Eval(hold.GetMyContextFromRoot(context))
        hold.SetVectorState(hold.GetMyMutableContextFromRoot(context), value)


def set_payload_mass(built: BuiltDiagram, context, mass: float) -> None:
    """Sets the plant's payload mass [kg] in a diagram context (its centre of mass and unit
    inertia kept: a uniformly denser plate): a parameter of the SAP plant's body, or the exact
    plant's numeric parameter. The controller's model is not told."""
    if built.exact_plant is not None:
        built.exact_plant.SetPayloadMass(built.exact_plant.GetMyMutableContextFromRoot(context), mass)
        return
    from pydrake.multibody.tree import SpatialInertia

    plant = built.plant
    body = plant.GetBodyByName(built.plant_model.payload_body_name, built.sap.model_instance)
    M = body.default_spatial_inertia()
    body.SetSpatialInertiaInBodyFrame(
        plant.GetMyMutableContextFromRoot(context), SpatialInertia(mass, M.get_com(), M.get_unit_inertia())
    )


def make_simulator(built: BuiltDiagram, scenario: Scenario, context=None) -> Simulator:
    """A Simulator of the diagram with the scenario's integrator settings applied
    (:func:`simulator_config_for`: the realistic exact plant's scheme at the default settings)."""
    simulator = Simulator(built.diagram) if context is None else Simulator(built.diagram, context)
    ApplySimulatorConfig(simulator_config_for(built, scenario), simulator)
    return simulator


def simulator_config_for(built: BuiltDiagram, scenario: Scenario):
    """The integrator settings of a run: the scenario's ``simulator_config``, except that a run on
    the realistic exact plant (an ActuatedPlant with compliant joints) at the project's default
    integrator (error-controlled RK3 at 1e-8) takes :data:`REALISTIC_SCHEME` at
    :data:`REALISTIC_ACCURACY`, with the same step limit: the gears' modes and the transmission
    error's ripple are smooth, and the fifth-order scheme resolves them in a fifth of the steps,
    at a plate error as close to a tight reference as RK3 at 1e-8 (docs/macro_actuation.md,
    "Cost": equal plate accuracy, not equal tolerance). Any other setting is the scenario's own,
    and the idealized runs are unchanged."""
    from mami_drake.plants.actuated import ActuatedPlant
    from mami_drake.scenario import _simulator_values, default_simulator_config

    config = scenario.simulator_config
    plant = built.exact_plant
    realistic = isinstance(plant, ActuatedPlant) and len(plant.compliant_joints) > 0
    if realistic and REALISTIC_SCHEME and _simulator_values(scenario.simulator) == _simulator_values(
        default_simulator_config()
    ):
        config.integration_scheme = REALISTIC_SCHEME
        config.accuracy = REALISTIC_ACCURACY
    return config


REALISTIC_SCHEME = "runge_kutta5"
"""The scheme the realistic exact plant takes at the default integrator settings (None: the
scenario's own, as for every other plant)."""
REALISTIC_ACCURACY = 1.0e-10
"""Its accuracy: the plate error of the paper's run with every datasheet part is then within
0.02 nm of a reference at 1e-11, where RK3 at 1e-8 was within 0.01 nm (docs/macro_actuation.md)."""


def check_before_run(scenario: Scenario, model=None) -> None:
    """What a run refuses up front, before it builds anything: an initial offset outside the
    workspace, a planned motion that leaves the workspace, passes near a singular pose of G_l
    (:func:`~mami_drake.trajectories.check_conditioning`) or needs more torque than the limits
    allow (:func:`~mami_drake.trajectories.check_planned_torque`).

    Args:
        model: the controller's model (default: the scenario's).

    Raises:
        ClosureError, NearSingularMotion, InfeasibleMotion, MechanismError: naming the cause.
    """
    s = scenario.validate()  # the one check of every field (a scenario may be changed by hand)
    model = s.models()[0] if model is None else model
    initial_closure(s, model)
    check_motion(s, model)


def check_motion(scenario: Scenario, model=None) -> None:
    """The checks of :func:`check_before_run` that depend on the planned motion alone (not on
    the initial offset nor the plant's payload): workspace, conditioning, planned torque.

    A study's runs share one planned motion for one nominal model, so a passed check is
    remembered per process (keyed by the model, the trajectory and the torque limits) and
    each run pays the ~1.4 s of these checks once, not once per run.
    """
    s = scenario
    model = s.models()[0] if model is None else model
    limits = s.torque_limits(model)
    key = (id(model), s.trajectory, tuple(float(v) for v in limits))
    if _PASSED_MOTIONS.get(key) is model:
        return
    check_workspace(model, s.trajectory)
    check_conditioning(model, s.trajectory)
    check_planned_torque(model, s.trajectory, limits)
    if len(_PASSED_MOTIONS) >= 64:
        _PASSED_MOTIONS.clear()
    _PASSED_MOTIONS[key] = model


_PASSED_MOTIONS: dict = {}
"""(id(model), trajectory, limits) -> the model (kept alive, so its id is not reused) of
every planned motion that passed :func:`check_motion` in this process."""


def simulate(scenario: Scenario, *, meshcat=None, keep_diagram: bool = False, endpoint=None) -> SimulationResult:
    """Runs a scenario; returns its log (LOG_FIELDS and the law's diagnostics), metrics and wall time.

    ``endpoint``: an end-point stage between the controller and the plant
    (:class:`~mami_drake.control.endpoint_stage.EndpointStage`; its rows in the log as ``endpoint_*``).

    Raises:
        ClosureError: the trajectory leaves the workspace (found before the run) or a
            loop cannot close during it (the message names the time and the loop).
        NearSingularMotion, InfeasibleMotion: the planned motion passes near a singular pose
            or needs more torque than the limits allow (found before the run).
    """
    s = scenario
    check_before_run(s)
    built = build_diagram(s, meshcat=meshcat, endpoint=endpoint)
    simulator = make_simulator(built, s)
    context = simulator.get_mutable_context()
    if s.sensors.noise > 0:
        # The noise sources draw from a generator seeded by the scenario (reproducible).
        from pydrake.common import RandomGenerator

        built.diagram.SetRandomContext(context, RandomGenerator(s.seed))
    set_initial_state(built, context, s)
    visualizer = built.visualizer
    if visualizer is not None:
        visualizer.StartRecording(False)
    simulator.Initialize()
    start = time.perf_counter()
    # Errors raised inside a Calc method (ClosureError, AssumptionViolation,
    # SingularJacobianError, ...) reach here with their own type through pybind.
    try:
        if s.payload.step_time is not None:
            simulator.AdvanceTo(s.payload.step_time)
            set_payload_mass(built, context, built.plant_model.payload_mass * (1.0 + s.payload.step))
        simulator.AdvanceTo(s.duration)
    except RuntimeError as exc:
        if "smaller than minimum allowed" not in str(exc):
            raise
        raise SimulationDiverged(
            f"the {s.plant.kind} plant's integration diverged at t = {context.get_time():.4g} s "
            "(the error-controlled step fell below Drake's minimum)"
        ) from exc
    wall = time.perf_counter() - start
    if visualizer is not None:
        visualizer.StopRecording()
        visualizer.PublishRecording()
    log = collect_log(built, context)
    metrics = compute_metrics(log, wall_time=wall)
    if s.payload_within_declared_set is not None:
        metrics["payload_within_declared_set"] = s.payload_within_declared_set
    rows = None
    if built.endpoint is not None:
        from mami_drake.endpoint_metrics import endpoint_metrics, endpoint_rows

        rows = endpoint_rows(log, s, built.controller_system.stage)
        metrics["endpoint"] = endpoint_metrics(rows, s)
    # The run's scenario as it ran: the integrator the realistic plant takes is written in it.
    ran = s.replace(simulator=_simulator_fields(simulator_config_for(built, s), s.simulator))
    stage = built.controller_system.stage if built.controller_system is not None else None
    return SimulationResult(ran, log, metrics, wall, built if keep_diagram else None, stage, rows)


def _simulator_fields(applied, own):
    """``own`` with the scheme and accuracy that the run applied (the rest, e.g. the step limit
    before its cap at the control period, as the scenario has it)."""
    import copy

    out = copy.deepcopy(own)
    out.integration_scheme = applied.integration_scheme
    out.accuracy = applied.accuracy
    return out


