"""The scenario's end-point group: the end-point sensor, the loops on it and the macro compensation.

A scenario's ``endpoint`` (:class:`EndpointConfig`) describes everything between the 1 kHz law
and the plant that the end-point sensor makes possible, one Drake-style config each, loaded
from YAML with the rest of the scenario (``yaml_load_typed``; docs/scenario.md)::

    endpoint:
      sensor: {enabled: true, noise: [1.0e-6, 1.0e-6, 2.0e-6]}
      compensation: {enabled: true}
      centering: {enabled: true, bandwidth: 1.0}
      loop: {enabled: true, joints: micro, bandwidth: 50.0}

- ``sensor``: the end-point sensor (:class:`~mami_drake.control.endpoint_sensor.EndpointSensorSettings`),
  a system on the plant's side: the controller sees only its time-stamped, validity-flagged pose.
- ``compensation``: the macro joints' deflection, friction and rotor feed-forward from a nominal
  actuation file (:class:`~mami_drake.control.macro_compensation.MacroCompensation`).
- ``centering``: a slow macro end-point loop on the virtual end effector that re-centres the
  micro stage (an :class:`~mami_drake.control.micro_loop.EndpointLoop` before ``loop``).
- ``loop``: the last loop before the plant: the 10 kHz micro loop of the macro-micro pair (b), or
  the macro robot's own end-point loop (a), with the cancellation of the gears' transmission
  error (``transmission_error_cancellation``).

The fields of each loop are those of
:class:`~mami_drake.control.micro_loop.EndpointLoopSettings` (documented there once), with
``correction`` for its ``enabled`` (False: the loop passes the law's torque through) and the
harmonics taken from the nominal actuation file; ``enabled`` here says whether the loop exists.
The configs are mutable (the loader fills them in place); :meth:`EndpointConfig.check` runs
the settings' own checks and the checks across the group, naming each field by its path.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path

__all__ = [
    "CompensationConfig",
    "EndpointConfig",
    "JointServoConfig",
    "EndpointLoopConfig",
    "EndpointSensorConfig",
    "centering_defaults",
]


@dataclass
class EndpointSensorConfig:
    """The end-point sensor (a three-axis interferometer; the fields of
    :class:`~mami_drake.control.endpoint_sensor.EndpointSensorSettings`, where each is argued)."""

    enabled: bool = False
    """Whether the run has an end-point sensor (needed by every end-point loop)."""
    period: float = 1e-4
    """Sample period [s] (10 kHz)."""
    latency: float = 1e-4
    """Age of a reading when a same-instant reader sees it [s]: a whole number (>= 1) of periods."""
    noise: list[float] = field(default_factory=lambda: [1e-6, 1e-6, 2e-6])
    """Standard deviation of white noise on (x [m], y [m], theta [rad])."""
    resolution: list[float] = field(default_factory=lambda: [1e-9, 1e-9, 1e-9])
    """Quantum of the reading on (x [m], y [m], theta [rad]); 0: none."""
    seed: int | None = None
    """Seed of the sensor's noise; None: the scenario's ``seed``."""
    dropouts: list[list[float]] = field(default_factory=list)
    """Windows [[start [s], length [s]], ...] in which the sensor delivers nothing (a beam blocked)."""

    def settings(self):
        """The sensor's :class:`~mami_drake.control.endpoint_sensor.EndpointSensorSettings`."""
        from mami_drake.control.endpoint_sensor import EndpointSensorSettings

        return EndpointSensorSettings(
            period=self.period, latency=self.latency, noise=tuple(self.noise), resolution=tuple(self.resolution),
            dropouts=tuple(tuple(w) for w in self.dropouts),
        )


