"""The scenario: :class:`Scenario`, everything that defines a run, in nested typed config groups.

A scenario is a tree of plain (mutable) config dataclasses, the way Drake's
``examples/hardware_sim`` and manipulation's station write theirs, with Drake's own
:class:`~pydrake.systems.analysis.SimulatorConfig` as its ``simulator``; a YAML file holds any
subset of it (docs/scenario.md)::

    mechanism: parallel
    plant: {kind: exact}
    motion: {duration: 1.0}
    control:
      law: !Robust {q_scale: 1.0e4, bounds: interval}
    simulator: {accuracy: 1.0e-8}

Each field is defined once, in its group below. Files are read with
``yaml_load_typed(schema=Scenario, data=..., defaults=...)``, which merges the file into the
defaults field by field. Since the loader fills objects in place, the configs cannot be
frozen: a scenario is validated at one place, :meth:`Scenario.validate`, which runs when a
scenario is constructed or loaded and again in :func:`mami_drake.run.check_before_run`, so an
object changed by hand after construction is checked before it runs.

A bad file gets a one-line :class:`ScenarioError` naming the file and the field by its full
path (``motion.duration``, ``control.law.q_scale``). The older flat form
(``payload_error: 0.2``, CHANGELOG.md) is refused with the nested path to write instead.
"""

from __future__ import annotations

import copy
import copyreg
import dataclasses
import functools
import math
import re
import typing
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.systems.analysis import GetIntegrationSchemes, SimulatorConfig

from mami_drake.control.endpoint_config import EndpointConfig
from mami_drake.control.laws import LAWS, ControllerSettings, Robust, law_settings_class
from mami_drake.control.sensors import Sensors
from mami_drake.mechanisms import PLANAR_TASK_DIM, load_mechanism
from mami_drake.motions import (
    MOTION_KINDS,
    Circle,
    Contour,
    Line,
    MotionError,
    PointToPoint,
    Raster,
    Rectangle,
    Waypoints,
    make_motion,
)
from mami_drake.trajectories import TrajectoryParameters  # noqa: F401 (the paper plan's type, re-exported)

__all__ = [
    "Scenario",
    "PlantConfig",
    "PlantDeviationConfig",
    "EndpointConfig",
    "MotionConfig",
    "PayloadConfig",
    "LimitsConfig",
    "ControlConfig",
    "ScenarioError",
    "default_simulator_config",
    "load_scenario",
    "scenario_from_text",
    "dump_scenario",
    "paper_scenario_path",
    "FLAT_FIELDS",
]

PLANTS = ("sap", "exact")
SAMPLINGS = ("sampled", "continuous")
CONTROLLER_BACKENDS = ("compiled", "python", "reference")
MAX_DURATION = 600.0
"""The longest run accepted [s]: at 1 kHz its log holds 600 000 samples (about 0.3 GB for the
parallel mechanism's robust law); a longer one is refused up front, not by a MemoryError."""
MAX_DEVIATION = 100.0
"""The largest factor (1 over the smallest stiffness factor) of ``plant.deviation``: a plant two
orders of magnitude off its datasheet is another machine, not an uncertain one."""
MAX_SEED = 2**32 - 1
"""The largest seed: Drake's RandomGenerator takes a 32-bit seed."""
MAX_ENCODER_COUNTS = 2**53
"""The finest encoder accepted: beyond 2**53 counts per revolution one count (2 pi / counts) is
below the spacing of doubles near 1 rad, so the quantization would do nothing."""


class ScenarioError(ValueError):
    """A scenario file is missing, malformed, or has a bad field."""


# ----------------------------------------------------------------------------- the groups


@dataclass
class PlantDeviationConfig:
    """How the simulated plant's actuation differs from its file: a plant the controller was not
    tuned to (the controller's nominal stays the file: ``endpoint.compensation.actuation``)."""

    stiffness: float = 1.0
    """Every compliance this many times stiffer (slopes and limit torques: the same breakpoints)."""
    friction: float = 1.0
    """Every friction torque (Coulomb, static, viscous) this many times larger."""
    transmission_error: float = 1.0
    """Every transmission-error amplitude this many times larger."""
    transmission_error_phase: float = 0.0
    """[rad] added to the phase of every transmission-error harmonic (an unknown phase)."""

    @property
    def active(self) -> bool:
        return (self.stiffness, self.friction, self.transmission_error, self.transmission_error_phase) != (
            1.0, 1.0, 1.0, 0.0)


@dataclass
class PlantConfig:
    """The simulated plant."""

    kind: str = "sap"
    """"sap" (the model's discrete MultibodyPlant, SAP loop closures) or "exact" (the reduced
    dynamics of Eq. 1, integrated by ``simulator``)."""
    time_step: float = 1e-3
    """The SAP plant's period [s] (the exact plant has none: it is integrated)."""
    actuation: str | None = None
    """Each joint's motor, gear and drive (:mod:`mami_drake.plants.transmission`): the path of a
    YAML file with an ``actuation:`` section (e.g. the shipped
    ``models/macro_strain_wave_32.actuation.yaml``), "ideal" (the paper's ideal actuators), or
    None: the mechanism description's own ``actuation:`` section, ideal where it has none."""
    deviation: PlantDeviationConfig = field(default_factory=PlantDeviationConfig)
    """The plant's actuation off its file (stiffness, friction, transmission error; default: none)."""
    welded: str | None = None
    """A joint group welded at its initial angles in the exact plant: "micro" (the macro robot
    alone, a 3-DOF robot with 3 actuators; a mechanical lock, not a servo) or "macro"; None: none."""


@dataclass
class MotionConfig:
    """The planned motion u_d = u_0 + A d (1 - cos 2 pi f t) (Eqs. 117-119) and the start."""

    amplitude: float = 0.15
    """A of Eqs. 117-118 [m]."""
    frequency: float = 0.5
    """f of Eqs. 117-118 [Hz] (at most half the control rate, 1 / (2 control.period))."""
    path_direction: list[float] = field(default_factory=lambda: [1.0, 1.0, 0.0])
    """d (dx, dy per metre of A, dtheta [rad] per metre of A): the paper's (1, 1, 0) (Eqs.
    117-119); (0, 1, 0) moves the plate along y, toward the pose where leg 1 stretches straight
    (a singular pose of G_l; docs/simulation.md, hard cases)."""
    duration: float = 2.0
    """Simulated time [s]; the planned motion lasts this long too (section 3.4: 2 s)."""
    initial_offset: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    """End-effector pose offset (dx [m], dy [m], dtheta [rad]) at t = 0, small joints at nominal."""


