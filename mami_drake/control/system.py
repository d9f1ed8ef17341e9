"""Any registered control law as a Drake LeafSystem, on any macro-micro mechanism."""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RealContinuousLyapunovEquation
from pydrake.systems.framework import LeafSystem, ValueProducer

from mami_drake.control.common import augmented_error
from mami_drake.mechanisms.base import ClosureError, MacroMicroMechanism

__all__ = ["MamiController", "common_diagnostics"]


def common_diagnostics(n_phi: int, task_dim: int) -> tuple[tuple[str, int], ...]:
    """(name, size) of what every controller logs, whatever its law."""
    return (
        ("torque", n_phi),
        ("u", task_dim),
        ("u_hat", task_dim),
        ("eps", 2 * task_dim),
        ("eps_dot", 2 * task_dim),
        ("V", 1),
    )


class MamiController(LeafSystem):
    """A control law wired between a trajectory source and a plant.

    .. pydrake_system::

        name: MamiController
        input_ports:
        - state
        - desired
        - desired_ahead (with hold compensation)
        - (one port per input the law declares)
        output_ports:
        - actuation
        - torque
        - pose
        - virtual_pose
        - augmented_error
        - lyapunov
        - (one port per diagnostic the law declares)
        - diagnostics

    Ports:
        state: the plant's full state (q, v), the SAP MultibodyPlant's layout (or
            :class:`~mami_drake.plants.exact.ReducedPlant`'s "state" output).
        desired: (u_d, u_d_dot, u_d_ddot) (3 task_dim).
        desired_ahead: the same at t + hold / 2 (only with hold compensation).
        law inputs: e.g. the adaptive law's payload_estimate (m_hat, radius).
        actuation: T_phi in the plant's actuator order (n_phi).
        torque: T_phi in phi's order (phi_l, phi_s) (n_phi).
        pose: u = f(phi) (task_dim); virtual_pose: u_hat = f(phi_l, phi_s0) (task_dim).
        augmented_error: (eps, eps_dot) (4 task_dim), Eqs. 33, 35.
        lyapunov: V = x^T P x / 2 (1), Eq. 141, with P of the law's feedback gains (Eq. 85).
        law diagnostics: e.g. the robust law's torque_robust, alpha, beta, gamma, delta, z_norm.
        diagnostics: every logged quantity in one vector, in :attr:`diagnostics_layout` order
            (one logger records a run).

    Only the actuated angles and rates are read from ``state`` (a real robot measures its
    actuated joints); the passive coordinates only warm-start the closure solve. All outputs
    come from one evaluation per context, held in a cache entry; the mechanism's scratch
    (its plant contexts) lives in another cache entry, one per Context, so two Contexts
    never share one.

    Args:
        settings: the law's settings (a member of
            :data:`~mami_drake.control.laws.ControllerSettings`).
        model: the controller's model (nominal payload: the paper's "~").
        true_model: the plant's true model, for oracle bounds.
        hold: hold compensation (docs/hold_compensation.md): the duration [s] the torque will
            be held for (the control period). The law is then evaluated at the state and time
            predicted for the middle of the hold, from the measured state and the acceleration
            the law commands now; None evaluates it at the measured state. The logged errors
            and V are those of the measured state either way.
    """

    def __init__(
        self,
        *,
        settings,
        model: MacroMicroMechanism,
        true_model: MacroMicroMechanism | None = None,
        hold: float | None = None,
    ):
        super().__init__()
        if hold is not None and not (isinstance(hold, (int, float)) and math.isfinite(hold) and hold > 0):
            raise ValueError(f"hold must be a positive finite duration [s] or None, got {hold!r}")
        self.hold = None if hold is None else float(hold)
        self.settings = settings
        self.model = model
        self.law = settings.build(model, true_model=true_model)
        m, n = model.task_dim, model.n_phi
        self.gains = settings.feedback_gains(m)
        if len(self.gains.lambdas) != 2 * m:
            raise ValueError(
                f"{settings.name}: lambdas has {len(self.gains.lambdas)} entries; the augmented error of "
                f"mechanism {model.name!r} has 2 task_dim = {2 * m}"
            )
        self.P = RealContinuousLyapunovEquation(self.gains.A_hat, self.gains.Q)  # Eq. 85
        self.diagnostics_layout = common_diagnostics(n, m) + tuple(self.law.diagnostics)
        self._actuator_phi = np.asarray(model.actuator_phi_indices)
        nx = model.num_positions + model.num_velocities
        self.state_input = self.DeclareVectorInputPort("state", nx)
        self.desired_input = self.DeclareVectorInputPort("desired", 3 * m)
        self.desired_ahead_input = None
        if self.hold is not None:
            self.desired_ahead_input = self.DeclareVectorInputPort("desired_ahead", 3 * m)
        # The law's own inputs (e.g. the adaptive law's payload estimate): one port each.
        self.law_inputs = {
            name: self.DeclareVectorInputPort(name, size) for name, size in self.law.inputs
        }
        self._scratch = self.DeclareCacheEntry(
            "model_scratch",
            ValueProducer(allocate=lambda: AbstractValue.Make(model.make_scratch()), calc=lambda c, v: None),
            {self.nothing_ticket()},
        )
        self._cache = self.DeclareCacheEntry(
            "control_output",
            ValueProducer(allocate=lambda: AbstractValue.Make(None), calc=self._calc_cache),
            {self.all_input_ports_ticket()},
        )

        def vec_out(name, size, getter):
            return self.DeclareVectorOutputPort(
                name,
                size,
                lambda context, output: output.SetFromVector(getter(self._cache.Eval(context))),
                prerequisites_of_calc={self._cache.ticket()},
            )

        self.actuation_output = vec_out("actuation", n, lambda o: o["torque"][self._actuator_phi])
        self.torque_output = vec_out("torque", n, lambda o: o["torque"])
        self.pose_output = vec_out("pose", m, lambda o: o["u"])
        self.virtual_pose_output = vec_out("virtual_pose", m, lambda o: o["u_hat"])
        self.augmented_error_output = vec_out(
            "augmented_error", 4 * m, lambda o: np.concatenate([o["eps"], o["eps_dot"]])
        )
        self.lyapunov_output = vec_out("lyapunov", 1, lambda o: np.array([o["V"]]))
        self.law_outputs = {
            name: vec_out(name, size, lambda o, name=name: np.atleast_1d(o[name]))
            for name, size in self.law.diagnostics
        }
        size = sum(s for _, s in self.diagnostics_layout)
        self.diagnostics_output = vec_out("diagnostics", size, self._diagnostics_vector)

    def diagnostics_slices(self) -> dict[str, slice]:
        """Name -> slice of the ``diagnostics`` vector."""
        out, start = {}, 0
        for name, size in self.diagnostics_layout:
            out[name] = slice(start, start + size)
            start += size
        return out

    def _diagnostics_vector(self, o) -> np.ndarray:
        return np.concatenate([np.atleast_1d(o[name]) for name, _ in self.diagnostics_layout])

    def _calc_cache(self, context, abstract_value):
        xs = self.state_input.Eval(context)
        desired = self.desired_input.Eval(context)
        ahead = None if self.desired_ahead_input is None else self.desired_ahead_input.Eval(context)
        law_inputs = {name: port.Eval(context) for name, port in self.law_inputs.items()}
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        abstract_value.set_value(
            self.compute(
                context.get_time(), xs, desired, desired_ahead=ahead, law_inputs=law_inputs, scratch=scratch
            )
        )

    def _at_middle_of_hold(self, step, desired_m, t, first, scratch, law_inputs):
        """The law at the state and time predicted for t + hold / 2 (docs/hold_compensation.md).

        The prediction assumes the acceleration a that ``first`` (the law at the measured
        state) commands on the law's model (a = I~^-1 (T - N~) unless the law says), constant over the half
        hold: phi + phidot tau + a tau^2 / 2, phidot + a tau, with tau = hold / 2.
        ``desired_m`` is the desired motion at t + tau (the ``desired_ahead`` port).
        """
        tau = 0.5 * self.hold
        a = first.acceleration
        if a is None:
            a = np.linalg.solve(step.inertia, first.torque - step.bias)
        phi_m = step.phi + tau * step.phidot + (0.5 * tau * tau) * a
        phidot_m = step.phidot + tau * a
        try:
            step_m = self.model.step(phi_m, phidot_m, step.actual.solution, scratch=scratch)
        except ClosureError as exc:
            raise exc.prefixed(f"at t={t:.4g} s (hold compensation's predicted state): ") from exc
        return self.law(step_m, desired_m, t + tau, **law_inputs)

    def compute(
        self, t: float, plant_state, desired, *, desired_ahead=None, law_inputs=None, scratch=None
    ) -> dict:
        """The control law at one state: name -> value of every diagnostic (common and the
        law's own), the same numbers the output ports give."""
        xs = np.asarray(plant_state, dtype=float)
        desired = np.asarray(desired, dtype=float)
        if not math.isfinite(xs.sum() + desired.sum()):  # any NaN or inf makes the sum non-finite
            raise ValueError(f"non-finite state or desired trajectory at t={t:.4g} s")
        meas = self.model.measured(xs)
        try:
            step = self.model.step(meas.phi, meas.phidot, meas.hint, scratch=scratch)
        except ClosureError as exc:
            raise exc.prefixed(f"at t={t:.4g} s: ") from exc
        eps, eps_dot = augmented_error(step, desired)
        x = np.concatenate([eps, eps_dot])
        law_inputs = {} if law_inputs is None else law_inputs
        missing = sorted(set(self.law_inputs) - set(law_inputs))
        if missing:
            raise ValueError(f"the {self.settings.name} law needs its input(s) {missing}")
        out = self.law(step, desired, t, **law_inputs)
        if self.hold is not None:
            if desired_ahead is None:
                raise ValueError("hold compensation needs the desired motion at t + hold / 2 (desired_ahead)")
            ahead = np.asarray(desired_ahead, dtype=float)
            if not np.all(np.isfinite(ahead)):
                raise ValueError(f"non-finite desired_ahead at t={t:.4g} s")
            out = self._at_middle_of_hold(step, ahead, t, out, scratch, law_inputs)
        result = dict(
            torque=out.torque,
            u=step.actual.u,
            u_hat=step.virtual.u,
            eps=eps,
            eps_dot=eps_dot,
            V=0.5 * float(x @ self.P @ x),
        )
        result.update(out.diagnostics)
        return result
