"""The scenario: :class:`Scenario`, everything that defines a run, and its YAML files.

A scenario file, loaded with pydrake's ``yaml_load_typed``, holds any subset of the fields of
:class:`Scenario` (the rest keep their defaults). The controller
is a tagged union: its YAML tag names the law's settings class, its mapping any subset
of that law's settings::

    mechanism: parallel
    controller: !Robust
      q_scale: 1.0e4
      bounds: interval
    payload_error: 0.2
    simulator: {accuracy: 1.0e-8}

``Scenario`` and the settings are frozen, and ``yaml_load_typed`` fills an object field
by field, so the file is read into mutable twins (same names, fields, types and defaults;
nested dataclasses and the union's members are twinned too) and then validated by
constructing the frozen objects. A bad file gets a ``ScenarioError`` naming the file and
the field.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import typing
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from pydrake.common.yaml import yaml_dump_typed, yaml_load_typed
from pydrake.systems.analysis import SimulatorConfig

from mami_drake.control.laws import LAWS, ControllerSettings, Robust, law_settings_class
from mami_drake.control.sensors import Sensors
from mami_drake.mechanisms import PLANAR_TASK_DIM, load_mechanism
from mami_drake.trajectories import TrajectoryParameters

__all__ = [
    "Scenario",
    "SimulatorSettings",
    "ScenarioError",
    "load_scenario",
    "scenario_from_text",
    "dump_scenario",
    "paper_scenario_path",
]

# ----------------------------------------------------------------------------- the scenario

PLANTS = ("sap", "exact")
MAX_DURATION = 600.0
"""The longest run accepted [s]: at 1 kHz its log holds 600 000 samples (about 0.3 GB for the
parallel mechanism's robust law); a longer one is refused up front, not by a MemoryError."""
CONTROLLER_BACKENDS = ("compiled", "python", "reference")
MAX_SEED = 2**32 - 1
"""The largest seed: Drake's RandomGenerator takes a 32-bit seed."""
MAX_ENCODER_COUNTS = 2**53
"""The finest encoder accepted: beyond 2**53 counts per revolution one count (2 pi / counts) is
below the spacing of doubles near 1 rad, so the quantization would do nothing."""

@dataclass(frozen=True)
class SimulatorSettings:
    """The integrator of a run with continuous state (the exact plant), for every study.

    Turned into Drake's ``SimulatorConfig`` and applied with ``ApplySimulatorConfig``
    (:func:`make_simulator`), so simulate, Monte Carlo and the trade-off integrate alike.
    """

    integration_scheme: str = "runge_kutta3"
    """Drake's integrator name (``ResetIntegratorFromFlags``)."""
    accuracy: float = 1e-8
    """The error-controlled integrator's target accuracy."""
    max_step_size: float | None = None
    """Largest integrator step [s]; None: the control period."""
    use_error_control: bool = True
    """Whether the integrator controls its error (else fixed steps of max_step_size)."""

    def __post_init__(self):
        from pydrake.systems.analysis import GetIntegrationSchemes

        schemes = GetIntegrationSchemes()
        if not isinstance(self.integration_scheme, str) or self.integration_scheme not in schemes:
            raise ValueError(
                f"simulator.integration_scheme must be one of Drake's integrators ({', '.join(schemes)}), "
                f"got {self.integration_scheme!r}"
            )
        _positive("simulator.accuracy", self.accuracy)
        if self.max_step_size is not None:
            _positive("simulator.max_step_size", self.max_step_size)
        if not isinstance(self.use_error_control, bool):
            raise ValueError(f"simulator.use_error_control must be true or false, got {self.use_error_control!r}")

    def to_config(self, default_max_step: float) -> SimulatorConfig:
        return SimulatorConfig(
            integration_scheme=self.integration_scheme,
            max_step_size=self.max_step_size if self.max_step_size is not None else default_max_step,
            accuracy=self.accuracy,
            use_error_control=self.use_error_control,
        )


def _positive(name: str, v) -> None:
    if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v > 0):
        raise ValueError(f"{name} must be a positive finite number, got {v!r}")


@dataclass(frozen=True)
class Scenario:
    """Everything that defines a run (loadable from YAML, see :mod:`mami_drake.scenario`).

    ``controller`` is one member of the tagged union of the registered laws' settings
    (YAML: ``controller: !Robust {bounds: interval}``); a law's name (``"robust"``) is
    accepted and means its default settings.
    """

    mechanism: str = "parallel"
    """A built-in mechanism ("parallel", "parallel-drake", "serial", "industrial") or a description path."""
    controller: ControllerSettings = Robust()
    """The law and its settings (Robust: Theorem 1, the weighted form, oracle bounds)."""
    payload_error: float = 0.2
    """Plant payload mass = nominal (1 + payload_error) (section 3.4: 20 %)."""
    nominal_payload_mass: float | None = None
    """The controller's payload mass m~ [kg]; None: the model file's (the parallel SDF: 30 kg)."""
    amplitude: float = 0.15
    """A of Eqs. 117-118 [m]."""
    frequency: float = 0.5
    """f of Eqs. 117-118 [Hz] (at most half the control rate, 1 / (2 control_period))."""
    path_direction: tuple[float, ...] = (1.0, 1.0, 0.0)
    """d of the planned motion u_d = u_0 + A d (1 - cos 2 pi f t) (dx, dy per metre of A, dtheta
    [rad] per metre of A): the paper's (1, 1, 0) (Eqs. 117-119); (0, 1, 0) moves the plate along
    y, toward the pose where leg 1 stretches straight (a singular pose of G_l; README hard cases)."""
    duration: float = 2.0
    """Simulated time [s]; the planned motion of Eqs. 117-119 lasts this long too."""
    time_step: float = 1e-3
    """The SAP plant's period [s] (the exact plant has none: it is integrated)."""
    control_period: float = 1e-3
    """The controller's sample period [s] (1 kHz): the law is evaluated once per period and
    its torque held (a zero-order hold) until the next. On SAP it must be a whole number of
    plant steps; equal to time_step, the controller is evaluated at every plant step with
    no hold (the previous release's only setting)."""
    hold_compensation: bool | None = None
    """Evaluate the law at the state predicted for the middle of each hold (a sampled
    controller only; docs/hold_compensation.md). None: the law's default (on for the
    adaptive law, off for the others)."""
    plant: str = "sap"
    """"sap" (the model's discrete MultibodyPlant) or "exact" (reduced dynamics, integrated)."""
    controller_sampling: str = "sampled"
    """Exact plant only: "sampled" (zero-order hold at control_period) or "continuous"."""
    simulator: SimulatorSettings = SimulatorSettings()
    """Exact plant only: the integrator (one config for every study)."""
    initial_offset: tuple[float, ...] = (0.0, 0.0, 0.0)
    """End-effector pose offset (dx [m], dy [m], dtheta [rad]) at t = 0, small joints at nominal."""
    seed: int = 0
    """Seed of any random choice of the run (Monte Carlo draws use it)."""
    sensors: Sensors = Sensors()
    """The encoders the controller reads (quantization, noise, the velocity estimate); the
    defaults: the plant's own state (docs: mami_drake.control.sensors)."""
    payload_step_time: float | None = None
    """When the plant's payload changes in one step [s] (a payload picked up or dropped), on
    either plant (a parameter of the plant's Context); None: never."""
    payload_step: float = 0.0
    """The step's relative size: the plant's payload mass becomes (1 + this) times what it was
    (+0.2: a payload of a fifth of the plate's mass picked up; -0.2: dropped)."""
    torque_limit_macro: float | None = None
    """Largest |torque| of each macro joint's actuator [N m], applied at the plant's input
    (a saturation); None: the mechanism's default (the parallel mechanism: 250 N m, argued in
    ParallelMechanism.default_torque_limits; a model file: its effort limits); .inf: none."""
    torque_limit_micro: float | None = None
    """The same for each micro joint (the parallel mechanism: 8 N m)."""
    actuation: str | None = None
    """Each joint's motor, gear and drive (:mod:`mami_drake.plants.transmission`): the path of a
    YAML file with an ``actuation:`` section (e.g. the shipped
    ``models/macro_strain_wave_32.actuation.yaml``), "ideal" (the paper's ideal actuators), or
    None: the mechanism description's own ``actuation:`` section, ideal where it has none."""
    controller_backend: str = "compiled"
    """How the controller runs: "compiled" (one compiled kernel call per control period,
    in :class:`~mami_drake.control.sampled.SampledMamiController`, with the trajectory in
    C++ systems; the Python law where no kernel exists), "python" (the same wiring with the
    Python law) or "reference" (the previous release's wiring: the feedthrough
    :class:`~mami_drake.control.system.MamiController`, zero-order holds and the Python
    trajectory source). The exact plant with a continuous controller always runs the last."""

    def __post_init__(self):
        if isinstance(self.controller, str):
            object.__setattr__(self, "controller", law_settings_class(self.controller)())
        if not isinstance(self.controller, tuple(LAWS.values())):
            raise ValueError(
                f"controller must be the settings of one of the laws {', '.join(LAWS)}, got {self.controller!r}"
            )
        from mami_drake.mechanisms import BUILTIN_MECHANISMS

        m = self.mechanism
        if not isinstance(m, str) or not (m in BUILTIN_MECHANISMS or m.lower().endswith((".yaml", ".yml"))):
            raise ValueError(
                f"mechanism must be one of {', '.join(BUILTIN_MECHANISMS)} or a description *.yaml, got {m!r}"
            )
        if self.plant not in PLANTS:
            raise ValueError(f"plant must be one of {PLANTS}, got {self.plant!r}")
        if self.controller_sampling not in ("sampled", "continuous"):
            raise ValueError(
                f"controller_sampling must be 'sampled' or 'continuous', got {self.controller_sampling!r}"
            )
        for name in ("time_step", "control_period", "duration"):
            _positive(name, getattr(self, name))
        f = self.frequency
        if not isinstance(f, bool) and isinstance(f, (int, float)) and f > 0.5 / self.control_period:
            raise ValueError(
                f"frequency {f:g} Hz is above half the control rate (1 / (2 control_period) = "
                f"{0.5 / self.control_period:g} Hz): the sampled controller cannot follow it"
            )
        if self.nominal_payload_mass is not None:
            _positive("nominal_payload_mass", self.nominal_payload_mass)
        pe = self.payload_error
        if isinstance(pe, bool) or not (isinstance(pe, (int, float)) and math.isfinite(pe)):
            raise ValueError(f"payload_error must be a finite number, got {pe!r}")
        if pe <= -1.0:
            raise ValueError(f"payload_error {pe!r} makes the plant's payload mass non-positive")
        for name in ("time_step", "control_period"):
            if getattr(self, name) > self.duration:
                raise ValueError(f"{name} {getattr(self, name)} is longer than the duration {self.duration}")
        if self.plant == "sap":
            ratio = self.control_period / self.time_step
            if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9 * ratio:
                raise ValueError(
                    f"control_period {self.control_period} must be a whole number of SAP plant steps "
                    f"(time_step {self.time_step})"
                )
        st, step = self.payload_step_time, self.payload_step
        if isinstance(step, bool) or not (isinstance(step, (int, float)) and math.isfinite(step) and step > -1.0):
            raise ValueError(f"payload_step must be a finite number > -1 (a relative change), got {step!r}")
        if st is not None:
            if isinstance(st, bool) or not (isinstance(st, (int, float)) and math.isfinite(st)) or not (
                0.0 < st < self.duration
            ):
                raise ValueError(f"payload_step_time must be inside the run (0, {self.duration:g}) s, got {st!r}")
        elif step != 0.0:
            raise ValueError("payload_step needs a payload_step_time")
        for name in ("torque_limit_macro", "torque_limit_micro"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0):
                raise ValueError(f"{name} must be a positive number of N m (.inf: unlimited) or null, got {v!r}")
        if self.controller_backend not in CONTROLLER_BACKENDS:
            raise ValueError(
                f"controller_backend must be one of {CONTROLLER_BACKENDS}, got {self.controller_backend!r}"
            )
        if self.actuation is not None and not (isinstance(self.actuation, str) and self.actuation):
            raise ValueError(f"actuation must be a file path, 'ideal' or null, got {self.actuation!r}")
        if self.hold_compensation is not None and not isinstance(self.hold_compensation, bool):
            raise ValueError(f"hold_compensation must be true, false or null, got {self.hold_compensation!r}")
        if not isinstance(self.sensors, Sensors):
            raise ValueError(f"sensors must be Sensors, got {self.sensors!r}")
        if self.sensors.active and not self.sampled_wiring:
            raise ValueError(
                "encoder models need the sampled controller (controller_backend compiled or python, and a "
                "sampled controller on the exact plant)"
            )
        if not isinstance(self.simulator, SimulatorSettings):
            raise ValueError(f"simulator must be SimulatorSettings, got {self.simulator!r}")
        offset = np.asarray(self.initial_offset, dtype=float)
        if offset.shape != (PLANAR_TASK_DIM,) or not np.all(np.isfinite(offset)):
            raise ValueError(
                f"initial_offset must be 3 finite numbers (dx, dy, dtheta), got {self.initial_offset!r}"
            )
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or not 0 <= self.seed <= MAX_SEED:
            seed = f"{self.seed:.3g}" if isinstance(self.seed, int) and abs(self.seed) > MAX_SEED else repr(self.seed)
            raise ValueError(f"seed must be an integer in [0, 2**32 - 1] (Drake's 32-bit seed), got {seed}")
        self._check_gains()
        self._check_sensors()
        mss = self.simulator.max_step_size
        if mss is not None and mss > self.control_period:
            raise ValueError(
                f"simulator.max_step_size {mss:g} s is longer than the control period {self.control_period:g} s "
                "(null: the control period)"
            )
        _ = self.trajectory  # validates amplitude, frequency and path_direction
        if self.duration > MAX_DURATION:
            raise ValueError(
                f"duration {self.duration:g} s is longer than the limit of {MAX_DURATION:g} s (a run keeps "
                "every sample of its log in memory; split a longer study into runs)"
            )

    def _check_gains(self) -> None:
        """The law's lambdas: 2 task_dim of them, each below the control rate 1 / control_period
        (a sampled loop cannot place a closed-loop eigenvalue -lambda faster than it samples)."""
        c = self.controller
        rate = 1.0 / self.control_period
        if hasattr(c, "lambdas"):
            values = {"lambdas": max(c.lambdas)}
            if len(c.lambdas) != 2 * PLANAR_TASK_DIM:
                raise ValueError(
                    f"controller.lambdas must be {2 * PLANAR_TASK_DIM} numbers (one per component of the "
                    f"augmented error (e, e_bar)), got {len(c.lambdas)}: {c.lambdas!r}"
                )
        else:
            values = {f.name: getattr(c, f.name) for f in dataclasses.fields(c) if f.name.startswith("lambda")}
        for name, v in values.items():
            if v >= rate:
                raise ValueError(
                    f"controller.{name} {v:g} 1/s is not below the control rate 1 / control_period = {rate:g} 1/s "
                    "(a sampled loop cannot place an eigenvalue that fast)"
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
        if w * self.control_period >= math.pi:
            raise ValueError(
                f"sensors.observer.bandwidth {w:g} rad/s is at or above the Nyquist rate pi / h = "
                f"{math.pi / self.control_period:.4g} rad/s of the {self.control_period:g} s control period"
            )

    def replace(self, **changes) -> Scenario:
        """A copy with ``changes``. Fields of the controller's settings may be given flat
        (``replace(bounds="interval")``); ``controller="name"`` switches the law, keeping the
        settings the two laws share (e.g. lambdas, q_scale)."""
        own = {f.name for f in dataclasses.fields(Scenario)}
        law_changes = {k: v for k, v in changes.items() if k not in own}
        changes = {k: v for k, v in changes.items() if k in own}
        controller = changes.pop("controller", self.controller)
        if isinstance(controller, str):
            cls = law_settings_class(controller)
            names = {f.name for f in dataclasses.fields(cls)}
            kept = {
                f.name: getattr(self.controller, f.name)
                for f in dataclasses.fields(self.controller)
                if f.name in names
            }
            controller = cls(**kept)
        if law_changes:
            names = {f.name for f in dataclasses.fields(controller)}
            unknown = sorted(set(law_changes) - names)
            if unknown:
                raise ValueError(
                    f"{unknown} are neither Scenario fields nor settings of the {controller.name!r} "
                    f"controller (its settings: {sorted(names)})"
                )
            controller = dataclasses.replace(controller, **law_changes)
        return dataclasses.replace(self, controller=controller, **changes)

    @property
    def held(self) -> bool:
        """Whether a zero-order hold sits between controller and plant: a sampled controller
        on the exact plant, or one slower than the SAP plant's step."""
        if self.plant == "exact":
            return self.controller_sampling == "sampled"
        return abs(self.control_period - self.time_step) > 1e-12 * self.control_period

    @property
    def sampled_wiring(self) -> bool:
        """Whether the run uses the one-call-per-period controller (every backend but
        "reference"; the exact plant's continuous controller is a feedthrough)."""
        if self.controller_backend == "reference":
            return False
        return not (self.plant == "exact" and self.controller_sampling == "continuous")

    @property
    def compensates_hold(self) -> bool:
        """Whether the law is evaluated at the middle of each hold (there must be a hold)."""
        on = self.hold_compensation
        if on is None:
            on = bool(getattr(self.controller, "hold_compensation_default", False))
        return on and self.held

    @property
    def payload_within_declared_set(self) -> bool | None:
        """Whether the true payload lies in the set the law declares (|payload_error| <= r for
        the robust law with interval bounds and the adaptive law); None for a law that declares
        none. Outside it, Theorem 1's bounds do not cover the plant: the run is an experiment,
        not a verification."""
        c = self.controller
        declares = c.bounds == "interval" or c.estimates_payload
        if not declares:
            return None
        return abs(self.payload_error) <= c.relative_mass_uncertainty * (1.0 + 1e-12)

    def torque_limits(self, model) -> np.ndarray:
        """Each actuated joint's torque limit [N m] in phi's order (inf: unlimited)."""
        macro, micro = model.default_torque_limits
        if self.torque_limit_macro is not None:
            macro = self.torque_limit_macro
        if self.torque_limit_micro is not None:
            micro = self.torque_limit_micro
        return np.concatenate([np.full(model.n_macro, float(macro)), np.full(model.n_micro, float(micro))])

    @property
    def gains(self):
        """The augmented-error gains of the run's law (its logged V and Theorem 1's check)."""
        return self.controller.feedback_gains(PLANAR_TASK_DIM)

    @property
    def trajectory(self) -> TrajectoryParameters:
        return TrajectoryParameters(self.amplitude, self.frequency, self.duration, tuple(self.path_direction))

    def models(self):
        """(controller's model, plant's model): the nominal and the true payload.

        A built-in mechanism's nominal model is loaded once per process and shared (a study's
        runs differ in the true payload only): a model keeps no state between evaluations,
        and every system gives each Context its own scratch."""
        from mami_drake.mechanisms import BUILTIN_MECHANISMS
        from mami_drake.mechanisms.base import MechanismError

        try:
            if self.mechanism in BUILTIN_MECHANISMS:
                nominal = _builtin_mechanism(self.mechanism, self.nominal_payload_mass)
            else:
                nominal = load_mechanism(self.mechanism, payload_mass=self.nominal_payload_mass)
        except MechanismError as exc:
            if self.nominal_payload_mass is None:
                raise
            first = str(exc).strip().splitlines()[0]
            raise MechanismError(
                f"nominal_payload_mass {self.nominal_payload_mass:g} kg is refused by the model: {first}"
            ) from exc
        mass = nominal.payload_mass * (1.0 + self.payload_error)
        try:
            true = nominal.with_payload_mass(mass)
        except MechanismError as exc:
            first = str(exc).strip().splitlines()[0]
            raise MechanismError(
                f"payload_error {self.payload_error:g} makes the plant's payload mass {mass:g} kg, which the "
                f"model refuses: {first}"
            ) from exc
        return nominal, true


@functools.lru_cache(maxsize=16)
def _builtin_mechanism(name: str, payload_mass: float | None):
    return load_mechanism(name, payload_mass=payload_mass)



# ----------------------------------------------------------------------------- YAML files



class ScenarioError(ValueError):
    """A scenario file is missing, malformed, or has a bad field."""


def _twin_type(tp):
    """The YAML-loadable type of a field type: tuples become lists, frozen dataclasses
    (also inside a Union) their mutable twins."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        (arg, *_) = typing.get_args(tp)
        return list[arg]
    if origin is typing.Union:
        args = typing.get_args(tp)
        if type(None) in args:  # Optional[x]
            return tp
        return typing.Union[tuple(_twin_type(a) for a in args)]  # noqa: UP007
    if dataclasses.is_dataclass(tp):
        return _twin(tp)
    return tp


@functools.cache
def _twin(cls):
    """A mutable dataclass with ``cls``'s name, fields, types and defaults."""
    hints = typing.get_type_hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        tp = _twin_type(hints[f.name])
        default = f.default if f.default_factory is dataclasses.MISSING else f.default_factory()
        if dataclasses.is_dataclass(default):
            fields.append((f.name, tp, dataclasses.field(default_factory=lambda d=default: _to_twin(d))))
        elif isinstance(default, tuple):
            fields.append((f.name, tp, dataclasses.field(default_factory=lambda d=default: list(d))))
        else:
            fields.append((f.name, tp, dataclasses.field(default=default)))
    return dataclasses.make_dataclass(cls.__name__, fields)


_ORIGINALS: dict[str, type] = {}


def _to_twin(obj):
    cls = type(obj)
    _ORIGINALS[cls.__name__] = cls
    values = {}
    for f in dataclasses.fields(obj):
        v = getattr(obj, f.name)
        if dataclasses.is_dataclass(v):
            v = _to_twin(v)
        elif isinstance(v, tuple):
            v = list(v)
        values[f.name] = v
    return _twin(cls)(**values)


def _from_twin(raw, cls):
    """The frozen object of ``cls`` (or of the union member named like ``raw``'s class)."""
    if not dataclasses.is_dataclass(cls):
        cls = _ORIGINALS[type(raw).__name__]
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        v = getattr(raw, f.name)
        tp = hints[f.name]
        if dataclasses.is_dataclass(v):
            target = tp if dataclasses.is_dataclass(tp) else _member_named(tp, type(v).__name__)
            v = _from_twin(v, target)
        elif isinstance(v, list):
            v = tuple(v)
        values[f.name] = v
    return cls(**values)


def _member_named(tp, name: str):
    for arg in typing.get_args(tp):
        if getattr(arg, "__name__", None) == name:
            return arg
    raise KeyError(name)


def _register_union_members():
    hints = typing.get_type_hints(Scenario)
    for f in dataclasses.fields(Scenario):
        tp = hints[f.name]
        for arg in (typing.get_args(tp) if typing.get_origin(tp) is typing.Union else (tp,)):
            if dataclasses.is_dataclass(arg):
                _ORIGINALS[arg.__name__] = arg


_register_union_members()
_ScenarioYaml = _twin(Scenario)


def load_scenario(path: str | Path) -> Scenario:
    """The Scenario in a YAML file.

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
    return scenario_from_text(text, where=str(path))


def scenario_from_text(text: str, *, where: str = "<scenario>", defaults: Scenario | None = None) -> Scenario:
    """The Scenario in YAML text (see :func:`load_scenario`): the fields the text sets, on top
    of ``defaults`` (default: ``Scenario()``), the way ``yaml_load_typed(defaults=...)`` merges:
    a nested mapping (``simulator: {accuracy: 1e-9}``) sets only the fields it names, and a
    controller of the same law keeps the settings the text does not name."""
    defaults = Scenario() if defaults is None else defaults
    if _is_blank(text):  # an empty file (or only comments) changes nothing
        return defaults
    data = _parse(text, where)
    problem = _structure_problem(data)
    if problem:
        raise ScenarioError(f"{where}: {problem}")
    try:
        text = _tag_plain_controller(text)
    except ScenarioError as exc:
        raise ScenarioError(f"{where}: {exc}") from None
    try:
        raw = yaml_load_typed(schema=_ScenarioYaml, data=text, defaults=_to_twin(defaults))
    except Exception as exc:  # yaml's, ValueError or RuntimeError: find the field
        raise ScenarioError(f"{where}: {_explain(data, exc)}") from None
    try:
        return _from_twin(raw, Scenario)
    except (ValueError, TypeError, OverflowError) as exc:
        raise ScenarioError(f"{where}: {_first_line(exc)}") from None


def _first_line(exc: Exception) -> str:
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


_PLAIN_CONTROLLER = re.compile(r"^controller:[ \t]*([A-Za-z_][A-Za-z0-9_]*)[ \t]*(#.*)?$", re.MULTILINE)


def _tag_plain_controller(text: str) -> str:
    """``controller: robust`` (a law's name) means that law's default settings: ``!Robust {}``.

    An unknown name is left as it is, for the loader to refuse naming the field.
    """
    from mami_drake.control.laws import LAWS

    def tag(match):
        name = match.group(1)
        if name not in LAWS:
            raise ScenarioError(
                f"field 'controller': unknown controller {name!r}; choose from {', '.join(LAWS)}"
            )
        return f"controller: !{LAWS[name].__name__} {{}}"

    return _PLAIN_CONTROLLER.sub(tag, text)


def _is_blank(text: str) -> bool:
    return all(not line.strip() or line.lstrip().startswith("#") for line in text.splitlines())


def _as_number(value):
    """PyYAML reads ``1e-3`` (no dot) as a string; Drake's loader reads it as a float."""
    if isinstance(value, str):
        try:
            return float(value)
        except ValueError:
            return value
    return value


def _tagged_loader():
    """A PyYAML SafeLoader that keeps ``!Tag`` nodes as (tag, value) pairs and refuses a
    mapping that repeats a key (PyYAML and Drake would keep the last one silently)."""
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
        elif isinstance(node, yaml.SequenceNode):
            value = loader.construct_sequence(node, deep=True)
        else:
            value = loader.construct_scalar(node)
        return ("!" + suffix, value)

    Loader.add_multi_constructor("!", tagged)
    return Loader


def _parse(text: str, where: str):
    """The YAML text as plain Python data (tags kept), or a ScenarioError for bad YAML."""
    import yaml

    try:
        return yaml.load(text, Loader=_tagged_loader())  # noqa: S506 (a SafeLoader subclass)
    except yaml.YAMLError as exc:
        lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
        raise ScenarioError(f"{where}: not valid YAML: " + " ".join(lines[:3])) from None


def _law_names() -> tuple[str, str]:
    from mami_drake.control.laws import LAWS

    return ", ".join(LAWS), ", ".join(f"!{cls.__name__}" for cls in LAWS.values())


def _controller_mapping(value):
    """(settings class, mapping) of a controller entry, or an error message."""
    from mami_drake.control.laws import LAWS, Robust

    names, tags = _law_names()
    if isinstance(value, str):
        if value not in LAWS:
            return f"field 'controller': unknown controller {value!r}; choose from {names}"
        return LAWS[value], {}
    if isinstance(value, dict):  # untagged: the union's first member
        return Robust, value
    if isinstance(value, tuple):
        tag, mapping = value
        by_tag = {cls.__name__: cls for cls in LAWS.values()}
        if tag[1:] not in by_tag:
            return f"field 'controller' has an unknown tag {tag}; choose from {tags}"
        if mapping in ("", None):
            mapping = {}
        if not isinstance(mapping, dict):
            return f"field 'controller' ({tag}) must be a mapping of the law's settings, got {mapping!r}"
        return by_tag[tag[1:]], mapping
    return f"field 'controller' must be a law's name ({names}) or a tagged mapping ({tags}), got {value!r}"


def _structure_problem(data) -> str | None:
    """What is wrong with the shape of the file (before any value is read), or None: not a
    mapping, an unknown field, a nested settings field that is not a mapping, a list field
    that is not a list, a single-value field given a list or a mapping."""
    if not isinstance(data, dict):
        return f"expected a mapping of scenario fields, got {type(data).__name__}"
    return _mapping_problem(data, Scenario, "", "")


def _mapping_problem(data: dict, cls, prefix: str, note: str) -> str | None:
    hints = typing.get_type_hints(cls)
    known = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(str(k) for k in data if k not in known)
    if unknown:
        where = f"field '{prefix[:-1]}'{note} has " if prefix else ""
        return f"{where}unknown field(s) {unknown}; known fields: {sorted(known)}"
    for key, value in data.items():
        name, tp = prefix + key, hints[key]
        if cls is Scenario and key == "controller":
            found = _controller_mapping(value)
            if isinstance(found, str):
                return found
            law, mapping = found
            problem = _mapping_problem(mapping, law, "controller.", f" (!{law.__name__})")
        elif dataclasses.is_dataclass(tp):
            if not isinstance(value, dict):
                return (
                    f"field '{name}'{note} must be a mapping of {tp.__name__} fields "
                    f"({', '.join(f.name for f in dataclasses.fields(tp))}), got {value!r}"
                )
            problem = _mapping_problem(value, tp, name + ".", note)
        elif typing.get_origin(tp) is tuple:
            problem = None
            if not isinstance(value, list):
                problem = f"field '{name}'{note} must be a list of numbers, got {value!r}"
        else:
            problem = None
            if isinstance(value, (list, dict, tuple)):
                problem = f"field '{name}'{note} must be a single value, got {value!r}"
        if problem:
            return problem
    return None


def _leaves(data: dict, cls, path: tuple):
    """(path, value, tag) of every value in the (well-shaped) data, depth first."""
    hints = typing.get_type_hints(cls)
    for key, value in data.items():
        tp = hints[key]
        if cls is Scenario and key == "controller":
            law, mapping = _controller_mapping(value)
            for sub, v, _ in _leaves(mapping, law, ("controller",)):
                yield sub, v, f"!{law.__name__}"
        elif dataclasses.is_dataclass(tp):
            yield from _leaves(value, tp, (*path, key))
        else:
            yield (*path, key), value, None


def _single_entry(path: tuple, value, tag: str | None) -> str:
    """The YAML text that sets only ``path`` (nested mappings, the controller's tag)."""
    import yaml

    value = [_as_number(v) for v in value] if isinstance(value, list) else _as_number(value)
    text = yaml.safe_dump({path[-1]: value}, default_flow_style=True).strip()
    for i, key in reversed(list(enumerate(path[:-1]))):
        if i == 0 and tag is not None:
            text = f"{tag} {text}"
        text = f"{{{key}: {text}}}"
    return text[1:-1] + "\n"


def _explain(data: dict, exc: Exception) -> str:
    """Names the offending field: each value is loaded on its own."""
    for path, value, tag in _leaves(data, Scenario, ()):
        try:
            yaml_load_typed(schema=_ScenarioYaml, data=_single_entry(path, value, tag))
        except Exception as fexc:
            note = f" ({tag})" if tag else ""
            return f"field '{'.'.join(path)}'{note} has a bad value {value!r}: {_first_line(fexc)}"
    return _first_line(exc)


def dump_scenario(scenario: Scenario) -> str:
    """YAML text of a scenario (loadable by :func:`load_scenario`)."""
    text = yaml_dump_typed(_to_twin(scenario))
    # Drake writes no tag for the union's first member; write it always, for the reader.
    tag = f"controller: !{type(scenario.controller).__name__}"
    return re.sub(r"^controller:(?=\n)", tag, text, count=1, flags=re.MULTILINE)


def paper_scenario_path() -> Path:
    """The shipped scenario of the paper's simulation (section 3.4)."""
    from mami_drake.resources import models_dir

    return models_dir() / "scenarios" / "paper.yaml"