MotionSettings = typing.Union[MotionConfig, Waypoints, PointToPoint, Line, Circle, Rectangle, Raster, Contour]  # noqa: UP007
"""The tagged union of the planned-motion kinds (YAML ``motion: !Circle {...}``; untagged: the
paper's MotionConfig, the union's first member; :mod:`mami_drake.motions`, docs/motions.md)."""


@dataclass
class PayloadConfig:
    """The payload: the controller's nominal mass, the plant's error about it, a step mid-run."""

    error: float = 0.2
    """The plant's payload mass = nominal (1 + error) (section 3.4: 20 %)."""
    nominal_mass: float | None = None
    """The controller's payload mass m~ [kg]; None: the model file's (the parallel SDF: 30 kg)."""
    step_time: float | None = None
    """When the plant's payload changes in one step [s] (a payload picked up or dropped), on
    either plant (a parameter of the plant's Context); None: never."""
    step: float = 0.0
    """The step's relative size: the plant's payload mass becomes (1 + this) times what it was
    (+0.2: a payload of a fifth of the plate's mass picked up; -0.2: dropped)."""


@dataclass
class LimitsConfig:
    """The actuators' torque limits, a saturation at the plant's input."""

    torque_macro: float | None = None
    """Largest |torque| of each macro joint's actuator [N m]; None: the mechanism's default
    (the parallel mechanism: 250 N m, argued in ParallelMechanism.default_torque_limits; a
    model file: each joint's own effort limit, the mechanism's ``effort_limits``); .inf: none."""
    torque_micro: float | None = None
    """The same for each micro joint (the parallel mechanism: 8 N m)."""


@dataclass
class ControlConfig:
    """The controller: its law and how it is sampled and run."""

    law: ControllerSettings = field(default_factory=Robust)
    """The law and its settings, one member of the tagged union of the registered laws
    (YAML: ``law: !Robust {bounds: interval}``; untagged: Robust, the union's first member).
    In Python a law's name (``"adaptive"``) means its default settings."""
    period: float = 1e-3
    """The controller's sample period [s] (1 kHz): the law is evaluated once per period and
    its torque held (a zero-order hold) until the next. On SAP it must be a whole number of
    plant steps; equal to plant.time_step, the controller is evaluated at every plant step
    with no hold."""
    sampling: str = "sampled"
    """Exact plant only: "sampled" (zero-order hold at ``period``) or "continuous"."""
    hold_compensation: bool | None = None
    """Evaluate the law at the state predicted for the middle of each hold (a sampled
    controller only; docs/hold_compensation.md). None: the law's default (on for the
    adaptive law, off for the others)."""
    desired_motion: str = "internal"
    """Where the controller's desired motion comes from (:func:`~mami_drake.controller.make_controller`):
    "internal" (the scenario's planned ``motion``, a source inside the controller) or "input"
    (its ``desired`` input, e.g. a lab's own planner)."""
    backend: str = "compiled"
    """How the controller runs: "compiled" (one compiled kernel call per control period,
    in :class:`~mami_drake.control.sampled.SampledMamiController`, with the trajectory in
    C++ systems; the Python law where no kernel exists), "python" (the same wiring with the
    Python law) or "reference" (the reference wiring: the feedthrough
    :class:`~mami_drake.control.system.MamiController`, zero-order holds and the Python
    trajectory source). The exact plant with a continuous controller always runs the last."""


def default_simulator_config() -> SimulatorConfig:
    """The project's integrator: Drake's error-controlled Runge-Kutta 3 at accuracy 1e-8 (far
    below the micron errors it judges), steps of at most 1 ms (the default control period)."""
    return SimulatorConfig(integration_scheme="runge_kutta3", max_step_size=1e-3, accuracy=1e-8,
                           use_error_control=True)


_SIMULATOR_FIELDS = ("integration_scheme", "max_step_size", "accuracy", "use_error_control", "start_time",
                     "target_realtime_rate", "publish_every_time_step")


def _simulator_values(config: SimulatorConfig) -> tuple:
    return tuple(getattr(config, name) for name in _SIMULATOR_FIELDS)


def _simulator_from_values(values: tuple) -> SimulatorConfig:
    return SimulatorConfig(**dict(zip(_SIMULATOR_FIELDS, values, strict=True)))


# Drake's SimulatorConfig does not pickle; a scenario goes to Dask workers (and is deep-copied).
copyreg.pickle(SimulatorConfig, lambda c: (_simulator_from_values, (_simulator_values(c),)))


