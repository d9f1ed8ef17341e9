"""The exact constrained plant: the reduced dynamics (paper Eq. 1) as a Drake system.

Drake's SAP plant enforces the loop closures with a small compliance and converges to
the exact constrained motion only to first order in its time step (paper-notes 4).
:class:`ReducedPlant` integrates the reduced dynamics of a :class:`MamiModel` instead,

    I*(phi) phiddot + N(phi, phidot) = T_phi,

with the loop closure satisfied exactly (to Newton's tolerance) at every evaluation,
so with an error-controlled integrator it is the reference the SAP plant converges to.
Its ports mirror the SDF MultibodyPlant's actuation input and state output, so a
controller can be wired to either plant unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from .dynamics import MamiModel
from .kinematics import ClosureError, TaskKinematics
from .model import NUM_LEGS

__all__ = ["ReducedPlant"]

_NPHI = 2 * NUM_LEGS


@dataclass(frozen=True)
class _Closure:
    """The closure of one state: task kinematics and the velocity map v = S phidot."""

    tk: TaskKinematics
    S: np.ndarray
    s: np.ndarray


class ReducedPlant(LeafSystem):
    """The MAMI manipulator's exact reduced dynamics, with a MultibodyPlant's ports.

    .. pydrake_system::

        name: ReducedPlant
        input_ports:
        - actuation
        output_ports:
        - state
        - phi_state

    - ``actuation`` (6): joint torques in the plant's actuator order (the paper's
      phi_1..phi_6 = large 1, small 1, large 2, small 2, large 3, small 3), i.e. the
      same vector as the SDF MultibodyPlant's actuation input. It is mapped to phi's
      order with :meth:`MamiPlant.actuator_phi_indices`. Unconnected means zero.
    - ``state`` (20): the full tree state (q (10), v (10)) in the layout of the SDF
      MultibodyPlant's state output. q is the loop closure at phi (Newton, warm-started
      from the previous solution held in a cache entry, re-solved from the home pose if
      that fails); v = S(phi) phidot lies in the null space of the closure Jacobian.
    - ``phi_state`` (12): the continuous state x = (phi, phidot), phi in the order
      (phi_l1, phi_l2, phi_l3, phi_s1, phi_s2, phi_s3).

    The continuous state is x = (phi, phidot) (6 generalized positions, 6 generalized
    velocities); its default is the home pose at rest, or (``default_phi``,
    ``default_phidot``) given to the constructor. Set it in a context with :meth:`SetPhiState`.

    The dynamics are evaluated by ``model`` (its closure kinematics and its reduced
    dynamics), which may carry another payload than a controller's model. The model
    keeps one MultibodyPlant context of its own that every derivative evaluation
    overwrites whole (all positions and velocities), so the model holds no memory
    between calls; the closure solution is the only thing carried between
    evaluations, in this system's cache (a warm start, never part of the state).

    Raises (during simulation):
        ClosureError: the loop closure cannot be solved at the current phi; the message
            names the simulation time, the leg and its residual.
    """

    def __init__(
        self,
        model: MamiModel,
        *,
        name: str = "ReducedPlant",
        default_phi=None,
        default_phidot=None,
    ):
        super().__init__()
        if not isinstance(model, MamiModel):
            raise TypeError(f"model must be a MamiModel, got {type(model).__name__}")
        self.set_name(name)
        self._model = model
        self._kinematics = model.kinematics
        self._dynamics = model.dynamics
        self._num_q = model.plant.num_positions()
        self._num_v = model.plant.num_velocities()
        self._actuator_phi = np.asarray(model.mami.actuator_phi_indices(), dtype=int)
        if sorted(self._actuator_phi.tolist()) != list(range(_NPHI)):
            raise ValueError(f"actuator map {self._actuator_phi} is not a permutation of phi")

        # The default state (what Drake's SetDefaultContext / SetRandomContext install,
        # e.g. in RandomSimulation) is fixed here: home at rest unless given.
        phi0 = np.zeros(_NPHI) if default_phi is None else _as_vector("default_phi", default_phi)
        phidot0 = np.zeros(_NPHI) if default_phidot is None else _as_vector("default_phidot", default_phidot)
        self.DeclareContinuousState(BasicVector(np.concatenate([phi0, phidot0])), _NPHI, _NPHI, 0)
        self._actuation = self.DeclareVectorInputPort("actuation", _NPHI)
        self._closure = self.DeclareCacheEntry(
            "loop closure at (phi, phidot)",
            ValueProducer(allocate=lambda: AbstractValue.Make(None), calc=self._calc_closure),
            {self.all_state_ticket()},
        )
        self.DeclareVectorOutputPort(
            "state",
            BasicVector(self._num_q + self._num_v),
            self._calc_state,
            {self._closure.ticket()},
        )
        self.DeclareVectorOutputPort(
            "phi_state", BasicVector(2 * _NPHI), self._calc_phi_state, {self.all_state_ticket()}
        )

    # ------------------------------------------------------------------ accessors
    @property
    def model(self) -> MamiModel:
        """The model whose dynamics this plant integrates."""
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
            ValueError: phi or phidot is not a finite vector of 6 numbers.
        """
        phi = _as_vector("phi", phi)
        phidot = np.zeros(_NPHI) if phidot is None else _as_vector("phidot", phidot)
        self.ValidateContext(context)
        context.SetContinuousState(np.concatenate([phi, phidot]))

    def EvalClosure(self, context):
        """The cached closure (a TaskKinematics) at the state in ``context``."""
        return self._closure.Eval(context).tk

    # ------------------------------------------------------------------ internals
    @staticmethod
    def _phi_phidot(context) -> tuple[np.ndarray, np.ndarray]:
        x = context.get_continuous_state_vector().CopyToVector()
        return x[:_NPHI], x[_NPHI:]

    def _calc_closure(self, context, abstract_value) -> None:
        phi, phidot = self._phi_phidot(context)
        # The value being replaced is the previous state's closure: a warm start.
        previous = abstract_value.get_value()
        kin = self._kinematics
        tk = None
        first_error = None
        guesses = [None] if previous is None else [previous.tk.solution, None]
        for guess in guesses:
            try:
                tk = kin.task_kinematics(phi, phidot, guess)
                break
            except ClosureError as exc:
                first_error = first_error or exc
        if tk is None:
            exc = first_error
            raise exc.prefixed(
                f"{self.get_name()}: loop closure failed at t = {context.get_time():.9g} s: "
            ) from exc
        S, s = kin.generalized_velocity_map(tk)
        abstract_value.set_value(_Closure(tk, S, s))

    def _calc_state(self, context, output) -> None:
        closure = self._closure.Eval(context)
        _, phidot = self._phi_phidot(context)
        output.SetFromVector(np.concatenate([closure.tk.solution.q, closure.S @ phidot]))

    def _calc_phi_state(self, context, output) -> None:
        output.SetFromVector(context.get_continuous_state_vector().CopyToVector())

    def _torque(self, context) -> np.ndarray:
        if not self._actuation.HasValue(context):
            return np.zeros(_NPHI)
        u = np.asarray(self._actuation.Eval(context), dtype=float)
        if not np.all(np.isfinite(u)):
            raise ValueError(
                f"{self.get_name()}: actuation at t = {context.get_time():.9g} s is not finite: {u}"
            )
        torque = np.empty(_NPHI)
        torque[self._actuator_phi] = u
        return torque

    def DoCalcTimeDerivatives(self, context, derivatives) -> None:
        _, phidot = self._phi_phidot(context)
        closure = self._closure.Eval(context)
        # Overwrites the model's plant context whole (positions and velocities).
        inertia, bias = self._dynamics.evaluate(closure.tk, phidot)
        phiddot = np.linalg.solve(inertia, self._torque(context) - bias)
        derivatives.get_mutable_vector().SetFromVector(np.concatenate([phidot, phiddot]))


def _as_vector(name: str, value) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (_NPHI,):
        raise ValueError(f"{name} must have shape ({_NPHI},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr
