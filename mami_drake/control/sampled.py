"""The sampled controller: one evaluation per control period, its torque held, in one call.

:class:`SampledMamiController` is what a robot's 1 kHz loop runs: at each control instant
it reads the measured state and the desired motion, runs the payload estimator (when the
law has one), the law (at the middle of the hold, with hold compensation), and stores the
torque and every logged quantity in its discrete state, which its output ports read in C++.
So a period costs one Python call (the update event), and that call is one compiled
call (:func:`mami_drake.control.period.compiled_period`) where the mechanism and the law
have one.

The same system runs the Python path (``backend="python"``): the
:class:`~mami_drake.control.system.MamiController` computation and
:meth:`~mami_drake.control.estimation.PayloadEstimator.sample` on the mechanism's Drake model,
in the same wiring. The law, the estimator, the encoders and the observer are the same
functions on both paths (each written once); only the mechanism's model differs (Drake's on
the Python path, the compiled kernel's on the other), so the two are compared in tests at
1e-12, and a law or a mechanism without a compiled form still runs. A law without one says so
once per process (a :class:`LawNotCompiled` warning).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
import weakref

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import LeafSystem, ValueProducer

from mami_drake.control.callbacks import weak
from mami_drake.control.estimation import estimator_endpoint_slot, estimator_torque_slot
from mami_drake.control.observer import observe, observer_constants, observer_model_terms, observer_torque_slot
from mami_drake.control.system import MamiController
from mami_drake.kernels.jit import OK
from mami_drake.mechanisms.base import ClosureError, MacroMicroMechanism

__all__ = ["SampledMamiController", "BACKENDS", "KernelFailure", "LawNotCompiled"]

BACKENDS = ("compiled", "python")


class LawNotCompiled(UserWarning):
    """A registered law has no compiled kernel: its controllers run the Python path."""


_WARNED: set = set()


def _warn_not_compiled(settings) -> None:
    name = settings.name
    if name not in _WARNED:
        _WARNED.add(name)
        warnings.warn(f"the {name!r} law has no compiled kernel (its settings class has no `kernel`); its "
                      "controllers run the Python path (docs/compiled_kernels.md)",
                      LawNotCompiled, stacklevel=4)


def resolve_regression(settings, *, endpoint: bool):
    """``settings`` with its payload estimator's ``regression`` "auto" resolved: "endpoint" where the
    controller takes an end-point loop's torque (``endpoint``), else "encoders" (a copy; the
    settings unchanged otherwise, and for a law without an estimator)."""
    est = settings.estimator if settings.estimates_payload else None
    if est is None or est.regression != "auto":
        return settings
    return dataclasses.replace(settings, estimator=dataclasses.replace(est, regression="endpoint" if endpoint
                                                                       else "encoders"))


class KernelFailure(RuntimeError):
    """The compiled kernel reported a failure that the Python reference does not reproduce."""


class SampledMamiController(LeafSystem):
    """A registered law sampled at the control period, with its torque held.

    .. pydrake_system::

        name: SampledMamiController
        input_ports:
        - state
        - desired
        - desired_ahead (with hold compensation)
        - encoder_noise (with encoder noise)
        - applied_torque (applied_torque_input)
        - endpoint_regression (the estimator's "endpoint" regression)
        output_ports:
        - actuation
        - diagnostics

    Ports:
        state: the plant's full state (q, v); only phi, phidot are read (a robot measures its
            actuated joints); the passive coordinates warm-start the closure.
        desired: (u_d, u_d_dot, u_d_ddot) at the control instant (3 task_dim).
        desired_ahead: the same at the middle of the hold (hold compensation only).
        encoder_noise: the encoders' angle noise [rad] (n_phi; with ``sensors.noise`` > 0 only).
        applied_torque: the torque the plant received over the last period (an end-point loop's
            ``period_torque``), which the estimator regresses on ("encoders" regression).
        endpoint_regression: an end-point loop's ``payload_regression`` (4 n_phi + 1), which the
            estimator regresses on with its ``regression`` "endpoint", or "auto" with
            ``applied_torque_input`` (EstimatorSettings.regression).
        actuation: the held torque, clipped to :attr:`torque_limits` (what the actuators
            receive), in the plant's actuator order (n_phi): ``actuation[i]`` drives
            ``phi[actuator_phi_indices[i]]`` (:attr:`actuator_phi_indices`; the parallel
            mechanism's and a chain's actuator order is phi's, a model file's may not be).
        diagnostics: every logged quantity of the last evaluation, in
            :attr:`diagnostics_layout` order (as MamiController's ``diagnostics``); its
            ``torque`` is the law's command in phi order, before the clipping.

    Outside a simulator (a robot's loop): fix the inputs in a context, call
    ``ExecuteInitializationEvents`` once, then each period ``CalcForcedDiscreteVariableUpdate``
    (the same update as the periodic event) and ``SetDiscreteState``; read ``actuation``.
    :func:`mami_drake.controller.make_controller` builds it for a scenario.

    State (discrete, updated once per period at ``offset + k period``): the held actuation,
    the diagnostics and the estimator's memory (the law's only memory). A result depends on
    the Context alone; the Python path's plant contexts live in a cache entry per Context.

    Args:
        settings: the law's settings; model: the controller's model (nominal payload);
        true_model: the plant's model (oracle bounds only).
        period: the control period [s]; offset: the first sample time [s].
        hold: hold compensation's hold duration [s], or None (no compensation).
        backend: "compiled" (the kernel; the Python path when the mechanism or the law has
            none, see :attr:`backend`) or "python".
        initial_desired: the desired motion at which the held value before the first sample
            is evaluated (at initialization, at the initial state); None: the desired input.
        forced_at_samples: None: a forced update (``CalcForcedDiscreteVariableUpdate``) always
            updates; a time [s] below half the period: only at the instants offset + j period
            within it (the law inside a faster controller forced at every one of its samples).
    """

    def __init__(
        self,
        *,
        settings,
        model: MacroMicroMechanism,
        true_model: MacroMicroMechanism | None = None,
        period: float,
        offset: float = 0.0,
        hold: float | None = None,
        backend: str = "compiled",
        initial_desired=None,
        torque_limits=None,
        sensors=None,
        applied_torque_input: bool = False,
        forced_at_samples: float | None = None,
    ):
        super().__init__()
        from mami_drake.control.sensors import Sensors

        observed = sensors is not None and isinstance(sensors, Sensors) and sensors.velocity == "observer"
        settings = resolve_regression(settings, endpoint=bool(applied_torque_input) and not observed)
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
        if not (isinstance(period, (int, float)) and math.isfinite(period) and period > 0):
            raise ValueError(f"period must be a positive finite time [s], got {period!r}")
        if not (isinstance(offset, (int, float)) and math.isfinite(offset) and offset >= 0):
            raise ValueError(f"offset must be a non-negative finite time [s], got {offset!r}")
        self.model = model
        self.settings = settings
        self.period = float(period)
        self.hold = hold
        # The reference computation (not added to any diagram: its compute() is called).
        self.reference = MamiController(settings=settings, model=model, true_model=true_model, hold=hold)
        self.diagnostics_layout = self.reference.diagnostics_layout
        self.estimator = None
        if settings.estimates_payload:
            self.estimator = settings.make_estimator(model, period=self.period)
        n = model.n_phi
        self._n = n
        self._actuator_phi = np.asarray(model.actuator_phi_indices)
        limits = np.full(n, np.inf) if torque_limits is None else np.asarray(torque_limits, dtype=float)
        if limits.shape != (n,) or np.any(np.isnan(limits)) or np.any(limits <= 0):
            raise ValueError(f"torque_limits must be {n} positive numbers (inf: none), got {torque_limits!r}")
        self.torque_limits = limits
        """Each actuator's limit in phi's order: ``actuation`` is the torque clipped to it (the
        saturation is inside this system), and the estimator regresses on that clipped torque
        (anti-windup). The law itself commands unclipped (the logged ``torque``); the hold
        compensation's prediction uses the commanded torque."""
        self.actuator_phi_indices = self._actuator_phi.copy()
        """actuation[i] is the torque of phi[actuator_phi_indices[i]]."""
        self.sensors = Sensors() if sensors is None else sensors
        if not isinstance(self.sensors, Sensors):
            raise ValueError(f"sensors must be Sensors, got {sensors!r}")
        # Memory: [the estimator's (6 + 3 n)] [the sensors' (Sensors.memory_size)], at least one entry.
        self._estimator_size = 0 if self.estimator is None else self.estimator.memory_size
        self._sensor_at = self._estimator_size
        sensor_size = self.sensors.memory_size(n) if self.sensors.active else 0
        self._observer = None
        """The observer's constants (control.observer.observer_constants), or None."""
        if self.sensors.velocity == "observer":
            self._observer = observer_constants(self.sensors.observer, self.sensors.quantum, self.sensors.noise,
                                                self.period, float(model.payload_mass), n)
        self.memory_size = max(1, self._estimator_size + sensor_size)
        self.kernel = None
        self.kernel_unavailable_reason = None
        if backend == "compiled":
            self._build_kernel(settings, model, true_model, hold)
        self.backend = "compiled" if self.kernel is not None else "python"
        """The path actually run: "python" when ``backend="python"`` or no kernel exists
        (:attr:`kernel_unavailable_reason` says why)."""
        m = model.task_dim
        nx = model.num_positions + model.num_velocities
        self.state_input = self.DeclareVectorInputPort("state", nx)
        self.desired_input = self.DeclareVectorInputPort("desired", 3 * m)
        self.desired_ahead_input = None
        if hold is not None:
            self.desired_ahead_input = self.DeclareVectorInputPort("desired_ahead", 3 * m)
        size = sum(s for _, s in self.diagnostics_layout)
        self.applied_torque_input = None
        if applied_torque_input and self.estimator is not None and self._observer is None:
            # The torque the plant received over the last period (phi order), when a faster
            # stage after this one adds to it (control/micro_loop.py): the estimator regresses
            # on it instead of on this law's own clipped command.
            self.applied_torque_input = self.DeclareVectorInputPort("applied_torque", n)
        self.endpoint_regression_input = None
        if self.estimator is not None and self.estimator.endpoint:
            if self._observer is not None:
                raise ValueError("the estimator's 'endpoint' regression does not run with the velocity observer "
                                 "(it estimates the payload itself, docs/observer.md)")
            # The end-point loop's regression sample (control/micro_loop.py step 7): the estimator
            # regresses on it instead of on the encoders (EstimatorSettings.regression).
            self.endpoint_regression_input = self.DeclareVectorInputPort("endpoint_regression", 4 * n + 1)
        self.encoder_noise_input = None
        if self.sensors.noise > 0:
            self.encoder_noise_input = self.DeclareVectorInputPort("encoder_noise", n)
        self._actuation_state = self.DeclareDiscreteState(n)
        self._diagnostics_state = self.DeclareDiscreteState(size)
        self._memory_state = self.DeclareDiscreteState(self.memory_size)
        self._actuation_index = int(self._actuation_state)
        self._diagnostics_index = int(self._diagnostics_state)
        self._memory_index = int(self._memory_state)
        self._scratch = self.DeclareCacheEntry(
            "model_scratch",
            ValueProducer(allocate=lambda: AbstractValue.Make(model.make_scratch()), calc=lambda c, v: None),
            {self.nothing_ticket()},
        )
        self._fast_update = None if self.kernel is None else self._compiled_update()
        self.DeclarePeriodicDiscreteUpdateEvent(self.period, float(offset), weak(self._update))
        # The same update on demand, for a loop that is not Drake's Simulator (a robot's). Inside a
        # faster controller that forces every update of its own samples (an end-point stage's
        # 10 kHz loop), only at this law's own instants offset + j period (within
        # forced_at_samples [s]: the two clocks' rounding) and held in between.
        if forced_at_samples is not None and not (0.0 < float(forced_at_samples) < 0.5 * self.period):
            raise ValueError(f"forced_at_samples must be in (0, period / 2), got {forced_at_samples!r}")
        self.forced_at_samples = None if forced_at_samples is None else float(forced_at_samples)
        self._offset = float(offset)
        self.DeclareForcedDiscreteUpdateEvent(weak(self._forced_update))
        # The held value over [0, offset) is the law at the initial state (an initialization
        # event, so it also holds in contexts that Drake's RandomSimulation resets).
        self._initial_desired = None if initial_desired is None else np.array(initial_desired, dtype=float)
        self.DeclareInitializationDiscreteUpdateEvent(weak(self._initialize))
        self.actuation_output = self.DeclareStateOutputPort("actuation", self._actuation_state)
        self.diagnostics_output = self.DeclareStateOutputPort("diagnostics", self._diagnostics_state)

    def _build_kernel(self, settings, model, true_model, hold) -> None:
        from mami_drake.control.laws.base import KernelLaw
        from mami_drake.control.period import compiled_period, pack_controller
        from mami_drake.kernels.mechanism import KernelUnavailable

        spec = type(settings).kernel
        law = self.reference.law
        if spec is None or not (isinstance(law, KernelLaw) and law.function is spec.function):
            # No kernel, or a law built otherwise (e.g. a plug-in subclass with its own build).
            self.kernel_unavailable_reason = f"no compiled kernel for the {settings.name!r} law"
            _warn_not_compiled(settings)
            return
        try:
            mech = model.compiled_kernel()
        except KernelUnavailable as exc:
            self.kernel_unavailable_reason = str(exc)
            return
        LF, LI = pack_controller(
            settings, model, true_model=true_model, hold=hold, period=self.period,
            torque_limits=self.torque_limits, sensors=self.sensors, sensor_at=self._sensor_at,
        )
        self.kernel = (mech.MF, mech.MI, LF, LI)
        self._control_period_into = compiled_period(type(settings))

    def diagnostics_slices(self) -> dict[str, slice]:
        """Name -> slice of the ``diagnostics`` vector."""
        return self.reference.diagnostics_slices()

    # ------------------------------------------------------------------ one period
    def compute_period(self, t, plant_state, desired, desired_ahead=None, memory=None, *, scratch=None, noise=None):
        """One control period: (actuation, diagnostics, new memory), by :attr:`backend`.

        Args:
            memory: the estimator's memory (zeros: nothing seen yet; None: zeros).
        """
        memory = np.zeros(self.memory_size) if memory is None else np.asarray(memory, dtype=float)
        if self.kernel is not None:
            from mami_drake.control.period import control_period

            MF, MI, LF, LI = self.kernel
            xs = np.asarray(plant_state, dtype=float)
            d = np.asarray(desired, dtype=float)
            ahead = d if desired_ahead is None else np.asarray(desired_ahead, dtype=float)
            w = np.zeros(self._n) if noise is None else np.asarray(noise, dtype=float)
            status, act, diag, mem = control_period(self._control_period_into, MF, MI, LF, LI, float(t), xs, d, ahead,
                                                    memory, w)
            if status == OK:
                return act, diag, mem  # the actuation clipped by the kernel
            # The reference raises the error with its full message.
            self.python_period(t, plant_state, desired, desired_ahead, memory, scratch=scratch, noise=noise)
            raise KernelFailure(f"the compiled controller failed at t={t:.4g} s (status {status}); "
                                "the Python reference did not")
        return self.python_period(t, plant_state, desired, desired_ahead, memory, scratch=scratch, noise=noise)

    def python_period(self, t, plant_state, desired, desired_ahead=None, memory=None, *, scratch=None, noise=None):
        """The Python reference of :meth:`compute_period`."""
        memory = np.zeros(self.memory_size) if memory is None else np.asarray(memory, dtype=float)
        law_inputs = {}
        new_memory = memory.copy()
        sensor = None
        if self.sensors.active:
            from mami_drake.control.sensors import measure

            xs = np.array(plant_state, dtype=float)
            w = np.zeros(self._n) if noise is None else np.asarray(noise, dtype=float)
            if not (np.all(np.isfinite(xs)) and np.all(np.isfinite(w))):
                raise ValueError(f"non-finite state or encoder noise at t={t:.4g} s")
            meas = self.model.measured(xs)
            at = self._sensor_at
            sensor_memory = memory[at : at + self.sensors.memory_size(self._n)]
            if self._observer is None:
                phi_m, phidot_m, sensor = measure(self.sensors, self.period, sensor_memory, meas.phi, meas.phidot, w)
            else:
                phi_m, phidot_m, observed = self._observe(t, sensor_memory, meas, w, scratch)
                sensor = observed[-1]
            # The controller reads the measured angles and rates in place of the plant's.
            plant_state = self._with_measured(xs, phi_m, phidot_m)
        if self.estimator is not None and self._observer is not None:
            # The observer estimates the payload with the rates (docs/observer.md).
            law_inputs["payload_estimate"] = self._observer_estimate(observed)
        elif self.estimator is not None:
            new_est, estimate = self.estimator.sample(
                memory[: self._estimator_size], plant_state, t=t, scratch=scratch
            )
            new_memory[: self._estimator_size] = new_est
            law_inputs["payload_estimate"] = estimate
        if sensor is not None:
            new_memory[self._sensor_at : self._sensor_at + sensor.size] = sensor
        out = self.reference.compute(
            t, plant_state, desired, desired_ahead=desired_ahead, law_inputs=law_inputs, scratch=scratch
        )
        torque = np.asarray(out["torque"], dtype=float)
        applied = np.clip(torque, -self.torque_limits, self.torque_limits)  # what the plant receives
        if self.estimator is not None:
            new_memory[estimator_torque_slot(self._n)] = applied
        if self._observer is not None:
            slot = observer_torque_slot(self._n)
            at = self._sensor_at
            new_memory[at + slot.start : at + slot.stop] = applied  # the observer's next prediction's torque
        return applied[self._actuator_phi], self.reference._diagnostics_vector(out), new_memory

    def _observe(self, t, sensor_memory, meas, noise, scratch):
        """The observer's sample (control.observer.observe) at the encoders' phi_m."""
        phi_m = self.sensors.angles(meas.phi, noise)

        def model_terms(phi, phidot, torque, dm):
            try:
                step = self.model.step(phi, phidot, meas.hint, scratch=scratch)
            except ClosureError as exc:
                raise exc.prefixed(f"velocity observer at t={t:.4g} s: ") from exc
            I_m, N_m = self.model.payload_sensitivity(step)
            f = np.ascontiguousarray
            ok, a, g = observer_model_terms(f(step.inertia, dtype=float), f(step.bias, dtype=float),
                                            f(I_m, dtype=float), f(N_m, dtype=float), f(torque, dtype=float), dm)
            if not ok:
                raise ValueError(f"velocity observer at t={t:.4g} s: the model's I* is singular")
            return a, g

        out = observe(self._observer, self.period, sensor_memory, phi_m, model_terms)
        return out[0], out[1], out

    def _observer_estimate(self, observed) -> np.ndarray:
        """(m_hat, radius) for the adaptive law from the observer's dm and its variance."""
        est = self.estimator
        _, _, dm, P_mm, _ = observed
        m_hat = min(max(est.m_nominal + dm, est.m_low), est.m_high)
        radius = est.settings.confidence * math.sqrt(max(P_mm, 0.0)) + est.settings.radius_floor * est.m_nominal
        return np.array([m_hat, min(radius, est.declared_radius)])

    def _with_measured(self, xs, phi, phidot):
        """The plant state with the actuated angles and rates replaced by the measured ones."""
        out = np.array(xs, dtype=float)
        model = self.model
        out[np.asarray(model.phi_position_indices)] = phi
        out[model.num_positions + np.asarray(model.phi_velocity_indices)] = phidot
        return out

    def _endpoint_regression(self, context) -> np.ndarray:
        """The end-point loop's regression sample; refused, naming the port, when it is not wired."""
        port = self.endpoint_regression_input
        if not port.HasValue(context):
            raise ValueError("the payload estimator's 'endpoint' regression needs the end-point loop's "
                             "payload_regression on the controller's endpoint_regression input (EndpointStage "
                             "wires it); set the law's estimator.regression to 'encoders' without one")
        return port.Eval(context)

    def _noise(self, context):
        return None if self.encoder_noise_input is None else self.encoder_noise_input.Eval(context)

    def _inputs(self, context):
        xs = self.state_input.Eval(context)
        desired = self.desired_input.Eval(context)
        ahead = None if self.desired_ahead_input is None else self.desired_ahead_input.Eval(context)
        return xs, desired, ahead

    def _compiled_update(self):
        """The update event's callback on the compiled path, with everything it touches bound
        to locals (the loop's one Python call stays short): the kernel writes the new state
        into Drake's discrete state (pre-initialized with the current one), the actuation
        clipped to the torque limits (the saturation, inside the controller), and writes
        nothing when it fails, in which case the reference raises the error. It holds this
        system weakly (the system holds it)."""
        kernel = self._control_period_into
        MF, MI, LF, LI = self.kernel
        state_eval = self.state_input.Eval
        desired_eval = self.desired_input.Eval
        ahead_eval = None if self.desired_ahead_input is None else self.desired_ahead_input.Eval
        i_act, i_diag, i_mem = self._actuation_index, self._diagnostics_index, self._memory_index
        noise_eval = None if self.encoder_noise_input is None else self.encoder_noise_input.Eval
        zero = np.zeros(self._n)
        applied_eval = None if self.applied_torque_input is None else self.applied_torque_input.Eval
        torque_slot = estimator_torque_slot(self._n)
        endpoint_eval = None if self.endpoint_regression_input is None else self._endpoint_regression
        endpoint_slot = estimator_endpoint_slot(self._n)
        system = weakref.ref(self)

        def update(context, discrete_state) -> None:
            xs = state_eval(context)
            desired = desired_eval(context)
            ahead = desired if ahead_eval is None else ahead_eval(context)
            noise = zero if noise_eval is None else noise_eval(context)
            value = discrete_state.get_mutable_value
            memory = value(i_mem)
            if applied_eval is not None:
                memory[torque_slot] = applied_eval(context)
            if endpoint_eval is not None:
                memory[endpoint_slot] = endpoint_eval(context)
            t = context.get_time()
            if kernel(MF, MI, LF, LI, t, xs, desired, ahead, noise, value(i_act), value(i_diag), memory) != 0:
                system().compute_period(t, xs, desired, ahead, memory.copy(), noise=noise)

        return update

    def is_sample_instant(self, t: float) -> bool:
        """Whether ``t`` is one of the periodic instants offset + j period (j >= 0), within
        ``forced_at_samples`` (every ``t`` is, without it)."""
        tol = self.forced_at_samples
        if tol is None:
            return True
        j = round((t - self._offset) / self.period)
        return j >= 0 and abs(t - (self._offset + j * self.period)) <= tol

    def _forced_update(self, context, discrete_state) -> None:
        if self.is_sample_instant(context.get_time()):
            self._update(context, discrete_state)

    def _update(self, context, discrete_state) -> None:
        if self._fast_update is not None:
            self._fast_update(context, discrete_state)
            return
        xs, desired, ahead = self._inputs(context)
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        memory = context.get_discrete_state(self._memory_state).CopyToVector()
        if self.applied_torque_input is not None:
            memory[estimator_torque_slot(self._n)] = self.applied_torque_input.Eval(context)
        if self.endpoint_regression_input is not None:
            memory[estimator_endpoint_slot(self._n)] = self._endpoint_regression(context)
        act, diag, mem = self.python_period(
            context.get_time(), xs, desired, ahead, memory, scratch=scratch, noise=self._noise(context)
        )
        discrete_state.get_mutable_vector(self._actuation_state).SetFromVector(act)
        discrete_state.get_mutable_vector(self._diagnostics_state).SetFromVector(diag)
        discrete_state.get_mutable_vector(self._memory_state).SetFromVector(mem)

    def EvalPeriod(self, context):
        """(actuation, diagnostics, new memory) that an update at ``context``'s time would set."""
        xs, desired, ahead = self._inputs(context)
        memory = context.get_discrete_state(self._memory_state).CopyToVector()
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        return self.compute_period(
            context.get_time(), xs, desired, ahead, memory, scratch=scratch, noise=self._noise(context)
        )

    def _initialize(self, context, discrete_state) -> None:
        """The held actuation and diagnostics before the first sample: the law at the initial
        state (the estimator's memory stays empty: nothing seen)."""
        xs, d, ahead = self._inputs(context)
        d = d if self._initial_desired is None else self._initial_desired
        memory = context.get_discrete_state(self._memory_state).CopyToVector()
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        act, diag, _ = self.compute_period(
            context.get_time(), xs, d, ahead, memory, scratch=scratch, noise=self._noise(context)
        )
        discrete_state.get_mutable_vector(self._actuation_state).SetFromVector(act)
        discrete_state.get_mutable_vector(self._diagnostics_state).SetFromVector(diag)
        discrete_state.get_mutable_vector(self._memory_state).SetFromVector(memory)