@dataclass(eq=False)
class Scenario:
    """Everything that defines a run (loadable from YAML, see :mod:`mami_drake.scenario`).

    Groups may be given as mappings of their fields (``Scenario(plant={"kind": "exact"})``);
    :meth:`replace` returns a changed copy, :meth:`with_law` one with another law.
    """

    mechanism: str = "parallel"
    """A built-in mechanism ("parallel", "parallel-drake", "serial", "industrial") or a description path."""
    plant: PlantConfig = field(default_factory=PlantConfig)
    """The simulated plant (SAP or exact), its step and its actuation."""
    motion: MotionSettings = field(default_factory=MotionConfig)
    """The desired motion, its duration and the start: the paper's (Eqs. 117-119, untagged) or
    one of the kinds of :mod:`mami_drake.motions` (``!Circle``, ``!Line``, ...)."""
    payload: PayloadConfig = field(default_factory=PayloadConfig)
    """The payload error and an optional payload step."""
    limits: LimitsConfig = field(default_factory=LimitsConfig)
    """The actuators' torque limits."""
    control: ControlConfig = field(default_factory=ControlConfig)
    """The law, its sample period, sampling, hold compensation and backend."""
    sensors: Sensors = field(default_factory=Sensors)
    """The encoders the controller reads (quantization, noise, the velocity estimate); the
    defaults: the plant's own state (:mod:`mami_drake.control.sensors`)."""
    endpoint: EndpointConfig = field(default_factory=EndpointConfig)
    """The end-point sensor, the end-point loops on it (the 10 kHz micro loop, the centring loop)
    and the macro compensation (:mod:`mami_drake.control.endpoint_config`); default: none."""
    simulator: SimulatorConfig = field(default_factory=default_simulator_config)
    """Drake's simulator config, applied with ``ApplySimulatorConfig`` to every run (on the
    exact plant it is the integrator; ``max_step_size`` is capped at ``control.period``)."""
    seed: int = 0
    """Seed of any random choice of the run (encoder noise, Monte Carlo draws)."""

    def __post_init__(self):
        hints = _hints(Scenario)
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, Mapping) and dataclasses.is_dataclass(hints[f.name]):
                setattr(self, f.name, _group_from_mapping(hints[f.name], value, f.name))
            elif isinstance(value, Mapping) and f.name == "motion":  # untagged: the paper's motion
                setattr(self, f.name, _group_from_mapping(MotionConfig, value, f.name))
        if isinstance(self.control, ControlConfig) and isinstance(self.control.law, str):
            self.control.law = law_settings_class(self.control.law)()
        self.validate()

    # ------------------------------------------------------------------- validation

    def validate(self) -> Scenario:
        """Checks every field, and the fields against each other (the one place a scenario is
        validated; the nested settings' own checks run here too). Returns the scenario.

        Raises:
            ValueError: naming the field by its full path (``motion.duration``).
        """
        for name, cls in _hints(Scenario).items():
            value = getattr(self, name)
            if dataclasses.is_dataclass(cls) and not isinstance(value, cls):
                raise ValueError(f"{name} must be {cls.__name__} (or a mapping of its fields), got {value!r}")
        if not isinstance(self.simulator, SimulatorConfig):
            raise ValueError(f"simulator must be Drake's SimulatorConfig, got {self.simulator!r}")
        if not isinstance(self.motion, (MotionConfig, *MOTION_KINDS)):
            kinds = ", ".join(c.__name__ for c in (MotionConfig, *MOTION_KINDS))
            raise ValueError(f"motion must be one of {kinds} (or a mapping of MotionConfig's fields), got "
                             f"{self.motion!r}")
        _check_mechanism(self.mechanism)
        _check_motion(self.motion)
        _check_plant(self.plant)
        _check_control(self.control)
        _check_payload(self.payload, self.duration)
        _check_limits(self.limits)
        _revalidate(self.sensors)
        self.endpoint.check(control_period=self.control.period)
        _check_simulator(self.simulator)
        p, c = self.plant, self.control
        for name, value in (("plant.time_step", p.time_step), ("control.period", c.period)):
            if value > self.duration:
                raise ValueError(f"{name} {value} is longer than the duration {self.duration}")
        if p.kind == "sap":
            ratio = c.period / p.time_step
            if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9 * ratio:
                raise ValueError(
                    f"control.period {c.period} must be a whole number of SAP plant steps "
                    f"(plant.time_step {p.time_step})"
                )
        f = self.motion.frequency if isinstance(self.motion, MotionConfig) else 0.0
        if f > 0.5 / c.period:
            raise ValueError(
                f"motion.frequency {f:g} Hz is above half the control rate (1 / (2 control.period) = "
                f"{0.5 / c.period:g} Hz): the sampled controller cannot follow it"
            )
        if self.sensors.active and not self.sampled_wiring:
            raise ValueError(
                "encoder models need the sampled controller (control.backend compiled or python, and a "
                "sampled controller on the exact plant)"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= MAX_SEED:
            seed = f"{self.seed:.3g}" if isinstance(self.seed, int) and abs(self.seed) > MAX_SEED else repr(self.seed)
            raise ValueError(f"seed must be an integer in [0, 2**32 - 1] (Drake's 32-bit seed), got {seed}")
        if self.endpoint.active and not self.sampled_wiring:
            raise ValueError(
                "endpoint.sensor needs the sampled controller (control.backend compiled or python, and a sampled "
                "controller on the exact plant)"
            )
        if p.welded is not None and p.kind != "exact":
            raise ValueError(f"plant.welded {p.welded!r} welds joints of the exact plant only (plant.kind {p.kind!r})")
        self._check_gains()
        self._check_sensors()
        _ = self.trajectory  # validates amplitude, frequency and path_direction
        return self

    def _check_gains(self) -> None:
        """The law's augmented-error gains (``feedback_gains``): 2 task_dim of them, each below
        the control rate 1 / control.period (a sampled loop cannot place a closed-loop
        eigenvalue -lambda faster than it samples)."""
        c = self.control.law
        rate = 1.0 / self.control.period
        lambdas = tuple(float(v) for v in c.feedback_gains(PLANAR_TASK_DIM).lambdas)
        # The fields the gains come from, to name them in the message.
        fields = "/".join(f"control.law.{f.name}" for f in dataclasses.fields(c) if f.name.startswith("lambda"))
        if len(lambdas) != 2 * PLANAR_TASK_DIM:
            raise ValueError(
                f"{fields} ({c.name}) give {len(lambdas)} augmented-error gains {lambdas!r}; the law needs "
                f"{2 * PLANAR_TASK_DIM} (one per component of the augmented error (e, e_bar))"
            )
        fastest = max(lambdas)
        if fastest >= rate:
            raise ValueError(
                f"{fields} ({c.name}): the gain {fastest:g} 1/s is not below the control rate "
                f"1 / control.period = {rate:g} 1/s (a sampled loop cannot place an eigenvalue that fast)"
            )

    def _check_sensors(self) -> None:
        """Bounds the encoders need beyond their own (:class:`Sensors`) checks."""
        s = self.sensors
        c = s.counts_per_revolution
        if c is not None and c > MAX_ENCODER_COUNTS:
            raise ValueError(
                f"sensors.counts_per_revolution {c:.3g} is above 2**53 (one count would be below a double's "
                "resolution of an angle; null: no quantization)"
            )
        if not s.noise < math.pi:
            raise ValueError(
                f"sensors.noise {s.noise:g} rad is not below pi (an encoder that noisy measures nothing)"
            )
        if s.filter_time > self.duration:
            raise ValueError(
                f"sensors.filter_time {s.filter_time:g} s is longer than the duration {self.duration:g} s "
                "(the filtered velocity would never settle)"
            )
        w = s.observer.bandwidth
        if w * self.control.period >= math.pi:
            raise ValueError(
                f"sensors.observer.bandwidth {w:g} rad/s is at or above the Nyquist rate pi / h = "
                f"{math.pi / self.control.period:.4g} rad/s of the {self.control.period:g} s control period"
            )

    # ------------------------------------------------------------------- changed copies

    def replace(self, **changes) -> Scenario:
        """A validated copy with ``changes``: a top-level field's new value, where a group may be
        given as a mapping of the fields it changes (``replace(motion={"duration": 0.5})``).
        ``control={"law": "name"}`` switches the law, keeping the settings the two laws share
        (see :meth:`with_law`)."""
        known = [f.name for f in dataclasses.fields(self)]
        new = copy.deepcopy(self)
        for name, value in changes.items():
            if name not in known:
                hint = f" (the flat form of the last release: write {FLAT_FIELDS[name]})" if name in FLAT_FIELDS else ""
                raise ValueError(f"{name!r} is not a Scenario field{hint}; the fields: {', '.join(known)}")
            current = getattr(new, name)
            if isinstance(value, Mapping) and (dataclasses.is_dataclass(current)
                                               or isinstance(current, SimulatorConfig)):
                value = _updated(current, value, name)
            setattr(new, name, copy.deepcopy(value))
        return new.validate()

    def with_law(self, law=None, **settings) -> Scenario:
        """A copy whose law is ``law`` (a name or settings; None: the current law) with
        ``settings`` changed. A law given by name keeps the settings it shares with the current
        one (e.g. lambdas, q_scale)."""
        current = self.control.law
        if law is None:
            law = current
        elif isinstance(law, str):
            cls = law_settings_class(law)
            names = {f.name for f in dataclasses.fields(cls)}
            law = cls(**{f.name: copy.deepcopy(getattr(current, f.name))
                         for f in dataclasses.fields(current) if f.name in names})
        if settings:
            names = {f.name for f in dataclasses.fields(law)}
            unknown = sorted(set(settings) - names)
            if unknown:
                raise ValueError(
                    f"{unknown} are not settings of the {law.name!r} controller (its settings: {sorted(names)})"
                )
            law = dataclasses.replace(law, **settings)
        return self.replace(control={"law": law})

    def to_dict(self) -> dict:
        """The scenario as JSON-ready data, every field written (None too), the law's settings
        with its name under ``law`` (a run's metrics.json, a study's journal)."""
        d = {}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, SimulatorConfig):
                value = dict(zip(_SIMULATOR_FIELDS, _simulator_values(value), strict=True))
            elif dataclasses.is_dataclass(value):
                value = dataclasses.asdict(value)
            d[f.name] = value
        d["control"]["law"] = {"law": self.control.law.name, **dataclasses.asdict(self.control.law)}
        if not isinstance(self.motion, MotionConfig):
            d["motion"] = {"kind": type(self.motion).__name__, **d["motion"]}
        return d

    def __eq__(self, other):
        if not isinstance(other, Scenario):
            return NotImplemented
        return all(
            (_simulator_values(a) == _simulator_values(b)) if isinstance(a, SimulatorConfig) else a == b
            for a, b in ((getattr(self, f.name), getattr(other, f.name)) for f in dataclasses.fields(self))
        )

    __hash__ = None

    # ------------------------------------------------------------------- derived

    @property
    def held(self) -> bool:
        """Whether a zero-order hold sits between controller and plant: a sampled controller
        on the exact plant, or one slower than the SAP plant's step."""
        if self.plant.kind == "exact":
            return self.control.sampling == "sampled"
        return abs(self.control.period - self.plant.time_step) > 1e-12 * self.control.period

    @property
    def sampled_wiring(self) -> bool:
        """Whether the run uses the one-call-per-period controller (every backend but
        "reference"; the exact plant's continuous controller is a feedthrough)."""
        if self.control.backend == "reference":
            return False
        return not (self.plant.kind == "exact" and self.control.sampling == "continuous")

    @property
    def compensates_hold(self) -> bool:
        """Whether the law is evaluated at the middle of each hold (there must be a hold)."""
        on = self.control.hold_compensation
        if on is None:
            on = bool(getattr(self.control.law, "hold_compensation_default", False))
        return on and self.held

    @property
    def payload_within_declared_set(self) -> bool | None:
        """Whether the true payload lies in the set the law declares (|payload.error| <= r for
        the robust law with interval bounds and the adaptive law); None for a law that declares
        none. Outside it, Theorem 1's bounds do not cover the plant: the run is an experiment,
        not a verification."""
        c = self.control.law
        declares = c.bounds == "interval" or c.estimates_payload
        if not declares:
            return None
        return abs(self.payload.error) <= c.relative_mass_uncertainty * (1.0 + 1e-12)

    def torque_limits(self, model) -> np.ndarray:
        """Each actuated joint's torque limit [N m] in phi's order (inf: unlimited): a group's
        limit that the scenario sets, else each joint's own (the model's ``effort_limits``)."""
        own = np.asarray(model.effort_limits, dtype=float)
        nm = model.n_macro
        macro, micro = own[:nm], own[nm:]
        if self.limits.torque_macro is not None:
            macro = np.full(nm, float(self.limits.torque_macro))
        if self.limits.torque_micro is not None:
            micro = np.full(model.n_micro, float(self.limits.torque_micro))
        return np.concatenate([macro, micro])

    @property
    def simulator_config(self) -> SimulatorConfig:
        """The ``simulator`` config a run applies: its max_step_size capped at the control period
        (an integrator step must not cross a control sample)."""
        config = copy.deepcopy(self.simulator)
        config.max_step_size = min(config.max_step_size, self.control.period)
        return config

    @property
    def gains(self):
        """The augmented-error gains of the run's law (its logged V and Theorem 1's check)."""
        return self.control.law.feedback_gains(PLANAR_TASK_DIM)

    @property
    def trajectory(self):
        """The planned motion (:func:`mami_drake.motions.make_motion`, the one factory every
        source, check and figure reads it from): :class:`TrajectoryParameters` for the paper's
        motion, a :class:`~mami_drake.motions.PlannedPath` for the other kinds."""
        return make_motion(self.motion)

    @property
    def duration(self) -> float:
        """The run's simulated time [s]: ``motion.duration``, or (a planned kind's None) the plan's
        own length, its last dwell included."""
        d = self.motion.duration
        return float(self.trajectory.duration) if d is None else d

    @property
    def initial_offset(self) -> list[float]:
        """The plate's pose at t = 0 off home (dx [m], dy [m], dtheta [rad]): the paper's
        ``motion.initial_offset`` as it is; for a planned kind the plan's start plus its
        ``initial_offset`` (which is the plate's offset from the plan's start)."""
        if isinstance(self.motion, MotionConfig):
            return self.motion.initial_offset
        return [float(a) + float(b) for a, b in zip(self.trajectory.start, self.motion.initial_offset, strict=True)]

    def models(self):
        """(controller's model, plant's model): the nominal and the true payload.

        A built-in mechanism's nominal model is loaded once per process and shared (a study's
        runs differ in the true payload only): a model keeps no state between evaluations,
        and every system gives each Context its own scratch."""
        from mami_drake.mechanisms import BUILTIN_MECHANISMS
        from mami_drake.mechanisms.base import MechanismError

        nominal_mass, error = self.payload.nominal_mass, self.payload.error
        try:
            if self.mechanism in BUILTIN_MECHANISMS:
                nominal = _builtin_mechanism(self.mechanism, nominal_mass)
            else:
                nominal = load_mechanism(self.mechanism, payload_mass=nominal_mass)
        except MechanismError as exc:
            if nominal_mass is None:
                raise
            first = str(exc).strip().splitlines()[0]
            raise MechanismError(
                f"payload.nominal_mass {nominal_mass:g} kg is refused by the model: {first}"
            ) from exc
        mass = nominal.payload_mass * (1.0 + error)
        try:
            true = nominal.with_payload_mass(mass)
        except MechanismError as exc:
            first = str(exc).strip().splitlines()[0]
            raise MechanismError(
                f"payload.error {error:g} makes the plant's payload mass {mass:g} kg, which the "
                f"model refuses: {first}"
            ) from exc
        return nominal, true