@dataclass
class EndpointLoopConfig:
    """An end-point loop (the fields of :class:`~mami_drake.control.micro_loop.EndpointLoopSettings`,
    where each is argued; defaults: the micro loop)."""

    enabled: bool = False
    """Whether the loop exists."""
    joints: str = "micro"
    """"micro" (the micro loop of the pair) or "macro" (the macro robot's own loop)."""
    track: str = "plate"
    """"plate" (the measured pose) or "virtual" (the virtual end effector f(phi_l, phi_s0), Eq. 13)."""
    period: float = 1e-4
    """Sample period [s] (10 kHz)."""
    bandwidth: float = 40.0
    """omega_c / 2 pi [Hz] of the error dynamics' double pole."""
    damping: float = 1.0
    """zeta of the error dynamics."""
    observer_ratio: float = 3.0
    """omega_o / omega_c of the disturbance observer's triple pole."""
    model_period: float = 1e-3
    """How often the model (G, I* at the encoders) is refreshed [s]: the law's control period."""
    stroke_fraction: float = 0.8
    """Usable fraction of each micro joint's range about nominal."""
    barrier_bandwidth: float = 200.0
    """[Hz] of the barrier holding a micro joint at its usable stroke."""
    lock_micro: bool = False
    """Hold the micro joints at nominal (a macro loop): by a joint servo, or by the plant's weld."""
    lock_bandwidth: float = 200.0
    """[Hz] of that joint servo."""
    lock_servo: bool = True
    """With ``lock_micro``: the servo holds them (True) or the plant's weld does (False)."""
    offset_filter_time: float = 5e-3
    """[s] of the low-pass on the offset (reading - encoder pose) kept through a dropout."""
    command_filter: float = 0.0
    """[Hz] of a low-pass on the loop's task-acceleration command; 0: none."""
    transmission_error_cancellation: bool = True
    """Cancel the harmonics of the macro gears' transmission error that the nominal actuation
    file names (their phase from the encoders, amplitude and phase learnt at the plate); none
    without a compensation file."""
    harmonic_time: float = 0.05
    """tau [s] of each harmonic's learnt amplitude."""
    harmonic_min_frequency: float = 10.0
    """f_min [Hz]: a harmonic is cancelled only above it (faded in from f_min to 2 f_min)."""
    harmonic_displacement: bool = False
    """Learn each harmonic as a displacement at the plate and keep cancelling it through a
    velocity reversal (an option: docs/micro_stage.md section 7)."""
    harmonic_acceleration_time: float = 0.01
    """[s] of the low-pass on the encoder's rate difference (the displacement form's psi'')."""
    extra_harmonics: list[float] = field(default_factory=list)
    """Harmonics [cycles per motor turn] cancelled on every compliant macro gear besides those the
    nominal file names, e.g. [1.0]: once per wave-generator turn (its eccentricity, inside a
    datasheet's accuracy figure but not in the shipped files); []: none."""
    correction: bool = True
    """False: the loop adds no correction (the law's torque passes through, with the micro lock)."""

    def settings(self, harmonics=()):
        """The loop's :class:`~mami_drake.control.micro_loop.EndpointLoopSettings` with ``harmonics``."""
        from mami_drake.control.micro_loop import EndpointLoopSettings

        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name not in ("enabled", "correction", "transmission_error_cancellation", "extra_harmonics")}
        return EndpointLoopSettings(**values, enabled=self.correction,
                                    harmonics=tuple(harmonics) if self.transmission_error_cancellation else ())


def centering_defaults() -> EndpointLoopConfig:
    """The centring loop's defaults: on the macro joints, tracking the virtual end effector with
    the micro joints seen as stiff (welded robot's mobility), at 1 Hz, below the macro
    transmissions' ~20 Hz torsional mode (docs/micro_stage.md section 5)."""
    return EndpointLoopConfig(joints="macro", track="virtual", lock_micro=True, lock_servo=False, bandwidth=1.0,
                              transmission_error_cancellation=False)


@dataclass
class CompensationConfig:
    """The macro compensation (:class:`~mami_drake.control.macro_compensation.MacroCompensation`):
    the encoders corrected for the deflection the nominal stiffness predicts, and the nominal
    friction and rotor-inertia feed-forward to the loops."""

    enabled: bool = False
    """Whether the controller has it (needs ``endpoint.loop``: it reads the torque the loop applies)."""
    actuation: str | None = None
    """The controller's nominal actuation file; None: the plant's (``plant.actuation``)."""
    stiffness_scale: float = 1.0
    """The nominal stiffness over the file's (a model error: 1.3 is a model 30 % stiff)."""
    rotor_feedback: bool = False
    """The rotor term on the law's commanded acceleration (True) or the desired one (False)."""
    observer_ratio: float | None = None
    """A motor-side disturbance observer at this fraction of each joint's first mode; None: off."""


@dataclass
class JointServoConfig:
    """A motor-side position loop on chosen macro joints
    (:class:`~mami_drake.control.joint_servo.JointServo`, where each field is argued): the loop an
    industrial drive runs on its encoder, for a joint whose friction the law's task-space
    stiffness cannot hold (docs/micro_stage.md section 6)."""

    joints: list[str] = field(default_factory=list)
    """The model's actuator names of the joints with a loop; []: none (the default)."""
    ratio: float = 0.25
    """Each loop's bandwidth over its joint's first torsional mode on K1."""
    damping: float = 0.7
    """Each loop's damping ratio."""

    def settings(self, period: float):
        from mami_drake.control.joint_servo import JointServoSettings

        return JointServoSettings(joints=tuple(self.joints), ratio=self.ratio, damping=self.damping, period=period)


