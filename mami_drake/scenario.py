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

Drake's loader is the schema; a bad file gets a one-line :class:`ScenarioError` naming the
file and the field by its full path (``motion.duration``, ``control.law.q_scale``), found by
the one error wrapper below. The older flat form (``payload_error: 0.2``, CHANGELOG.md) is
refused with the nested path to write instead.
"""

from __future__ import annotations

import copy
import copyreg
import dataclasses
import functools
import math
import re
import types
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


@dataclass(kw_only=True)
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

    def check(self) -> None:
        """Each factor within MAX_DEVIATION of 1 (friction and transmission error may be 0), the
        phase within one turn either way."""
        for name in ("stiffness", "friction", "transmission_error"):
            v = getattr(self, name)
            low = 1.0 / MAX_DEVIATION if name == "stiffness" else 0.0
            if not (_number(v) and low <= v <= MAX_DEVIATION):
                raise ValueError(f"plant.deviation.{name} must be a factor in [{low:g}, {MAX_DEVIATION:g}], got {v!r}")
        phase = self.transmission_error_phase
        if not (_number(phase) and abs(phase) <= 2 * math.pi):
            raise ValueError(f"plant.deviation.transmission_error_phase must be an angle in [-2 pi, 2 pi] [rad], "
                             f"got {phase!r}")


@dataclass(kw_only=True)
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

    def check(self) -> None:
        _one_of("plant.kind", self.kind, PLANTS)
        _positive("plant.time_step", self.time_step)
        if self.welded is not None:
            _one_of("plant.welded", self.welded, ("micro", "macro"))
        if self.welded is not None and self.kind != "exact":
            raise ValueError(f"plant.welded {self.welded!r} welds joints of the exact plant only "
                             f"(plant.kind {self.kind!r})")
        self.deviation.check()
        if self.actuation is not None and not (isinstance(self.actuation, str) and self.actuation):
            raise ValueError(f"plant.actuation must be a file path, 'ideal' or null, got {self.actuation!r}")


@dataclass(kw_only=True)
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

    def check(self) -> None:
        """The values alone (the workspace and the control rate: :meth:`Scenario.validate`)."""
        _check_duration(self.duration)
        _positive("motion.frequency", self.frequency)
        for name in ("path_direction", "initial_offset"):
            _check_pose(f"motion.{name}", getattr(self, name))


MotionSettings = typing.Union[MotionConfig, Waypoints, PointToPoint, Line, Circle, Rectangle, Raster, Contour]  # noqa: UP007
"""The tagged union of the planned-motion kinds (YAML ``motion: !Circle {...}``; untagged: the
paper's MotionConfig, the union's first member; :mod:`mami_drake.motions`, docs/motions.md)."""


@dataclass(kw_only=True)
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

    def check(self, *, duration: float) -> None:
        """The values, and the step inside a run of ``duration`` [s]."""
        if self.nominal_mass is not None:
            _positive("payload.nominal_mass", self.nominal_mass)
        if not (_number(self.error) and math.isfinite(self.error)):
            raise ValueError(f"payload.error must be a finite number, got {self.error!r}")
        if self.error <= -1.0:
            raise ValueError(f"payload.error {self.error!r} makes the plant's payload mass non-positive")
        st, step = self.step_time, self.step
        if not (_number(step) and math.isfinite(step) and step > -1.0):
            raise ValueError(f"payload.step must be a finite number > -1 (a relative change), got {step!r}")
        if st is not None:
            if not (_number(st) and math.isfinite(st)) or not 0.0 < st < duration:
                raise ValueError(f"payload.step_time must be inside the run (0, {duration:g}) s, got {st!r}")
        elif step != 0.0:
            raise ValueError("payload.step needs a payload.step_time")


@dataclass(kw_only=True)
class LimitsConfig:
    """The actuators' torque limits, a saturation at the plant's input."""

    torque_macro: float | None = None
    """Largest |torque| of each macro joint's actuator [N m]; None: the mechanism's default
    (the parallel mechanism: 250 N m, argued in ParallelMechanism.default_torque_limits; a
    model file: each joint's own effort limit, the mechanism's ``effort_limits``); .inf: none."""
    torque_micro: float | None = None
    """The same for each micro joint (the parallel mechanism: 8 N m)."""

    def check(self) -> None:
        for name in ("torque_macro", "torque_micro"):
            v = getattr(self, name)
            if v is not None and not (_number(v) and v > 0):
                raise ValueError(f"limits.{name} must be a positive number of N m (.inf: unlimited) or null, "
                                 f"got {v!r}")


@dataclass(kw_only=True)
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

    def check(self) -> None:
        """The values, and the law's own checks (its ``__post_init__``), named by the law's field."""
        if not isinstance(self.law, tuple(LAWS.values())):
            raise ValueError(f"control.law must be the settings of one of the laws {', '.join(LAWS)}, "
                             f"got {self.law!r}")
        law = type(self.law).__name__
        for f in dataclasses.fields(self.law):
            nested = getattr(self.law, f.name)
            if dataclasses.is_dataclass(nested):  # nested settings (the estimator's), by their path
                try:
                    _revalidate(nested)
                except ValueError as exc:
                    raise ValueError(f"control.law.{f.name} (!{law}): {_first_line(exc)}") from None
        try:
            _revalidate(self.law)
        except ValueError as exc:  # the law's own message: named by the law's field it names
            text = _first_line(exc)
            named = [f.name for f in dataclasses.fields(self.law) if re.search(rf"\b{f.name}\b", text)]
            where = f"control.law.{named[0]}" if named else "control.law"
            raise ValueError(f"{where} (!{law}): {text}") from None
        _positive("control.period", self.period)
        _one_of("control.sampling", self.sampling, SAMPLINGS)
        if self.hold_compensation is not None and not isinstance(self.hold_compensation, bool):
            raise ValueError(f"control.hold_compensation must be true, false or null, got {self.hold_compensation!r}")
        _one_of("control.backend", self.backend, CONTROLLER_BACKENDS)
        _one_of("control.desired_motion", self.desired_motion, ("internal", "input"))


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


@dataclass(eq=False, kw_only=True)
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
                setattr(self, f.name, _updated(hints[f.name](), value, f.name))
            elif isinstance(value, Mapping) and f.name == "motion":  # untagged: the paper's motion
                setattr(self, f.name, _updated(MotionConfig(), value, f.name))
        if isinstance(self.control, ControlConfig) and isinstance(self.control.law, str):
            self.control.law = law_settings_class(self.control.law)()
        self.validate()

    # ------------------------------------------------------------------- validation

    def validate(self) -> Scenario:
        """Checks every field, and the fields against each other: the one place a scenario is
        validated, run on construction, on loading, by :meth:`replace` and before a run. Each
        group's own ``check`` (the nested settings' ``__post_init__``) runs here, then what
        ties groups together. Returns the scenario.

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
        if isinstance(self.motion, MotionConfig):
            self.motion.check()
        else:
            _check_planned_motion(self.motion)
        self.plant.check()
        self.control.check()
        self.payload.check(duration=self.duration)
        self.limits.check()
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
            on = self.control.law.hold_compensation_default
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