@functools.lru_cache(maxsize=16)
def _builtin_mechanism(name: str, payload_mass: float | None):
    return load_mechanism(name, payload_mass=payload_mass)


# ----------------------------------------------------------------------------- the checks


def _hints(cls) -> dict:
    return typing.get_type_hints(cls)


def _number(v) -> bool:
    return not isinstance(v, bool) and isinstance(v, (int, float))


def _positive(name: str, v) -> None:
    if not (_number(v) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")


def _one_of(name: str, v, choices) -> None:
    if v not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {v!r}")


def _revalidate(settings) -> None:
    """Runs a settings dataclass's own checks (``__post_init__``), nested settings first: a
    loaded or hand-changed object was filled field by field, without them."""
    for f in dataclasses.fields(settings):
        value = getattr(settings, f.name)
        if dataclasses.is_dataclass(value):
            _revalidate(value)
    check = getattr(settings, "__post_init__", None)
    if check is not None:
        check()


def _check_mechanism(m) -> None:
    from mami_drake.mechanisms import BUILTIN_MECHANISMS

    if not isinstance(m, str) or not (m in BUILTIN_MECHANISMS or m.lower().endswith((".yaml", ".yml"))):
        raise ValueError(
            f"mechanism must be one of {', '.join(BUILTIN_MECHANISMS)} or a description *.yaml, got {m!r}"
        )


def _check_plant(p: PlantConfig) -> None:
    _one_of("plant.kind", p.kind, PLANTS)
    _positive("plant.time_step", p.time_step)
    if p.welded is not None:
        _one_of("plant.welded", p.welded, ("micro", "macro"))
    d = p.deviation
    for name in ("stiffness", "friction", "transmission_error"):
        v = getattr(d, name)
        low = 1.0 / MAX_DEVIATION if name == "stiffness" else 0.0
        if not (_number(v) and low <= v <= MAX_DEVIATION):
            raise ValueError(f"plant.deviation.{name} must be a factor in [{low:g}, {MAX_DEVIATION:g}], got {v!r}")
    phase = d.transmission_error_phase
    if not (_number(phase) and abs(phase) <= 2 * math.pi):
        raise ValueError(f"plant.deviation.transmission_error_phase must be an angle in [-2 pi, 2 pi] [rad], "
                         f"got {phase!r}")
    if p.actuation is not None and not (isinstance(p.actuation, str) and p.actuation):
        raise ValueError(f"plant.actuation must be a file path, 'ideal' or null, got {p.actuation!r}")


def _check_motion(m) -> None:
    if not isinstance(m, MotionConfig):
        if m.duration is not None:
            _positive("motion.duration", m.duration)
        v = m.initial_offset
        ok = isinstance(v, (list, tuple)) and len(v) == PLANAR_TASK_DIM and all(_number(x) for x in v)
        if not ok or not np.all(np.isfinite(np.asarray(v, dtype=float))):
            raise ValueError(f"motion.initial_offset must be 3 finite numbers (dx, dy, dtheta), got {v!r}")
        try:
            plan = make_motion(m)
        except MotionError as exc:
            raise ValueError(f"{_first_line(exc)} (!{type(m).__name__})") from None
        duration = plan.duration if m.duration is None else m.duration
        if duration > MAX_DURATION:
            raise ValueError(
                f"motion.duration {duration:g} s is longer than the limit of {MAX_DURATION:g} s (a run keeps "
                "every sample of its log in memory; split a longer study into runs)"
            )
        return
    _positive("motion.duration", m.duration)
    if m.duration > MAX_DURATION:
        raise ValueError(
            f"motion.duration {m.duration:g} s is longer than the limit of {MAX_DURATION:g} s (a run keeps "
            "every sample of its log in memory; split a longer study into runs)"
        )
    _positive("motion.frequency", m.frequency)
    for name in ("path_direction", "initial_offset"):
        v = getattr(m, name)
        ok = isinstance(v, (list, tuple)) and len(v) == PLANAR_TASK_DIM and all(_number(x) for x in v)
        if not ok or not np.all(np.isfinite(np.asarray(v, dtype=float))):
            raise ValueError(f"motion.{name} must be 3 finite numbers (dx, dy, dtheta), got {v!r}")


def _check_payload(p: PayloadConfig, duration: float) -> None:
    if p.nominal_mass is not None:
        _positive("payload.nominal_mass", p.nominal_mass)
    if not (_number(p.error) and math.isfinite(p.error)):
        raise ValueError(f"payload.error must be a finite number, got {p.error!r}")
    if p.error <= -1.0:
        raise ValueError(f"payload.error {p.error!r} makes the plant's payload mass non-positive")
    st, step = p.step_time, p.step
    if not (_number(step) and math.isfinite(step) and step > -1.0):
        raise ValueError(f"payload.step must be a finite number > -1 (a relative change), got {step!r}")
    if st is not None:
        if not (_number(st) and math.isfinite(st)) or not 0.0 < st < duration:
            raise ValueError(f"payload.step_time must be inside the run (0, {duration:g}) s, got {st!r}")
    elif step != 0.0:
        raise ValueError("payload.step needs a payload.step_time")


def _check_limits(limits: LimitsConfig) -> None:
    for name in ("torque_macro", "torque_micro"):
        v = getattr(limits, name)
        if v is not None and not (_number(v) and v > 0):
            raise ValueError(f"limits.{name} must be a positive number of N m (.inf: unlimited) or null, got {v!r}")


def _check_control(c: ControlConfig) -> None:
    if not isinstance(c.law, tuple(LAWS.values())):
        raise ValueError(f"control.law must be the settings of one of the laws {', '.join(LAWS)}, got {c.law!r}")
    try:
        _revalidate(c.law)
    except ValueError as exc:  # the law's own message: named by the law's field it names
        text = str(exc).strip().splitlines()[0]
        named = [f.name for f in dataclasses.fields(c.law) if re.search(rf"\b{f.name}\b", text)]
        where = f"control.law.{named[0]}" if named else "control.law"
        raise ValueError(f"{where} (!{type(c.law).__name__}): {text}") from None
    _positive("control.period", c.period)
    _one_of("control.sampling", c.sampling, SAMPLINGS)
    if c.hold_compensation is not None and not isinstance(c.hold_compensation, bool):
        raise ValueError(f"control.hold_compensation must be true, false or null, got {c.hold_compensation!r}")
    _one_of("control.backend", c.backend, CONTROLLER_BACKENDS)
    _one_of("control.desired_motion", c.desired_motion, ("internal", "input"))


def _check_simulator(s: SimulatorConfig) -> None:
    schemes = GetIntegrationSchemes()
    if s.integration_scheme not in schemes:
        raise ValueError(
            f"simulator.integration_scheme must be one of Drake's integrators ({', '.join(schemes)}), "
            f"got {s.integration_scheme!r}"
        )
    _positive("simulator.accuracy", s.accuracy)
    _positive("simulator.max_step_size", s.max_step_size)
    if not (math.isfinite(s.target_realtime_rate) and s.target_realtime_rate >= 0):
        raise ValueError(f"simulator.target_realtime_rate must be >= 0 (0: as fast as possible), "
                         f"got {s.target_realtime_rate!r}")
    if s.start_time != 0.0:
        raise ValueError(f"simulator.start_time must be 0 (a run starts at t = 0), got {s.start_time!r}")


def _group_from_mapping(cls, values: Mapping, where: str):
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(str(k) for k in values if k not in known)
    if unknown:
        raise ValueError(f"{where} has unknown field(s) {unknown}; known fields: {known}")
    return _updated(cls(), values, where)  # a nested group given as a mapping: the fields it names


def _updated(group, values: Mapping, where: str):
    """A copy of a config group with the fields in ``values`` changed (``law`` by name: that
    law, keeping the settings it shares with the current one)."""
    known = _SIMULATOR_FIELDS if isinstance(group, SimulatorConfig) else [f.name for f in dataclasses.fields(group)]
    known = list(known)
    unknown = sorted(str(k) for k in values if k not in known)
    if unknown:
        raise ValueError(f"{where} has unknown field(s) {unknown}; known fields: {known}")
    values = dict(values)
    if isinstance(group, ControlConfig) and isinstance(values.get("law"), str):
        cls = law_settings_class(values["law"])
        names = {f.name for f in dataclasses.fields(cls)}
        values["law"] = cls(**{f.name: copy.deepcopy(getattr(group.law, f.name))
                               for f in dataclasses.fields(group.law) if f.name in names})
    new = copy.deepcopy(group)
    for name, value in values.items():
        current = getattr(new, name)
        if isinstance(value, Mapping) and dataclasses.is_dataclass(current):
            value = _updated(current, value, f"{where}.{name}")  # a nested group: the fields it names
        setattr(new, name, value)
    return new


# ----------------------------------------------------------------------------- YAML files

FLAT_FIELDS = {
    "controller": "control: {law: ...}",
    "payload_error": "payload: {error: ...}",
    "nominal_payload_mass": "payload: {nominal_mass: ...}",
    "payload_step_time": "payload: {step_time: ...}",
    "payload_step": "payload: {step: ...}",
    "amplitude": "motion: {amplitude: ...}",
    "frequency": "motion: {frequency: ...}",
    "path_direction": "motion: {path_direction: ...}",
    "duration": "motion: {duration: ...}",
    "initial_offset": "motion: {initial_offset: ...}",
    "time_step": "plant: {time_step: ...}",
    "actuation": "plant: {actuation: ...}",
    "control_period": "control: {period: ...}",
    "controller_sampling": "control: {sampling: ...}",
    "hold_compensation": "control: {hold_compensation: ...}",
    "controller_backend": "control: {backend: ...}",
    "torque_limit_macro": "limits: {torque_macro: ...}",
    "torque_limit_micro": "limits: {torque_micro: ...}",
}
"""The older flat fields -> where each lives now (for the refusal of the flat form;
``plant: sap`` became ``plant: {kind: sap}``)."""


def _resolve_field_types(cls) -> None:
    """Drake's YAML loader and dumper read each dataclass field's ``Field.type`` as it is, and
    this package's modules postpone annotations (``from __future__ import annotations``), so
    those are strings: they are replaced by the types they name, once, for every config class
    in the scenario's tree (the groups, the sensors, every registered law's settings)."""
    if not dataclasses.is_dataclass(cls) or cls in _RESOLVED:
        return
    _RESOLVED.add(cls)
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        f.type = hints[f.name]
        for tp in (f.type, *typing.get_args(f.type)):
            _resolve_field_types(tp)


_RESOLVED: set[type] = set()


def load_scenario(path: str | Path, *, defaults: Scenario | None = None) -> Scenario:
    """The Scenario in a YAML file, on top of ``defaults`` (default: ``Scenario()``).

    Raises:
        ScenarioError: the file is missing, is not YAML, has an unknown field, or a
            field has a bad value; the message names the file and the field.
    """
    path = Path(path)
    if not path.is_file():
        raise ScenarioError(f"scenario file not found: {path}")
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"cannot read scenario file {path}: {exc}") from None
    scenario = scenario_from_text(text, where=str(path), defaults=defaults, folder=path.parent)
    return _resolve_paths(scenario, path.parent)