@dataclass
class EndpointConfig:
    """The end-point sensor and what the controller builds on it (module docstring)."""

    sensor: EndpointSensorConfig = field(default_factory=EndpointSensorConfig)
    compensation: CompensationConfig = field(default_factory=CompensationConfig)
    centering: EndpointLoopConfig = field(default_factory=centering_defaults)
    loop: EndpointLoopConfig = field(default_factory=EndpointLoopConfig)
    servo: JointServoConfig = field(default_factory=JointServoConfig)

    @property
    def active(self) -> bool:
        """Whether the run has an end-point sensor (and so the end-point stage)."""
        return self.sensor.enabled

    def check(self, *, control_period: float) -> None:
        """The group's checks, each naming its field by path (``endpoint.loop.bandwidth``).

        Raises:
            ValueError: a bad value, or a part without the part it needs.
        """
        _check_bool("endpoint.sensor.enabled", self.sensor.enabled)
        if self.sensor.seed is not None and (isinstance(self.sensor.seed, bool) or not isinstance(self.sensor.seed, int)
                                             or not 0 <= self.sensor.seed < 2**63):
            raise ValueError(f"endpoint.sensor.seed must be a non-negative integer or null, got {self.sensor.seed!r}")
        for w in self.sensor.dropouts:
            if not (isinstance(w, list | tuple) and len(w) == 2):
                raise ValueError(f"endpoint.sensor.dropouts must be pairs [start [s], length [s]], got {w!r}")
        _named("endpoint.sensor", "endpoint_sensor", self.sensor.settings)
        sensor = self.sensor
        if sensor.latency > MAX_LATENCY:
            raise ValueError(f"endpoint.sensor.latency {sensor.latency:g} s is above {MAX_LATENCY:g} s (a reading that "
                             "old is no end-point measurement)")
        for name in ("noise", "resolution"):
            worst = max(getattr(sensor, name))
            if worst > MAX_SENSOR_ERROR:
                raise ValueError(f"endpoint.sensor.{name} {worst:g} is above {MAX_SENSOR_ERROR:g} (m or rad): a sensor "
                                 "that coarse measures nothing")
        for name in ("loop", "centering"):
            loop = getattr(self, name)
            for h in loop.extra_harmonics:
                if isinstance(h, bool) or not (isinstance(h, int | float) and 0 < h <= 100):
                    raise ValueError(f"endpoint.{name}.extra_harmonics must be cycles per motor turn in (0, 100], "
                                     f"got {h!r}")
            for flag in ("enabled", "correction", "transmission_error_cancellation", "harmonic_displacement"):
                _check_bool(f"endpoint.{name}.{flag}", getattr(loop, flag))
            _check_poles(f"endpoint.{name}", loop)
            _named(f"endpoint.{name}", "endpoint_loop", loop.settings)
        c = self.compensation
        _check_bool("endpoint.compensation.enabled", c.enabled)
        _check_bool("endpoint.compensation.rotor_feedback", c.rotor_feedback)
        s = c.stiffness_scale
        if isinstance(s, bool) or not (isinstance(s, int | float) and 1.0 / MAX_MODEL_FACTOR <= s <= MAX_MODEL_FACTOR):
            raise ValueError(f"endpoint.compensation.stiffness_scale must be a factor in [{1 / MAX_MODEL_FACTOR:g}, "
                             f"{MAX_MODEL_FACTOR:g}], got {s!r}")
        if c.observer_ratio is not None and not (isinstance(c.observer_ratio, int | float)
                                                 and 0 < c.observer_ratio < float("inf")):
            raise ValueError(f"endpoint.compensation.observer_ratio must be a positive number or null, "
                             f"got {c.observer_ratio!r}")
        if c.actuation is not None and not (isinstance(c.actuation, str) and c.actuation):
            raise ValueError(f"endpoint.compensation.actuation must be a file path or null, got {c.actuation!r}")
        if c.actuation is not None and c.actuation != "ideal" and not Path(c.actuation).is_file():
            raise ValueError(f"endpoint.compensation.actuation: actuation file not found: {c.actuation}")
        if c.observer_ratio is not None and not c.rotor_feedback:
            raise ValueError("endpoint.compensation.observer_ratio needs endpoint.compensation.rotor_feedback: true")
        if not isinstance(self.servo.joints, list | tuple):
            raise ValueError(f"endpoint.servo.joints must be a list of actuator names, got {self.servo.joints!r}")
        self.servo.settings(control_period)
        if self.servo.joints and not c.enabled:
            raise ValueError("endpoint.servo.joints needs endpoint.compensation (its loop reads the "
                             "deflection-corrected encoders and the nominal actuation's rotor and stiffness)")
        uses = [name for name, on in (("loop", self.loop.enabled), ("centering", self.centering.enabled),
                                      ("compensation", c.enabled)) if on]
        if uses and not self.sensor.enabled:
            raise ValueError(f"endpoint.{uses[0]} needs the end-point sensor (endpoint.sensor.enabled: true)")
        if self.centering.enabled and not self.loop.enabled:
            raise ValueError("endpoint.centering needs the end-point loop it runs before (endpoint.loop.enabled: true)")
        if c.enabled and not self.loop.enabled:
            raise ValueError("endpoint.compensation needs an end-point loop (endpoint.loop.enabled: true): it feeds "
                             "the loop's friction feed-forward and reads the torque the loop applies")
        for name in ("loop", "centering"):
            loop = getattr(self, name)
            if loop.enabled and abs(loop.model_period - control_period) > 1e-12:
                raise ValueError(
                    f"endpoint.{name}.model_period {loop.model_period:g} s must be the law's control period "
                    f"{control_period:g} s (the estimator regresses on the loop's period mean torque)"
                )


