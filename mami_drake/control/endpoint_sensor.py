"""The end-point sensor: the end effector's planar pose (x, y, theta), measured at its own rate.

Motor-side encoders see the motors, not the tool: a compliant transmission's deflection, its
transmission error and whatever the macro robot's structure does between motor and plate are
invisible to them. An end-point sensor measures the plate itself. :class:`EndpointSensor`
models one as a sampled instrument:

- a sample period ``period`` (its rate);
- a latency ``latency``: the value a reader sees at a sample instant t_k was taken at
  t_k - latency (a whole number of periods, at least one: a reader updating at the same
  instant sees the sensor's state before the sensor's own update of that instant);
- white Gaussian noise per axis (``noise``: x, y [m], theta [rad]), from a counter-based
  generator: the noise of sample k is a function of (seed, k) alone, so a run is reproducible
  and independent of the order in which Contexts are evaluated;
- a resolution per axis: the reading is rounded to whole multiples of it;
- dropouts: windows of time in which the sensor delivers nothing (its ``valid`` output is 0
  and the last reading is held).

The defaults (:class:`EndpointSensorSettings`) are a three-axis plane-mirror laser
interferometer read at 10 kHz; docs/micro_stage.md argues each number from the instrument
classes' datasheets (capacitive gauges, interferometers, laser trackers).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from mami_drake.control.callbacks import weak
from mami_drake.mechanisms.base import PLANAR_TASK_DIM, ClosureError, MacroMicroMechanism

__all__ = ["EndpointSensor", "EndpointSensorSettings", "PoseKinematics", "NOISE_BLOCK"]

NOISE_BLOCK = 4096
"""Samples of noise drawn at once: block b holds the noise of samples [b B, (b + 1) B), drawn
from ``np.random.default_rng([seed, b])``, so sample k's noise depends on (seed, k) only."""


def _finite_nonneg(name: str, v) -> float:
    if isinstance(v, bool) or not (isinstance(v, (int, float)) and math.isfinite(v) and v >= 0):
        raise ValueError(f"{name} must be a non-negative finite number, got {v!r}")
    return float(v)


@dataclass(frozen=True)
class EndpointSensorSettings:
    """An end-point sensor's rate, latency, noise and resolution (defaults: docs/micro_stage.md).

    The class: a three-axis plane-mirror laser interferometer (two beams on a long x mirror
    give x and theta, one on a y mirror gives y), as on wafer and metrology stages, its
    electronics read at 10 kHz over a deterministic fieldbus.
    """

    period: float = 1e-4
    """Sample period [s] (10 kHz: the micro loop's rate)."""
    latency: float = 1e-4
    """Age of a reading when a same-instant reader sees it [s]: a whole number of periods,
    at least one (the interferometer's data age and the fieldbus transfer)."""
    noise: tuple[float, float, float] = (1e-6, 1e-6, 2e-6)
    """Standard deviation of white noise on (x [m], y [m], theta [rad]): 1 um, the air path's
    refractive-index turbulence over a ~0.3 m open beam path in a workshop (not the
    electronics' nanometre); theta from two beams 1 m apart."""
    resolution: tuple[float, float, float] = (1e-9, 1e-9, 1e-9)
    """Quantum of the reading on (x [m], y [m], theta [rad]): the interferometer's 1 nm
    interpolated fringe (theta: 1 nm over the 1 m beam spacing)."""
    dropouts: tuple[tuple[float, float], ...] = ()
    """Windows ((start [s], length [s]), ...) in which the sensor delivers nothing (a beam
    blocked): its ``valid`` output is 0 and its last reading is held."""

    def __post_init__(self):
        p = self.period
        if isinstance(p, bool) or not (isinstance(p, (int, float)) and math.isfinite(p) and p > 0):
            raise ValueError(f"endpoint_sensor.period must be a positive finite time [s], got {p!r}")
        lat = _finite_nonneg("endpoint_sensor.latency", self.latency)
        d = lat / p
        if round(d) < 1 or abs(d - round(d)) > 1e-9 * max(d, 1.0):
            raise ValueError(
                f"endpoint_sensor.latency {lat:g} s must be a whole number (>= 1) of sample periods "
                f"({p:g} s): a reader at a sample instant sees the reading of at least one period before"
            )
        for name in ("noise", "resolution"):
            v = getattr(self, name)
            try:
                arr = np.asarray(v, dtype=float)
            except (TypeError, ValueError):
                arr = np.full(1, np.nan)
            if arr.shape != (PLANAR_TASK_DIM,) or not np.all(np.isfinite(arr)) or np.any(arr < 0):
                raise ValueError(
                    f"endpoint_sensor.{name} must be 3 non-negative finite numbers (x [m], y [m], theta [rad]), "
                    f"got {v!r}"
                )
            object.__setattr__(self, name, tuple(float(x) for x in arr))
        windows = []
        for w in self.dropouts:
            try:
                start, length = (float(x) for x in w)
            except (TypeError, ValueError):
                raise ValueError(
                    f"endpoint_sensor.dropouts must be pairs (start [s], length [s]), got {w!r}"
                ) from None
            if not (math.isfinite(start) and start >= 0 and math.isfinite(length) and length > 0):
                raise ValueError(
                    f"endpoint_sensor.dropouts: a window needs start >= 0 and length > 0 (finite), got {w!r}"
                )
            windows.append((start, length))
        object.__setattr__(self, "dropouts", tuple(windows))

    @property
    def delay_samples(self) -> int:
        """The latency in sample periods (>= 1)."""
        return int(round(self.latency / self.period))

    def dropped(self, t: float) -> bool:
        """Whether the sensor delivers nothing for a sample taken at t (window edges to within
        1 ns, so sample times that carry rounding fall on the intended side)."""
        tol = 1e-9
        return any(start - tol <= t < start + length - tol for start, length in self.dropouts)

    def quantize(self, pose) -> np.ndarray:
        """The reading rounded to whole multiples of the resolution (per axis; 0: none)."""
        pose = np.asarray(pose, dtype=float)
        r = np.asarray(self.resolution)
        out = pose.copy()
        on = r > 0
        out[on] = np.round(pose[on] / r[on]) * r[on]
        return out