def _resolve_paths(scenario: Scenario, folder: Path) -> Scenario:
    """A file path in a scenario file (``mechanism``, ``plant.actuation``,
    ``endpoint.compensation.actuation``) that names no file from the working folder but does
    from the scenario file's folder is read from there: a shipped scenario names its files
    relative to itself, as a mechanism description does."""
    def resolved(value):
        if not isinstance(value, str) or value == "ideal" or Path(value).is_absolute() or Path(value).is_file():
            return value
        candidate = folder / value
        return str(candidate.resolve()) if candidate.is_file() else value

    mechanism = scenario.mechanism
    if mechanism.lower().endswith((".yaml", ".yml")):
        scenario.mechanism = resolved(mechanism)
    scenario.plant.actuation = resolved(scenario.plant.actuation)
    if isinstance(scenario.motion, Contour):
        scenario.motion.file = resolved(scenario.motion.file)
    scenario.endpoint.compensation.actuation = resolved(scenario.endpoint.compensation.actuation)
    return scenario.validate()


def scenario_from_text(text: str, *, where: str = "<scenario>", defaults: Scenario | None = None,
                       folder: Path | None = None) -> Scenario:
    """The Scenario in YAML text (see :func:`load_scenario`): the fields the text sets, on top
    of ``defaults`` (default: ``Scenario()``), merged by ``yaml_load_typed(defaults=...)``: a
    group (``simulator: {accuracy: 1e-9}``) sets only the fields it names, a law of the same
    tag keeps the settings the text does not name, a list replaces the whole list."""
    defaults = Scenario() if defaults is None else defaults
    _resolve_field_types(Scenario)
    data = _parse(text, where)
    if data is None:  # an empty file (or only comments) changes nothing
        return copy.deepcopy(defaults)
    problem = _shape_problem(data, Scenario, ())
    if problem:
        raise ScenarioError(f"{where}: {problem}")
    try:
        scenario = yaml_load_typed(schema=Scenario, data=text, defaults=defaults)
    except Exception as exc:  # Drake's RuntimeError or a conversion's ValueError: name the field
        raise ScenarioError(f"{where}: {_loader_message(data, exc)}") from None
    if folder is not None and isinstance(scenario.motion, Contour):
        # A contour file named relative to the scenario file (read when the plan is validated).
        f = scenario.motion.file
        if isinstance(f, str) and f and not Path(f).is_absolute() and not Path(f).is_file():
            if (Path(folder) / f).is_file():
                scenario.motion.file = str((Path(folder) / f).resolve())
    try:
        return scenario.validate()
    except (ValueError, TypeError, OverflowError) as exc:
        raise ScenarioError(f"{where}: {_first_line(exc)}") from None