def _check_duration(duration) -> None:
    _positive("motion.duration", duration)
    if duration > MAX_DURATION:
        raise ValueError(
            f"motion.duration {duration:g} s is longer than the limit of {MAX_DURATION:g} s (a run keeps "
            "every sample of its log in memory; split a longer study into runs)"
        )


def _check_pose(name: str, v) -> None:
    ok = isinstance(v, (list, tuple)) and len(v) == PLANAR_TASK_DIM and all(_number(x) for x in v)
    if not ok or not np.all(np.isfinite(np.asarray(v, dtype=float))):
        raise ValueError(f"{name} must be 3 finite numbers (dx, dy, dtheta), got {v!r}")


def _check_planned_motion(m) -> None:
    """A planned kind of :mod:`mami_drake.motions`: its own checks (building its plan) and the
    fields every kind shares, ``duration`` (None: the plan's length) and ``initial_offset``."""
    if m.duration is not None:
        _positive("motion.duration", m.duration)
    _check_pose("motion.initial_offset", m.initial_offset)
    try:
        plan = make_motion(m)
    except MotionError as exc:
        raise ValueError(f"{_first_line(exc)} (!{type(m).__name__})") from None
    _check_duration(plan.duration if m.duration is None else m.duration)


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
    """The Scenario in a YAML file, on top of ``defaults`` (default: ``Scenario()``); a file it
    names relative to itself is read from its folder (:func:`scenario_from_text`).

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
    return scenario_from_text(text, where=str(path), defaults=defaults, folder=path.parent)


def scenario_from_text(text: str, *, where: str = "<scenario>", defaults: Scenario | None = None,
                       folder: Path | None = None) -> Scenario:
    """The Scenario in YAML text (see :func:`load_scenario`): the fields the text sets, on top
    of ``defaults`` (default: ``Scenario()``), read by ``yaml_load_typed(schema=Scenario,
    defaults=...)``, which merges field by field: a group (``simulator: {accuracy: 1e-9}``)
    sets only the fields it names, a law of the same tag keeps the settings the text does not
    name, a list replaces the whole list. Then validated once (:meth:`Scenario.validate`).

    ``folder``: where a file path in the text (``mechanism``, ``plant.actuation``, a contour's
    ``file``, ``endpoint.compensation.actuation``) is looked for when it names no file from the
    working folder: a shipped scenario names its files relative to itself.

    Raises:
        ScenarioError: one line, ``where`` and the field by its full path.
    """
    defaults = Scenario() if defaults is None else defaults
    _resolve_field_types(Scenario)
    data = _yaml_data(text, where)
    if data is None:  # an empty file (or only comments) changes nothing
        scenario = copy.deepcopy(defaults)
    else:
        try:
            scenario = yaml_load_typed(schema=Scenario, data=text, defaults=defaults)
        except (RuntimeError, ValueError, TypeError, AssertionError) as exc:  # Drake's loader: find the field
            raise ScenarioError(f"{where}: {_refusal(data, defaults, exc)}") from None
        misread = _misread(data, scenario, ())
        if misread is not None:
            raise ScenarioError(f"{where}: {_field_message(data, defaults, *misread)}")
    if folder is not None:
        _resolve_paths(scenario, Path(folder))
    try:
        return scenario.validate()
    except (ValueError, TypeError, OverflowError) as exc:
        raise ScenarioError(f"{where}: {_first_line(exc)}") from None


def _resolve_paths(scenario: Scenario, folder: Path) -> None:
    """A file path that names no file from the working folder but does from ``folder`` is
    replaced by that file's absolute path (in place)."""
    def resolved(value):
        if not isinstance(value, str) or value in ("", "ideal") or Path(value).is_absolute() or Path(value).is_file():
            return value
        candidate = folder / value
        return str(candidate.resolve()) if candidate.is_file() else value

    if scenario.mechanism.lower().endswith((".yaml", ".yml")):
        scenario.mechanism = resolved(scenario.mechanism)
    scenario.plant.actuation = resolved(scenario.plant.actuation)
    if isinstance(scenario.motion, Contour):
        scenario.motion.file = resolved(scenario.motion.file)
    scenario.endpoint.compensation.actuation = resolved(scenario.endpoint.compensation.actuation)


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


