"""The exact constrained plant: the reduced dynamics (paper Eq. 1) as a Drake system.

Drake's SAP plant enforces loop closures with a small compliance and converges to the
exact constrained motion only to first order in its time step (docs/paper-errata.md §4).
:class:`ReducedPlant` integrates the reduced dynamics of any
:class:`~mami_drake.mechanisms.base.MacroMicroMechanism` instead,

    I*(phi) phiddot + N(phi, phidot) = T_phi,

with the loop closure satisfied exactly (to Newton's tolerance) at every evaluation, so
with an error-controlled integrator it is the reference the SAP plant converges to. For
a tree (no loops) it is the tree's own dynamics in the actuated coordinates. Its ports
mirror the SDF MultibodyPlant's actuation input and state output, so a controller can be
wired to either plant unchanged.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from mami_drake.mechanisms.base import ClosureError, MacroMicroMechanism, ReducedState, as_vector

__all__ = ["JointLimitExceeded", "ReducedPlant"]


class JointLimitExceeded(RuntimeError):
    """An actuated joint left its position range on the exact plant, which has no joint stops
    (the SAP plant models them): the motion from there on is not the mechanism's."""


class _CompiledSolution:
    """What the plant reads of a closure solution computed by the compiled kernel."""

    __slots__ = ("q",)

    def __init__(self, q):
        self.q = q


class _CompiledReducedState:
    """The compiled kernel's reduced state (the fields of ReducedState the plant reads)."""

    __slots__ = ("solution", "v", "inertia", "bias")

    def __init__(self, solution, v, inertia, bias):
        self.solution, self.v, self.inertia, self.bias = solution, v, inertia, bias