def dump_scenario(scenario: Scenario) -> str:
    """YAML text of a scenario, every field written (loadable by :func:`load_scenario`; the
    law's tag is written unless it is Robust, the union's first member, which Drake leaves
    untagged)."""
    _resolve_field_types(Scenario)
    return yaml_dump_typed(scenario)


def paper_scenario_path() -> Path:
    """The shipped scenario of the paper's simulation (section 3.4)."""
    from mami_drake.resources import models_dir

    return models_dir() / "scenarios" / "paper.yaml"


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _loader():
    """A PyYAML SafeLoader reading tags the way Drake's does (``!Robust {...}`` becomes the
    mapping with ``_tag: "!Robust"``) that refuses a mapping repeating a key (PyYAML and Drake
    would keep the last one silently)."""
    import yaml

    class Loader(yaml.SafeLoader):
        def construct_mapping(self, node, deep=False):
            if isinstance(node, yaml.MappingNode):
                keys = [self.construct_object(k, deep=True) for k, _ in node.value]
                repeated = sorted({str(k) for k in keys if keys.count(k) > 1})
                if repeated:
                    raise yaml.constructor.ConstructorError(
                        None, None, f"field(s) {repeated} given more than once", node.start_mark
                    )
            return super().construct_mapping(node, deep=deep)

    def tagged(loader, suffix, node):
        if isinstance(node, yaml.MappingNode):
            value = loader.construct_mapping(node, deep=True)
            value["_tag"] = "!" + suffix
            return value
        if isinstance(node, yaml.SequenceNode):
            return _Tagged("!" + suffix, loader.construct_sequence(node))
        return _Tagged("!" + suffix, loader.construct_scalar(node))

    Loader.add_multi_constructor("!", tagged)
    return Loader