class PoseKinematics:
    """The actual task kinematics at a plant state, by the fastest path the mechanism has.

    Calls the mechanism's compiled step where it has one (one compiled call), else the
    Python :meth:`~mami_drake.mechanisms.base.MacroMicroMechanism.step`. Everything above the
    mechanism interface: it reads u = f(phi), G = [G_l G_s] and I*(phi) only.
    """

    def __init__(self, model: MacroMicroMechanism):
        self.model = model
        from mami_drake.kernels.mechanism import KernelUnavailable

        try:
            self.kernel = model.compiled_kernel()
        except KernelUnavailable:
            self.kernel = None

    def evaluate(self, plant_state, *, phi=None, phidot=None, scratch=None):
        """(u, G, I*) at the plant state (phi, phidot from it unless given; the state's passive
        coordinates warm-start the closure)."""
        model = self.model
        meas = model.measured(np.asarray(plant_state, dtype=float))
        phi = meas.phi if phi is None else np.asarray(phi, dtype=float)
        phidot = meas.phidot if phidot is None else np.asarray(phidot, dtype=float)
        if self.kernel is not None:
            nq = model.num_positions
            hint = self.kernel.hint_from_positions(np.asarray(plant_state, dtype=float)[:nq])
            out = self.kernel.step(phi, phidot, hint)
            if out["status"] == 0:
                m = model.task_dim
                return out["U"][:m].copy(), out["G_tilde"][:m].copy(), out["inertia"].copy()
        try:
            step = model.step(phi, phidot, meas.hint, scratch=scratch)
        except ClosureError as exc:
            raise exc.prefixed("end-point kinematics: ") from exc
        return step.actual.u.copy(), step.actual.G.copy(), step.inertia.copy()