MAX_LATENCY = 1.0
"""[s] The oldest reading the sensor may deliver."""
MAX_SENSOR_ERROR = 1.0
"""[m, rad] The largest noise or resolution accepted on an axis."""
MAX_MODEL_FACTOR = 100.0
"""The largest factor (and 1 over the smallest) of a model error (``stiffness_scale``)."""
MAX_DAMPING = 100.0
"""The largest damping ratio zeta of a loop's error dynamics accepted."""


def _check_poles(where: str, loop: EndpointLoopConfig) -> None:
    """Each pole the sampled loop places, by the field that sets it: omega h < 1 at its period
    (the settings' own check names only the fastest), and a damping ratio below MAX_DAMPING."""
    import math

    h = loop.period
    if not (isinstance(h, int | float) and not isinstance(h, bool) and math.isfinite(h) and h > 0):
        return  # the settings' own check names it
    if h > MAX_LATENCY:
        raise ValueError(f"{where}.period {h:g} s is above {MAX_LATENCY:g} s (an end-point loop samples the sensor)")
    for name, hz in (("bandwidth", loop.bandwidth * loop.observer_ratio), ("barrier_bandwidth", loop.barrier_bandwidth),
                     ("lock_bandwidth", loop.lock_bandwidth), ("command_filter", loop.command_filter)):
        if isinstance(hz, int | float) and math.isfinite(hz) and 2 * math.pi * hz * h >= 1.0:
            which = "bandwidth x observer_ratio" if name == "bandwidth" else name
            raise ValueError(f"{where}.{name}: the pole at {hz:g} Hz ({which}) must satisfy omega h < 1 at the "
                             f"{1 / h:g} Hz rate: the sampled loop cannot place it")
    z = loop.damping
    if isinstance(z, int | float) and math.isfinite(z) and z > MAX_DAMPING:
        raise ValueError(f"{where}.damping {z:g} is above {MAX_DAMPING:g} (an error that never moves)")
    mp = loop.model_period
    if isinstance(mp, int | float) and math.isfinite(mp) and mp > MAX_LATENCY:
        raise ValueError(f"{where}.model_period {mp:g} s is above {MAX_LATENCY:g} s (the model must follow the motion)")


def _check_bool(name: str, v) -> None:
    if not isinstance(v, bool):
        raise ValueError(f"{name} must be true or false, got {v!r}")


def _named(where: str, own: str, make) -> None:
    """Runs a settings class's own checks (``make()``), its message's ``own.`` prefix replaced by ``where.``."""
    try:
        make()
    except (ValueError, TypeError) as exc:
        text = str(exc).strip().splitlines()[0]
        text = text.replace(f"{own}.", f"{where}.").replace(f"{own}:", f"{where}:")
        if not text.startswith(where):
            text = f"{where}: {text}"
        raise ValueError(text) from None