@dataclass(frozen=True)
class _Tagged:
    """A tag on a scalar or a list (only a mapping may carry a law's tag)."""

    tag: str
    value: object


def _parse(text: str, where: str):
    """The YAML text as plain data, or a ScenarioError for bad YAML."""
    import yaml

    try:
        return yaml.load(text, Loader=_loader())  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        raise ScenarioError(f"{where}: not valid YAML: " + " ".join(lines[:3])) from None


def _law_tags() -> str:
    return ", ".join(f"!{cls.__name__}" for cls in LAWS.values())


def _shape_problem(data, cls, path: tuple) -> str | None:
    """What is wrong with the shape of ``data`` for the config class ``cls`` (before any value
    is converted), naming the field by its full path, or None: not a mapping, an unknown field
    (a field of the flat form: where it lives now), a group that is not a mapping, a law
    without a known tag, a list field that is not a list of scalars, a scalar field given a
    list or a mapping."""
    name = ".".join(path)
    if not isinstance(data, dict):
        if not path:
            return f"expected a mapping of scenario fields, got {type(data).__name__}"
        fields = ", ".join(_field_names(cls))
        return f"field '{name}' must be a mapping of {cls.__name__} fields ({fields}), got {_shown(data)}"
    known = _field_names(cls)
    unknown = sorted(str(k) for k in data if k not in known and k != "_tag")
    if not path:
        flat = [k for k in unknown if k in FLAT_FIELDS]
        flat += [k for k in ("plant",) if k in data and not isinstance(data[k], dict)]
        if flat:
            writes = "; ".join(f"'{k}' as {FLAT_FIELDS.get(k, 'plant: {kind: ...}')}" for k in flat)
            return (f"the flat scenario form of the previous release is no longer read (docs/scenario.md): "
                    f"write {writes}")
    if unknown:
        where = f"field '{name}' has " if path else ""
        return f"{where}unknown field(s) {unknown}; known fields: {known}"
    if "_tag" in data:  # a law's tag is taken off by _law_problem
        return f"field '{name}' takes no tag, got {data['_tag']}"
    hints = _hints(cls)
    for key, value in data.items():
        if key == "_tag":
            continue
        sub, tp = (*path, key), hints[key]
        sub_name = ".".join(sub)
        if cls is ControlConfig and key == "law":
            problem = _law_problem(value, sub)
        elif cls is Scenario and key == "motion":
            problem = _motion_problem(value, sub)
        elif tp is SimulatorConfig:
            problem = _simulator_problem(value, sub)
        elif dataclasses.is_dataclass(tp):
            problem = _shape_problem(value, tp, sub)
        elif typing.get_origin(tp) is list and typing.get_origin(typing.get_args(tp)[0]) is list:
            ok = isinstance(value, list) and all(
                isinstance(v, list) and not any(isinstance(x, (list, dict, _Tagged)) for x in v) for v in value)
            problem = None if ok else f"field '{sub_name}' must be a list of lists of numbers, got {_shown(value)}"
            if ok:
                (item,) = typing.get_args(typing.get_args(tp)[0])
                problem = next(filter(None, (_scalar_problem(x, item, sub_name) for v in value for x in v)), None)
        elif typing.get_origin(tp) is list:
            ok = isinstance(value, list) and not any(isinstance(v, (list, dict, _Tagged)) for v in value)
            problem = None if ok else f"field '{sub_name}' must be a list of numbers, got {_shown(value)}"
            if ok:
                (item,) = typing.get_args(tp)
                problem = next(filter(None, (_scalar_problem(v, item, sub_name) for v in value)), None)
        elif isinstance(value, (list, dict, _Tagged)):
            problem = f"field '{sub_name}' must be a single value, got {_shown(value)}"
        else:
            problem = _scalar_problem(value, tp, sub_name)
        if problem:
            return problem
    return None