class EndpointSensor(LeafSystem):
    """An end-point sensor of the end effector's planar pose (x, y, theta).

    .. pydrake_system::

        name: EndpointSensor
        input_ports:
        - state
        output_ports:
        - pose
        - valid
        - stamp
        - true_pose

    - ``state``: the plant's full state (q, v), link side (the truth the sensor sees).
    - ``pose`` (3): the reading of ``latency`` ago: true pose + noise, rounded to the
      resolution; during a dropout, the last delivered reading.
    - ``valid`` (1): 1 when ``pose`` is a fresh reading, 0 during a dropout.
    - ``stamp`` (1): when ``pose`` was taken [s] (during a dropout: the last delivered one's time;
      before the first sample: the start time less the latency).
    - ``true_pose`` (3): the noiseless pose at the last sample (for logs and checks only).

    State (discrete, updated every ``period`` from ``offset``): a first-in first-out buffer
    of the last ``delay_samples`` readings with their valid flags, the true pose of the last
    sample, and (a second state group) the buffer's time stamps. A reader updating at a sample
    instant t_k sees the reading taken at t_k - latency. The noise of sample k is drawn from
    ``default_rng([seed, k // NOISE_BLOCK])``
    (a pure function of the seed and k).

    Args:
        settings: rate, latency, noise, resolution, dropouts.
        model: the mechanism (its kinematics give the true pose).
        seed: the noise's seed.
        offset: the first sample time [s].
        initial_pose: the reading the buffer holds before the first sample (default: the
            mechanism's home pose).
    """

    def __init__(
        self,
        *,
        settings: EndpointSensorSettings,
        model: MacroMicroMechanism,
        seed: int = 0,
        offset: float = 0.0,
        initial_pose=None,
    ):
        super().__init__()
        if not isinstance(settings, EndpointSensorSettings):
            raise ValueError(f"settings must be EndpointSensorSettings, got {settings!r}")
        if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
        self.settings = settings
        self.model = model
        self.seed = int(seed)
        self.offset = _finite_nonneg("offset", offset)
        self._kin = PoseKinematics(model)
        m = PLANAR_TASK_DIM
        D = settings.delay_samples
        self._D = D
        u0 = np.asarray(model.home_pose if initial_pose is None else initial_pose, dtype=float)
        # Buffer: D rows of (pose (3), valid (1)), newest first; then the true pose (3).
        init = np.concatenate([np.tile(np.concatenate([u0, [1.0]]), D), u0])
        self._state = self.DeclareDiscreteState(init)
        # The readings' time stamps, newest first (a group of its own: the readings' layout is unchanged).
        self._stamps = self.DeclareDiscreteState(np.full(D, self.offset - settings.latency))
        self._noise_block = {}
        self.state_input = self.DeclareVectorInputPort("state", model.num_positions + model.num_velocities)
        self._scratch = self.DeclareCacheEntry(
            "model_scratch",
            ValueProducer(allocate=lambda: AbstractValue.Make(model.make_scratch()), calc=lambda c, v: None),
            {self.nothing_ticket()},
        )
        self.DeclarePeriodicDiscreteUpdateEvent(settings.period, self.offset, weak(self._update))
        self.DeclareInitializationDiscreteUpdateEvent(weak(self._initialize))
        ticket = {self.discrete_state_ticket(self._state)}
        last = 4 * (D - 1)
        self.pose_output = self.DeclareVectorOutputPort(
            "pose", BasicVector(m), lambda c, o: o.SetFromVector(self._buffer(c)[last : last + m]), ticket
        )
        self.valid_output = self.DeclareVectorOutputPort(
            "valid", BasicVector(1), lambda c, o: o.SetAtIndex(0, self._buffer(c)[last + m]), ticket
        )
        self.stamp_output = self.DeclareVectorOutputPort(
            "stamp", BasicVector(1),
            lambda c, o: o.SetAtIndex(0, c.get_discrete_state(self._stamps).value()[D - 1]),
            {self.discrete_state_ticket(self._stamps)},
        )
        self.true_pose_output = self.DeclareVectorOutputPort(
            "true_pose", BasicVector(m), lambda c, o: o.SetFromVector(self._buffer(c)[4 * D : 4 * D + m]), ticket
        )

    def _buffer(self, context) -> np.ndarray:
        return context.get_discrete_state(self._state).value()

    def noise(self, k: int) -> np.ndarray:
        """The noise of sample k (3): a function of (seed, k) alone."""
        b, i = divmod(int(k), NOISE_BLOCK)
        block = self._noise_block.get(b)
        if block is None:
            rng = np.random.default_rng([self.seed, b])
            block = rng.standard_normal((NOISE_BLOCK, PLANAR_TASK_DIM))
            self._noise_block = {b: block}  # one block kept: samples come in order
        return block[i] * np.asarray(self.settings.noise)

    def sample_index(self, t: float) -> int:
        return int(round((t - self.offset) / self.settings.period))

    def reading(self, t: float, true_pose, previous_pose) -> tuple[np.ndarray, float]:
        """(reading, valid) of a sample taken at t of ``true_pose``; during a dropout the
        previous reading with valid 0."""
        if self.settings.dropped(t):
            return np.asarray(previous_pose, dtype=float), 0.0
        k = self.sample_index(t)
        return self.settings.quantize(np.asarray(true_pose, dtype=float) + self.noise(k)), 1.0

    def _true_pose(self, context) -> np.ndarray:
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        u, _, _ = self._kin.evaluate(self.state_input.Eval(context), scratch=scratch)
        return u

    def _update(self, context, discrete_state) -> None:
        buf = self._buffer(context)
        D = self._D
        u = self._true_pose(context)
        reading, valid = self.reading(context.get_time(), u, buf[0:3])
        new = np.empty_like(buf)
        new[4:4 * D] = buf[0:4 * (D - 1)]
        new[0:3] = reading
        new[3] = valid
        new[4 * D:] = u
        discrete_state.get_mutable_vector(self._state).SetFromVector(new)
        stamps = context.get_discrete_state(self._stamps).value()
        fresh = np.empty(D)
        fresh[1:] = stamps[:D - 1]
        # A dropout delivers the previous reading: its stamp too.
        fresh[0] = context.get_time() if valid else stamps[0]
        discrete_state.get_mutable_vector(self._stamps).SetFromVector(fresh)

    def _initialize(self, context, discrete_state) -> None:
        """Before the first sample the buffer holds the initial state's true pose (a
        sensor that was running at rest before t = 0, without noise)."""
        u = self._true_pose(context)
        D = self._D
        discrete_state.get_mutable_vector(self._state).SetFromVector(
            np.concatenate([np.tile(np.concatenate([u, [1.0]]), D), u])
        )
        # Readings of a sensor running at rest before the start: one per period before it.
        t0 = context.get_time()
        discrete_state.get_mutable_vector(self._stamps).SetFromVector(
            t0 - self.settings.period * np.arange(1, D + 1))
