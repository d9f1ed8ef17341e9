"""Scripted simulations: a scenario in, a diagram built, run, logged and measured.

The diagram (see :func:`build_diagram`)::

    PaperTrajectory --desired--> MamiController --actuation--> plant (SAP MultibodyPlant
                                    ^                           or ReducedPlant, behind a
                                    +-----------state-----------  zero-order hold if sampled)

    three loggers, one sample per control period: desired, the plant state, and the
    controller's ``diagnostics`` output (every logged controller quantity in one vector)

The controller's model has the nominal plate (30 kg); the plant's plate is off by
``payload_error`` (the paper's 20 %). Runs are deterministic: the same scenario gives
identical logs.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass, field

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput

from .controllers import (
    CONTROLLER_NAMES,
    MamiController,
    RobustSettings,
    diagnostics_slices,
    make_controller,
)
from .dynamics import MamiModel
from .kinematics import ClosureError, ClosureSolution
from .model import AddMamiPlant
from .parameters import FeedbackGains, ModelParameters, TaskGains
from .trajectories import (
    PaperTrajectory,
    TrajectoryParameters,
    check_workspace,
    inverse_closure,
)

__all__ = ["Scenario", "SimulationResult", "build_diagram", "simulate", "compute_metrics", "LOG_FIELDS"]

PLANTS = ("sap", "exact")

LOG_FIELDS = (
    "t",
    "phi",
    "phidot",
    "q",
    "u",
    "u_d",
    "u_hat",
    "e",
    "e_bar",
    "eps",
    "eps_dot",
    "torque",
    "torque_robust",
    "V",
    "alpha",
    "beta",
    "gamma",
    "delta",
    "z_norm",
)
"""Named arrays of a run's log (``log.npz``); each has one row per sample time ``t``."""


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a run (loadable from YAML, see :mod:`mami_drake.scenario`)."""

    controller: str = "robust"
    """One of CONTROLLER_NAMES."""
    robust_form: str = "weighted"
    """"weighted" (paper-notes 3.9) or "paper" (Eqs. 88-91)."""
    bounds: str = "oracle"
    """"oracle" or "interval" (RobustSettings)."""
    relative_mass_uncertainty: float = 0.2
    """r of the interval set: |m - m~| <= r m~ (section 3.4: 20 %)."""
    q_scale: float = 2e4
    """Scale s of Q (Eq. 113). 2e4: the largest scale at which, at 1 kHz and +-20 %
    payload error, ||z|| never saturates (no chattering); see the README's trade-off."""
    lambdas: tuple[float, ...] = (10.0, 10.0, 10.0, 5.0, 5.0, 5.0)
    """Eqs. 115-116."""
    payload_error: float = 0.2
    """Plant plate mass = nominal (1 + payload_error) (section 3.4: 20 %)."""
    nominal_plate_mass: float = 30.0
    """The controller's plate mass m~ [kg] (section 3.4)."""
    amplitude: float = 0.15
    frequency: float = 0.5
    duration: float = 2.0
    """Simulated time [s]; the planned motion of Eqs. 117-119 lasts this long too."""
    time_step: float = 1e-3
    """SAP plant period = control period [s] (exact plant: the controller's sample period)."""
    plant: str = "sap"
    """"sap" (the SDF MultibodyPlant) or "exact" (reduced dynamics, error-controlled)."""
    controller_sampling: str = "sampled"
    """Exact plant only: "sampled" (zero-order hold at time_step) or "continuous"."""
    integrator_accuracy: float = 1e-8
    """Exact plant only: the error-controlled integrator's target accuracy."""
    initial_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Plate pose offset (dx [m], dy [m], dtheta [rad]) at t = 0, small joints at nominal."""
    seed: int = 0
    """Seed of any random choice of the run (Monte Carlo draws use it)."""

    def __post_init__(self):
        if self.controller not in CONTROLLER_NAMES:
            raise ValueError(
                f"unknown controller {self.controller!r}; choose from {', '.join(CONTROLLER_NAMES)}"
            )
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {PLANTS}, got {self.plant!r}")
        if self.controller_sampling not in ("sampled", "continuous"):
            raise ValueError(
                f"controller_sampling must be 'sampled' or 'continuous', got {self.controller_sampling!r}"
            )
        for name in ("time_step", "duration", "nominal_plate_mass", "q_scale", "integrator_accuracy"):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a positive finite number, got {v!r}")
        if not (isinstance(self.payload_error, (int, float)) and math.isfinite(self.payload_error)):
            raise ValueError(f"payload_error must be a finite number, got {self.payload_error!r}")
        if self.nominal_plate_mass * (1.0 + self.payload_error) <= 0:
            raise ValueError(
                f"payload_error {self.payload_error!r} makes the plant's plate mass non-positive "
                f"({self.nominal_plate_mass * (1 + self.payload_error):.4g} kg)"
            )
        if self.time_step > self.duration:
            raise ValueError(f"time_step {self.time_step} is longer than the duration {self.duration}")
        offset = np.asarray(self.initial_offset, dtype=float)
        if offset.shape != (3,) or not np.all(np.isfinite(offset)):
            raise ValueError(
                f"initial_offset must be 3 finite numbers (dx, dy, dtheta), got {self.initial_offset!r}"
            )
        RobustSettings(self.robust_form, self.bounds, self.relative_mass_uncertainty)
        FeedbackGains(tuple(self.lambdas), self.q_scale)
        TrajectoryParameters(self.amplitude, self.frequency, self.duration)

    def replace(self, **changes) -> Scenario:
        return dataclasses.replace(self, **changes)

    @property
    def gains(self) -> FeedbackGains:
        return FeedbackGains(tuple(self.lambdas), self.q_scale)

    @property
    def robust_settings(self) -> RobustSettings:
        return RobustSettings(self.robust_form, self.bounds, self.relative_mass_uncertainty)

    @property
    def trajectory(self) -> TrajectoryParameters:
        return TrajectoryParameters(self.amplitude, self.frequency, self.duration)

    @property
    def task_gains(self) -> TaskGains:
        lam = tuple(self.lambdas)
        return TaskGains(lambda_e=lam[0], lambda_virtual=lam[3])


@dataclass
class BuiltDiagram:
    diagram: object
    plant: object
    controller: MamiController
    trajectory: PaperTrajectory
    loggers: dict
    controller_model: MamiModel
    plant_model: MamiModel
    mami: object = None
    exact_plant: object = None
    extras: dict = field(default_factory=dict)


def build_diagram(scenario: Scenario, *, meshcat=None) -> BuiltDiagram:
    """The simulation diagram of a scenario (plant, controller, trajectory, loggers)."""
    s = scenario
    builder = DiagramBuilder()
    nominal = ModelParameters(time_step=s.time_step, plate_mass=s.nominal_plate_mass)
    true_params = nominal.replace(payload_error=s.payload_error)
    controller_model = MamiModel(nominal)
    plant_model = MamiModel(true_params)
    traj = builder.AddSystem(PaperTrajectory(s.trajectory))
    traj.set_name("paper_trajectory")
    controller = builder.AddSystem(
        make_controller(
            s.controller,
            model=controller_model,
            gains=s.gains,
            task_gains=s.task_gains,
            robust=s.robust_settings,
            true_model=plant_model,
        )
    )
    mami = None
    exact = None
    if s.plant == "sap":
        mami = AddMamiPlant(builder, true_params)
        plant = mami.plant
        state_port = plant.get_state_output_port()
        actuation_port = plant.get_actuation_input_port()
        if meshcat is not None:
            from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams

            vis_params = MeshcatVisualizerParams()
            vis_params.publish_period = max(s.time_step, 1.0 / 60.0)
            visualizer = MeshcatVisualizer.AddToBuilder(builder, mami.scene_graph, meshcat, vis_params)
    else:
        from .exact_plant import ReducedPlant

        # The run's initial configuration is the plant's default state, so Drake's
        # RandomSimulation (which resets contexts to defaults) starts there too.
        exact = builder.AddSystem(ReducedPlant(plant_model, default_phi=initial_phi(s, controller_model)))
        exact.set_name("exact_plant")
        plant = exact
        state_port = exact.GetOutputPort("state")
        actuation_port = exact.GetInputPort("actuation")
        if meshcat is not None:
            # Draw the exact plant: its q through a query-only plant's geometry.
            from pydrake.geometry import MeshcatVisualizer, MeshcatVisualizerParams, SceneGraph
            from pydrake.systems.rendering import MultibodyPositionToGeometryPose

            from .model import MakeMamiGeometryPlant

            scene_graph = builder.AddSystem(SceneGraph())
            geometry_plant = MakeMamiGeometryPlant(scene_graph, true_params)
            to_pose = builder.AddSystem(
                MultibodyPositionToGeometryPose(geometry_plant, input_multibody_state=True)
            )
            builder.Connect(state_port, to_pose.get_input_port())
            builder.Connect(
                to_pose.get_output_port(), scene_graph.get_source_pose_port(geometry_plant.get_source_id())
            )
            vis_params = MeshcatVisualizerParams()
            vis_params.publish_period = max(s.time_step, 1.0 / 60.0)
            visualizer = MeshcatVisualizer.AddToBuilder(builder, scene_graph, meshcat, vis_params)
    builder.Connect(traj.desired_output, controller.desired_input)
    builder.Connect(state_port, controller.state_input)
    if s.plant == "exact" and s.controller_sampling == "sampled":
        from pydrake.systems.primitives import ZeroOrderHold

        zoh = builder.AddSystem(ZeroOrderHold(s.time_step, 6))
        zoh.set_name("control_sample_and_hold")
        builder.Connect(controller.actuation_output, zoh.get_input_port())
        builder.Connect(zoh.get_output_port(), actuation_port)
    else:
        builder.Connect(controller.actuation_output, actuation_port)
    period = s.time_step
    loggers = {
        "desired": LogVectorOutput(traj.desired_output, builder, period),
        "state": LogVectorOutput(state_port, builder, period),
    }
    loggers["diagnostics"] = LogVectorOutput(controller.diagnostics_output, builder, period)
    for name, logger in loggers.items():
        logger.set_name(f"log_{name}")
    diagram = builder.Build()
    diagram.set_name("mami_simulation")
    built = BuiltDiagram(
        diagram, plant, controller, traj, loggers, controller_model, plant_model, mami, exact
    )
    if meshcat is not None:
        built.extras["visualizer"] = visualizer
        if s.plant == "exact":
            # MultibodyPositionToGeometryPose holds only a reference to it.
            built.extras["geometry_plant"] = geometry_plant
    return built


@dataclass
class SimulationResult:
    scenario: Scenario
    log: dict
    metrics: dict
    wall_time: float
    built: BuiltDiagram | None = None


def initial_closure(scenario: Scenario, model: MamiModel) -> ClosureSolution:
    """The assembled configuration at t = 0: the plate at home plus the initial offset,
    small joints at nominal, at rest (closed form, :func:`inverse_closure`)."""
    u0 = model.kinematics.home_pose + np.asarray(scenario.initial_offset, dtype=float)
    try:
        return inverse_closure(model.kinematics, u0)
    except ClosureError as exc:
        where = f"the initial offset {tuple(scenario.initial_offset)} is outside the workspace: "
        raise exc.prefixed(where) from exc


def initial_phi(scenario: Scenario, model: MamiModel) -> np.ndarray:
    """The actuated angles at t = 0 (see :func:`initial_closure`)."""
    return initial_closure(scenario, model).phi


def simulate(scenario: Scenario, *, meshcat=None, keep_diagram: bool = False) -> SimulationResult:
    """Runs a scenario; returns its log (LOG_FIELDS), metrics and wall time.

    Raises:
        ClosureError: the trajectory leaves the workspace (found before the run) or a
            loop cannot close during it (the message names the time and the leg).
    """
    s = scenario
    built = build_diagram(s, meshcat=meshcat)
    kin = built.controller_model.kinematics
    check_workspace(kin, s.trajectory)
    sol0 = initial_closure(s, built.controller_model)
    simulator = Simulator(built.diagram)
    context = simulator.get_mutable_context()
    if s.plant == "sap":
        plant_context = built.plant.GetMyMutableContextFromRoot(context)
        built.plant.SetPositions(plant_context, sol0.q)
        built.plant.SetVelocities(plant_context, np.zeros(built.plant.num_velocities()))
    else:
        exact_context = built.exact_plant.GetMyMutableContextFromRoot(context)
        built.exact_plant.SetPhiState(exact_context, sol0.phi, np.zeros(6))
        integrator = simulator.get_mutable_integrator()
        integrator.set_target_accuracy(s.integrator_accuracy)
        integrator.set_maximum_step_size(s.time_step)
    visualizer = built.extras.get("visualizer")
    if visualizer is not None:
        visualizer.StartRecording(False)
    simulator.Initialize()
    start = time.perf_counter()
    # Errors raised inside a Calc method (ClosureError, AssumptionViolation,
    # SingularJacobianError, ...) reach here with their own type through pybind.
    simulator.AdvanceTo(s.duration)
    wall = time.perf_counter() - start
    if visualizer is not None:
        visualizer.StopRecording()
        visualizer.PublishRecording()
    log = collect_log(built, context)
    metrics = compute_metrics(log, wall_time=wall)
    return SimulationResult(s, log, metrics, wall, built if keep_diagram else None)


def collect_log(built: BuiltDiagram, context) -> dict:
    """The named arrays of a finished run (LOG_FIELDS), one row per logged sample."""
    logs = {k: lg.FindLog(context) for k, lg in built.loggers.items()}
    t = logs["state"].sample_times()
    n = len(t)

    def data(name):
        d = logs[name].data().T
        return d[:n]

    kin = built.controller_model.kinematics
    state = data("state")
    nq = kin.num_positions
    q = state[:, :nq]
    v = state[:, nq:]
    phi = np.array([kin.phi_from_positions(qq) for qq in q])
    phidot = np.array([kin.phidot_from_velocities(vv) for vv in v])
    desired = data("desired")
    diag = data("diagnostics")
    sl = diagnostics_slices()
    log = {"t": t, "phi": phi, "phidot": phidot, "q": q, "u_d": desired[:, :3]}
    for name in ("u", "u_hat", "eps", "eps_dot", "torque", "torque_robust"):
        log[name] = diag[:, sl[name]]
    log["e"] = log["eps"][:, 0:3]
    log["e_bar"] = log["eps"][:, 3:6]
    for name in ("V", "alpha", "beta", "gamma", "delta", "z_norm"):
        log[name] = diag[:, sl[name]][:, 0]
    return {k: log[k] for k in LOG_FIELDS}


def compute_metrics(log: dict, *, wall_time: float | None = None) -> dict:
    """Peak and RMS error per task axis, small-joint excursion, torque figures."""
    e = log["e"]
    torque = log["torque"]
    tn = np.linalg.norm(torque, axis=1)
    phi_s = log["phi"][:, 3:6]
    axes = ("x", "y", "theta")
    m = {}
    for i, a in enumerate(axes):
        m[f"peak_error_{a}"] = float(np.max(np.abs(e[:, i])))
        m[f"rms_error_{a}"] = float(np.sqrt(np.mean(e[:, i] ** 2)))
    m["peak_position_error"] = float(np.max(np.linalg.norm(e[:, :2], axis=1)))
    m["peak_small_joint_excursion"] = float(np.max(np.abs(phi_s)))
    m["peak_small_joint_excursion_per_joint"] = [float(v) for v in np.max(np.abs(phi_s), axis=0)]
    m["peak_torque_norm"] = float(np.max(tn))
    m["rms_torque_norm"] = float(np.sqrt(np.mean(tn**2)))
    m["torque_total_variation"] = float(np.sum(np.linalg.norm(np.diff(torque, axis=0), axis=1)))
    m["samples"] = int(len(log["t"]))
    if wall_time is not None:
        m["wall_time_s"] = float(wall_time)
    return m