# ------------------------------------------------- the one error wrapper around Drake's loader
#
# yaml_load_typed is the schema: it refuses an unknown field, a value of the wrong type, an
# unknown tag. Its message names the bad value by its own key at most ("... for 'duration'"),
# or not at all ("could not convert string to float: 'abc'"). The wrapper finds the field's
# full path by asking the same loader again, about one entry of the file at a time, and words
# the one line from the field's declared type. Before it: what the YAML parser lets through
# (a key given twice, a tag on a list or a scalar); after it: what Drake reads without
# complaint though the file wrote another shape (a string read as a list of its characters, a
# scalar passed to a union's first member's constructor).


def _yaml_data(text: str, where: str):
    """The YAML text as the plain data Drake's loader reads (tags as ``_tag`` entries), after
    refusing what that parse would let through: a key given twice in a mapping (PyYAML keeps
    the last silently) and a tag on a list or a scalar (only a mapping may name its kind)."""
    import yaml
    from pydrake.common.yaml import yaml_load_data

    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)
        problem = None if root is None else _node_problem(root, ())
        data = None if root is None or problem else yaml_load_data(text)
    except yaml.YAMLError as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        raise ScenarioError(f"{where}: not valid YAML: " + " ".join(lines[:3])) from None
    if problem is None and data is not None and not isinstance(data, dict):
        problem = f"expected a mapping of scenario fields, got {type(data).__name__}"
    if problem is not None:
        raise ScenarioError(f"{where}: {problem}")
    return data


def _node_problem(node, path: tuple) -> str | None:
    import yaml

    name = ".".join(path) or "the file"
    if node.tag.startswith("!") and not isinstance(node, yaml.MappingNode):
        kind = "a list" if isinstance(node, yaml.SequenceNode) else "a single value"
        return f"field '{name}' has the tag {node.tag} on {kind}: a tag names the kind of a mapping of settings"
    if isinstance(node, yaml.SequenceNode):
        return next(filter(None, (_node_problem(item, path) for item in node.value)), None)
    if not isinstance(node, yaml.MappingNode):
        return None
    keys = [k.value for k, _ in node.value]
    repeated = sorted({k for k in keys if keys.count(k) > 1})
    if repeated:
        where = "" if not path else f" in field '{name}'"
        return f"field(s) {repeated} given more than once{where}"
    return next(filter(None, (_node_problem(v, (*path, k.value)) for k, v in node.value)), None)


def _loads(data: dict, defaults: Scenario):
    """Whether Drake's loader reads ``data`` onto ``defaults``: the Scenario, or None."""
    import yaml

    try:
        return yaml_load_typed(schema=Scenario, data=yaml.safe_dump(data), defaults=defaults)
    except (RuntimeError, ValueError, TypeError, AssertionError):
        return None


def _entry(data: dict, path: tuple, leaf: dict) -> dict:
    """The part of ``data`` that leads to the mapping at ``path`` (each mapping on the way
    keeping only its tag) holding only ``leaf``'s entries."""
    if not path:
        return leaf
    node = data[path[0]]
    return {path[0]: {**({"_tag": node["_tag"]} if "_tag" in node else {}), **_entry(node, path[1:], leaf)}}


def _refusal(data: dict, defaults: Scenario, exc: Exception) -> str:
    """The one line for data Drake's loader refuses: the flat form's fields where they live
    now, else the entry the loader refuses on its own, found by going down the mappings of
    config objects (each entry of a mapping loaded alone, on the same defaults)."""
    flat = [k for k in data if k in FLAT_FIELDS] + (["plant"] if "plant" in data and not isinstance(
        data["plant"], dict) else [])
    if flat:
        writes = "; ".join(f"'{k}' as {FLAT_FIELDS.get(k, 'plant: {kind: ...}')}" for k in flat)
        return f"the flat scenario form is no longer read (docs/scenario.md): write {writes}"
    path, node = (), data
    while True:
        bad = [k for k in node if k != "_tag" and _loads(_entry(data, path, {k: node[k]}), defaults) is None]
        if not bad:  # every entry loads on its own (not expected of Drake's field-by-field merge)
            return _first_line(exc)
        path, node = (*path, bad[0]), node[bad[0]]
        if not (isinstance(node, dict) and _is_config(_object_at(data, path, defaults))):
            return _field_message(data, defaults, path, node)


def _object_at(data: dict, path: tuple, defaults: Scenario):
    """The config object Drake's loader makes at ``path`` of ``data`` (the tags on the way
    choosing the kinds), or None where it refuses the way there."""
    obj = _loads(_entry(data, path, {}), defaults)
    for key in path:
        obj = None if obj is None else getattr(obj, key)
    return obj