def _law_problem(value, path: tuple) -> str | None:
    name = ".".join(path)
    if not isinstance(value, dict):
        if isinstance(value, str) and value in LAWS:
            return (f"field '{name}' must be a law's settings, written with its tag: "
                    f"{name.split('.')[-1]}: !{LAWS[value].__name__} {{}}")
        return f"field '{name}' must be a tagged mapping of a law's settings ({_law_tags()}), got {_shown(value)}"
    tag = value.get("_tag", f"!{Robust.__name__}")
    by_tag = {f"!{cls.__name__}": cls for cls in LAWS.values()}
    if tag not in by_tag:
        return f"field '{name}' has an unknown tag {tag}; choose from {_law_tags()}"
    law = by_tag[tag]
    mapping = {k: v for k, v in value.items() if k != "_tag"}
    problem = _shape_problem(mapping, law, path)
    return None if problem is None else f"{problem} ({tag})"


def _motion_tags() -> str:
    return ", ".join(f"!{cls.__name__}" for cls in MOTION_KINDS)


def _motion_problem(value, path: tuple) -> str | None:
    """The shape of ``motion``: an untagged mapping (the paper's MotionConfig) or a mapping tagged
    with a kind of :mod:`mami_drake.motions`."""
    name = ".".join(path)
    if not isinstance(value, dict):
        return (f"field '{name}' must be a mapping of MotionConfig's fields or a tagged motion "
                f"({_motion_tags()}), got {_shown(value)}")
    by_tag = {f"!{cls.__name__}": cls for cls in MOTION_KINDS}
    tag = value.get("_tag")
    if tag is None:
        return _shape_problem(value, MotionConfig, path)
    if tag not in by_tag:
        return f"field '{name}' has an unknown tag {tag}; choose from {_motion_tags()} (untagged: the paper's motion)"
    mapping = {k: v for k, v in value.items() if k != "_tag"}
    problem = _shape_problem(mapping, by_tag[tag], path)
    return None if problem is None else f"{problem} ({tag})"


def _simulator_problem(value, path: tuple) -> str | None:
    name = ".".join(path)
    if not isinstance(value, dict) or "_tag" in value:
        return f"field '{name}' must be a mapping of SimulatorConfig fields ({', '.join(_SIMULATOR_FIELDS)}), " \
               f"got {_shown(value)}"
    unknown = sorted(str(k) for k in value if k not in _SIMULATOR_FIELDS)
    if unknown:
        return f"field '{name}' has unknown field(s) {unknown}; known fields: {list(_SIMULATOR_FIELDS)}"
    types = {f.name: f.type for f in SimulatorConfig.__fields__}
    for key, v in value.items():
        if isinstance(v, (list, dict, _Tagged)):
            return f"field '{name}.{key}' must be a single value, got {_shown(v)}"
        problem = _scalar_problem(v, types[key], f"{name}.{key}")
        if problem:
            return problem
    return None


def _scalar_problem(value, tp, name: str) -> str | None:
    """Whether Drake's loader takes the YAML scalar ``value`` for a field of type ``tp`` (its
    rules: an int for a float, a whole float for an int, a number written as a string, the bools
    true and false; None for an optional field), else the message naming the field."""
    args = typing.get_args(tp)
    if type(None) in args:
        if value is None:
            return None
        (tp,) = [a for a in args if a is not type(None)]
    kinds = {float: "a number", int: "an integer", str: "a string", bool: "true or false"}
    if tp not in kinds:
        return None
    ok = type(value) is tp
    if tp is float:
        ok = ok or type(value) is int or (type(value) is str and _parses(float, value))
    elif tp is int:
        ok = ok or (type(value) is float and value.is_integer()) or (type(value) is str and _parses(int, value))
    elif tp is bool:
        ok = ok or value in ("true", "false")
    if ok:
        return None
    null = " or null" if type(None) in args else ""
    return f"field '{name}' must be {kinds[tp]}{null}, got {value!r}"


def _parses(kind, text: str) -> bool:
    try:
        kind(text)
    except ValueError:
        return False
    return True


def _field_names(cls) -> list[str]:
    return [f.name for f in dataclasses.fields(cls)]


def _shown(value) -> str:
    if isinstance(value, _Tagged):
        return f"{value.tag} {value.value!r}"
    if isinstance(value, dict) and "_tag" in value:
        return f"{value['_tag']} {({k: v for k, v in value.items() if k != '_tag'})!r}"
    return repr(value)


def _loader_message(data: dict, exc: Exception) -> str:
    """Drake's loader names a bad value by its own field name only ("... for 'duration' ..."):
    the message with the field's full path, found in the (well-shaped) data."""
    text = _first_line(exc)
    paths = []
    for path in _paths(data, ()):
        if f"'{path[-1]}'" in text:
            paths.append(".".join(path))
    if len(paths) == 1:
        return f"field '{paths[0]}' has a bad value: {text}"
    return text


def _paths(data: dict, path: tuple):
    for key, value in data.items():
        if key == "_tag":
            continue
        if isinstance(value, dict):
            yield from _paths(value, (*path, key))
        else:
            yield (*path, key)