class ReducedPlant(LeafSystem):
    """A macro-micro mechanism's exact reduced dynamics, with a MultibodyPlant's ports.

    .. pydrake_system::

        name: ReducedPlant
        input_ports:
        - actuation
        output_ports:
        - state
        - phi_state

    - ``actuation`` (n_phi): joint torques in the plant's actuator order, i.e. the same
      vector as the SDF MultibodyPlant's actuation input, mapped to phi's order with the
      mechanism's ``actuator_phi_indices``. Unconnected means zero.
    - ``state`` (num_positions + num_velocities): the full tree state (q, v) in the layout
      of the model's MultibodyPlant state output. q is the loop closure at phi; v lies in
      the null space of the closure Jacobian.
    - ``phi_state`` (2 n_phi): the continuous state x = (phi, phidot).

    The continuous state is x = (phi, phidot); its default is the mechanism's phi0 at rest,
    or (``default_phi``, ``default_phidot``). Set it in a context with :meth:`SetPhiState`.

    The closure solve starts from the discrete *state* ``warm start``, the plant q of the
    last accepted step (a per-step discrete update; phi0's configuration at first), never
    from a previous evaluation, so a result does not depend on the order in which contexts
    or trial states were evaluated. The cached closure depends on the continuous state only:
    the warm start changes how many Newton steps it takes, not where it converges (to the
    solver's 1e-13 m), and a discrete update then leaves the cache valid. If Newton fails
    from the warm start it is retried from phi0. The mechanism's scratch (its plant
    contexts) lives in a cache entry, one per Context.

    Raises (during simulation):
        ClosureError: the loop closure cannot be solved at the current phi; the message
            names the simulation time, the loop and its residual.
        JointLimitExceeded: an actuated joint left its position range at an accepted step
            (the plant has no stops; ``joint_ranges=False`` lifts the check, for free dynamics).
    """

    def __init__(
        self,
        model: MacroMicroMechanism,
        *,
        name: str = "ReducedPlant",
        default_phi=None,
        default_phidot=None,
        compiled: bool = False,
        joint_ranges: bool = True,
        extra_state=None,
    ):
        super().__init__()
        if not isinstance(model, MacroMicroMechanism):
            raise TypeError(f"model must be a MacroMicroMechanism, got {type(model).__name__}")
        self.set_name(name)
        self._model = model
        n = model.n_phi
        self._n = n
        self._actuator_phi = np.asarray(model.actuator_phi_indices, dtype=int)
        self._kernel = None
        if compiled:
            from mami_drake.kernels.mechanism import KernelUnavailable

            try:
                self._kernel = model.compiled_kernel()
            except KernelUnavailable:
                self._kernel = None
        if sorted(self._actuator_phi.tolist()) != list(range(n)):
            raise ValueError(f"actuator map {self._actuator_phi} is not a permutation of phi")
        phi0 = model.phi0 if default_phi is None else as_vector("default_phi", default_phi, n)
        phidot0 = np.zeros(n) if default_phidot is None else as_vector("default_phidot", default_phidot, n)
        # A subclass's further continuous states after (phi, phidot) (the actuated plant's motor
        # sides and current loops; plants/actuated.py), with their defaults; its derivatives are
        # the subclass's.
        extra = np.zeros(0) if extra_state is None else np.asarray(extra_state, dtype=float)
        self.DeclareContinuousState(BasicVector(np.concatenate([phi0, phidot0, extra])), n, n, len(extra))
        # The warm start: the plant q of the last accepted step (discrete state, so updating
        # it leaves the continuous-state cache below valid).
        q0 = model.reduced_state(model.phi0, np.zeros(n)).solution.q
        self._warm_start = self.DeclareDiscreteState(q0)
        self._warm_start_index = int(self._warm_start)
        # The joint ranges, checked once per accepted step (the plant has no stops to enforce them).
        self._phi_lower = np.asarray(model.phi_lower, dtype=float)
        self._phi_upper = np.asarray(model.phi_upper, dtype=float)
        self._joint_names = tuple(model.actuator_names)
        # phi of a prismatic joint is a length [m], of a revolute one an angle [rad].
        prismatic = set(model.prismatic_joints)
        self._units = tuple("m" if name in prismatic else "rad" for name in self._joint_names)
        if not joint_ranges:  # free dynamics (checks of the equations themselves): no ranges
            self._phi_lower = np.full(n, -np.inf)
            self._phi_upper = np.full(n, np.inf)
        self.DeclarePerStepDiscreteUpdateEvent(self._update_warm_start)
        self._actuation = self.DeclareVectorInputPort("actuation", n)
        self._scratch = self.DeclareCacheEntry(
            "model_scratch",
            ValueProducer(allocate=lambda: AbstractValue.Make(model.make_scratch()), calc=lambda c, v: None),
            {self.nothing_ticket()},
        )
        # The payload's mass, a numeric parameter (the model's by default): a payload picked up
        # or dropped mid-run is a parameter change in the Context.
        self._payload_index = self.DeclareNumericParameter(BasicVector([float(model.payload_mass)]))
        self._closure = self.DeclareCacheEntry(
            "reduced state at (phi, phidot)",
            ValueProducer(allocate=lambda: AbstractValue.Make(None), calc=self._calc_reduced),
            {self.xc_ticket(), self.all_parameters_ticket()},
        )
        self.DeclareVectorOutputPort(
            "state",
            BasicVector(model.num_positions + model.num_velocities),
            self._calc_state,
            {self._closure.ticket()},
        )
        self.DeclareVectorOutputPort(
            "phi_state", BasicVector(2 * n), self._calc_phi_state, {self.all_state_ticket()}
        )

    # ------------------------------------------------------------------ accessors
    @property
    def model(self) -> MacroMicroMechanism:
        """The mechanism whose dynamics this plant integrates."""
        return self._model

    def get_actuation_input_port(self):
        return self._actuation

    def get_state_output_port(self):
        return self.GetOutputPort("state")

    def get_phi_state_output_port(self):
        return self.GetOutputPort("phi_state")

    def SetPhiState(self, context, phi, phidot=None) -> None:
        """Sets x = (phi, phidot) in ``context`` (phidot defaults to rest).

        Raises:
            ValueError: phi or phidot is not a finite vector of n_phi numbers.
        """
        phi = as_vector("phi", phi, self._n)
        phidot = np.zeros(self._n) if phidot is None else as_vector("phidot", phidot, self._n)
        self.ValidateContext(context)
        context.SetContinuousState(np.concatenate([phi, phidot]))

    def SetWarmStart(self, context, q) -> None:
        """Sets the plant configuration the next closure solve starts from."""
        self.ValidateContext(context)
        context.SetDiscreteState(int(self._warm_start), as_vector("q", q, self._model.num_positions))

    def EvalReducedState(self, context):
        """The cached :class:`~mami_drake.mechanisms.base.ReducedState` of ``context``."""
        return self._closure.Eval(context)

    # ------------------------------------------------------------------ internals
    def _phi_phidot(self, context) -> tuple[np.ndarray, np.ndarray]:
        x = context.get_continuous_state_vector().CopyToVector()
        return x[: self._n], x[self._n : 2 * self._n]

    def _update_warm_start(self, context, discrete_state) -> None:
        phi, _ = self._phi_phidot(context)
        outside = (phi < self._phi_lower) | (phi > self._phi_upper)
        if outside.any():
            j = int(np.flatnonzero(outside)[0])
            name = self._joint_names[j] if self._joint_names else f"phi[{j}]"
            unit = self._units[j]
            raise JointLimitExceeded(
                f"{self.get_name()}: {name} reached {phi[j]:.4g} {unit} at t = {context.get_time():.6g} s, outside "
                f"its range [{self._phi_lower[j]:.4g}, {self._phi_upper[j]:.4g}] {unit}; the exact plant has no "
                "joint stops (the SAP plant models them)"
            )
        discrete_state.get_mutable_vector(int(self._warm_start)).SetFromVector(
            self._closure.Eval(context).solution.q
        )

    def _calc_reduced(self, context, abstract_value) -> None:
        phi, phidot = self._phi_phidot(context)
        previous = context.get_discrete_state(int(self._warm_start)).CopyToVector()
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        model = self._model
        if self._kernel is not None:
            from mami_drake.kernels.compiled import reduced_state_warm

            status, q, v, inertia, bias = reduced_state_warm(
                self._kernel.MF, self._kernel.MI, phi, phidot, previous, self._payload_change(context)
            )
            if status == 0:
                abstract_value.set_value(_CompiledReducedState(_CompiledSolution(q), v, inertia, bias))
                return
            # Both guesses failed: the reference below raises the error with its message.
        result = None
        first_error = None
        guesses = [previous, None]
        for guess in guesses:
            try:
                result = model.reduced_state(phi, phidot, guess, scratch=scratch)
                break
            except ClosureError as exc:
                first_error = first_error or exc
        if result is None:
            exc = first_error
            raise exc.prefixed(
                f"{self.get_name()}: loop closure failed at t = {context.get_time():.9g} s: "
            ) from exc
        dm = self._payload_change(context)
        if dm != 0.0:
            # I* and N are affine in the payload mass (the mechanism's payload sensitivity).
            step = model.step(phi, phidot, result.solution, scratch=scratch)
            I_m, N_m = model.payload_sensitivity(step)
            result = ReducedState(result.solution, result.v, result.inertia + dm * I_m, result.bias + dm * N_m)
        abstract_value.set_value(result)

    def _payload_change(self, context) -> float:
        """The payload's mass in ``context`` (a numeric parameter) less the model's [kg]."""
        return float(context.get_numeric_parameter(self._payload_index).GetAtIndex(0)) - self._model.payload_mass

    def SetPayloadMass(self, context, mass: float) -> None:
        """Sets the plant's payload mass [kg] in ``context`` (e.g. a payload picked up mid-run)."""
        if isinstance(mass, bool) or not (isinstance(mass, (int, float)) and math.isfinite(mass) and mass > 0):
            raise ValueError(f"payload mass must be a positive finite number of kg, got {mass!r}")
        self.ValidateContext(context)
        context.get_mutable_numeric_parameter(self._payload_index).SetAtIndex(0, float(mass))

    def GetPayloadMass(self, context) -> float:
        return float(context.get_numeric_parameter(self._payload_index).GetAtIndex(0))

    def _calc_state(self, context, output) -> None:
        r = self._closure.Eval(context)
        output.SetFromVector(np.concatenate([r.solution.q, r.v]))

    def _calc_phi_state(self, context, output) -> None:
        output.SetFromVector(context.get_continuous_state_vector().CopyToVector()[: 2 * self._n])

    def _torque(self, context) -> np.ndarray:
        if not self._actuation.HasValue(context):
            return np.zeros(self._n)
        u = np.asarray(self._actuation.Eval(context), dtype=float)
        if not np.all(np.isfinite(u)):
            raise ValueError(
                f"{self.get_name()}: actuation at t = {context.get_time():.9g} s is not finite: {u}"
            )
        torque = np.empty(self._n)
        torque[self._actuator_phi] = u
        return torque

    def DoCalcTimeDerivatives(self, context, derivatives) -> None:
        if self._kernel is not None:
            # One compiled call (closure, I*, N, solve); the cached closure is left to the
            # state output, which the integrator's trial stages never read.
            from mami_drake.kernels.compiled import plant_derivative

            x = context.get_continuous_state_vector().CopyToVector()
            u = self._actuation.Eval(context) if self._actuation.HasValue(context) else np.zeros(self._n)
            warm = context.get_discrete_state(self._warm_start_index).value()
            status, xdot = plant_derivative(self._kernel.MF, self._kernel.MI, x, u, warm, self._payload_change(context))
            if status == 0:
                derivatives.get_mutable_vector().SetFromVector(xdot)
                return
            # A failure: the reference path below raises the error with its message.
        _, phidot = self._phi_phidot(context)
        r = self._closure.Eval(context)
        phiddot = np.linalg.solve(r.inertia, self._torque(context) - r.bias)
        derivatives.get_mutable_vector().SetFromVector(np.concatenate([phidot, phiddot]))