def _misread(raw, loaded, path: tuple):
    """(path, value) of the first entry Drake read as another shape than the file wrote (a
    string or a scalar read as a list, a scalar read as a group or a law), or None."""
    if isinstance(loaded, list) != isinstance(raw, list) or (_is_config(loaded) and not isinstance(raw, dict)):
        return path, raw
    if isinstance(raw, dict):
        for key, value in raw.items():
            if key == "_tag":
                continue
            got = loaded[key] if isinstance(loaded, dict) else getattr(loaded, key)
            found = _misread(value, got, (*path, key))
            if found is not None:
                return found
    elif isinstance(raw, list) and any(_misread(v, g, path) for v, g in zip(raw, loaded, strict=True)):
        return path, raw  # the list field as the file wrote it
    return None


def _is_config(value) -> bool:
    return dataclasses.is_dataclass(value) or isinstance(value, SimulatorConfig)


def _field_types(cls) -> dict:
    """name -> declared type of each field of a config class (a dataclass or Drake's)."""
    if dataclasses.is_dataclass(cls):
        hints = _hints(cls)
        return {f.name: hints[f.name] for f in dataclasses.fields(cls)}
    return {f.name: f.type for f in cls.__fields__}


def _field_message(data: dict, defaults: Scenario, path: tuple, value) -> str:
    """The line for the entry at ``path`` (value ``value``): an unknown field of its mapping,
    an unknown or misplaced tag, else the type its field declares and what the file wrote."""
    types = _field_types(type(_object_at(data, path[:-1], defaults)))
    name, parent = ".".join(path), ".".join(path[:-1])
    if path[-1] not in types:
        node = data
        for key in path[:-1]:
            node = node[key]
        unknown = sorted(str(k) for k in node if k not in types and k != "_tag")
        where = f"field '{parent}' has " if parent else ""
        tag = f" ({node['_tag']})" if "_tag" in node else ""
        return f"{where}unknown field(s) {unknown}{tag}; known fields: {list(types)}"
    tp = types[path[-1]]
    members = _kinds(tp)
    tag = value.get("_tag") if isinstance(value, dict) else None
    if tag is not None and not members:
        return f"field '{name}' takes no tag, got {tag}"
    if tag is not None and tag not in [f"!{m.__name__}" for m in members]:
        return (f"field '{name}' has an unknown tag {tag}; choose from "
                f"{', '.join(f'!{m.__name__}' for m in members)} (no tag: {members[0].__name__})")
    hint = next((f" (a kind is written with its tag: {path[-1]}: !{m.__name__} {{}})" for m in members
                 if isinstance(value, str) and value.replace("_", "").lower() == m.__name__.lower()), "")
    shown = {k: v for k, v in value.items() if k != "_tag"} if isinstance(value, dict) else value
    return f"field '{name}' must be {_expected(tp)}, got {shown!r}{hint}"


def _kinds(tp) -> tuple:
    """The config classes of a tagged union (the law, the motion), else ()."""
    members = [a for a in typing.get_args(tp) if a is not type(None)]
    if typing.get_origin(tp) in (typing.Union, types.UnionType) and all(dataclasses.is_dataclass(m) for m in members):
        return tuple(members)
    return ()


_WORDS = {float: "a number", int: "an integer", str: "a string", bool: "true or false"}


def _expected(tp) -> str:
    """What a field of declared type ``tp`` takes, in words."""
    args = typing.get_args(tp)
    if _kinds(tp):
        return (f"a mapping of the fields of {args[0].__name__} or one tagged with its kind "
                f"({', '.join(f'!{m.__name__}' for m in args)})")
    if typing.get_origin(tp) in (typing.Union, types.UnionType):  # X | None
        (inner,) = [a for a in args if a is not type(None)]
        return f"{_expected(inner)} or null"
    if typing.get_origin(tp) is list:
        item = _expected(args[0])
        return "a list of " + (item.replace("a list", "lists") if item.startswith("a list") else
                               item.removeprefix("a ").removeprefix("an ") + "s")
    if tp in _WORDS:
        return _WORDS[tp]
    return f"a mapping of the fields of {tp.__name__} ({', '.join(_field_types(tp))})"
