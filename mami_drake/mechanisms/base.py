"""The mechanism interface: all that controllers, plants, analysis and studies see.

A macro-micro (MAMI) manipulator, for this library, is a Drake ``MultibodyPlant`` (a
tree, possibly with loop-closure constraints) whose actuated joints split into
``n_macro`` large joints phi_l and ``n_micro`` small joints phi_s, with an end effector
whose planar task coordinates u = f(phi) (``task_dim`` of them, e.g. x, y, theta) the
controllers track. The generalized coordinates of every law are phi = (phi_l, phi_s).

One control step needs, at the measured (phi, phidot) (paper Eqs. 1-3, 13-14, 38-41):

- the actual task kinematics: u = f(phi), G = [G_l G_s] = df/dphi, Gdot phidot;
- the virtual ones: u_hat = f(phi_l, phi_s0) with its Jacobian G_hat_l and G_hat_dot phidot
  (the small joints held at their nominal phi_s0);
- the reduced dynamics I*(phi) phiddot + N(phi, phidot) = T (Eq. 1) on the loop closure;
- the payload sensitivity (I_m, N_m): I* and N are affine in the payload mass m.

:class:`MacroMicroMechanism` is that contract as a ``Protocol``. Two implementations ship:
:class:`~mami_drake.mechanisms.parallel.ParallelMechanism` (the paper's three-leg planar
mechanism, closed-form kinematics) and
:class:`~mami_drake.mechanisms.generic.DrakeMechanism` (any model file plus a short YAML
description; Drake's own kinematics). Code above this module never knows a
mechanism's sizes, legs or parts: it reads them from the mechanism.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

__all__ = [
    "PLANAR_TASK_DIM",
    "joint_group",
    "ClosureError",
    "ClosureSolution",
    "MacroMicroMechanism",
    "MechanismError",
    "Measurement",
    "ModelStep",
    "ReducedState",
    "SapPlant",
    "TaskKinematics",
    "as_vector",
]


PLANAR_TASK_DIM = 3
"""The planar task coordinates (x, y, theta) of every mechanism this library builds."""


class MechanismError(ValueError):
    """A model file or mechanism description is missing, malformed, or not a MAMI mechanism.

    The message names the file, the field and the reason.
    """


class ClosureError(RuntimeError):
    """A loop cannot close (or a pose cannot be reached) at the requested actuated angles.

    Attributes:
        loop: 1-based number of the loop (the parallel mechanism: the leg) whose residual
            is largest; 0 when the mechanism has no numbered loops.
        residual: that loop's residual norm [m].
        phi: the actuated angles asked for.
    """

    def __init__(self, message: str, *, loop: int = 0, residual: float = float("nan"), phi=None):
        super().__init__(message)
        self.loop = loop
        self.residual = residual
        self.phi = None if phi is None else np.asarray(phi, dtype=float)

    @property
    def leg(self) -> int:
        """The parallel mechanism's name for :attr:`loop`."""
        return self.loop

    def prefixed(self, prefix: str) -> ClosureError:
        """The same error with ``prefix`` (e.g. the time) before its message."""
        return ClosureError(f"{prefix}{self}", loop=self.loop, residual=self.residual, phi=self.phi)


def as_vector(name: str, value, n: int) -> np.ndarray:
    """``value`` as a finite float vector of shape (n,), or a ValueError naming ``name``."""
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


@dataclass(frozen=True)
class ClosureSolution:
    """The assembled configuration at phi.

    Attributes:
        phi: actuated angles (phi_l, phi_s) [rad].
        y: the closure's own unknowns, mechanism-specific (the parallel mechanism: its
            elbows and the plate pose; a generic one: its passive joint coordinates);
            passing the solution back as a warm start reuses them.
        q: all plant joint coordinates, in the plant's order.
        residual: the largest loop-closure residual after the solve [m].
        iterations: Newton iterations used.
        pose_: the task coordinates u = f(phi).
    """

    phi: np.ndarray
    y: np.ndarray
    q: np.ndarray
    residual: float
    iterations: int
    pose_: np.ndarray

    @property
    def pose(self) -> np.ndarray:
        """The end effector's task coordinates u = f(phi)."""
        return self.pose_


@dataclass(frozen=True)
class TaskKinematics:
    """Task-space kinematics at (phi, phidot) for one closure (actual or virtual).

    Attributes:
        solution: the closure solution.
        u: task coordinates (task_dim).
        G: task Jacobian [G_l G_s] (task_dim x n_phi) (Eq. 2); for the virtual closure the
            small-joint columns are zero (Eq. 40).
        u_dot: G phidot.
        Gdot_phidot: the velocity-product term of Eq. 3 (phidot^T (x) {H} (x) phidot).
        n_macro: number of large joints (the split of G's columns).
    """

    solution: ClosureSolution
    u: np.ndarray
    G: np.ndarray
    u_dot: np.ndarray
    Gdot_phidot: np.ndarray
    n_macro: int

    @property
    def G_l(self) -> np.ndarray:
        return self.G[:, : self.n_macro]

    @property
    def G_s(self) -> np.ndarray:
        return self.G[:, self.n_macro :]


@dataclass(frozen=True)
class ModelStep:
    """Everything one control step needs from the model, at (phi, phidot).

    Attributes:
        actual: task kinematics of u = f(phi) (Eqs. 2-3).
        virtual: task kinematics of u_hat = f(phi_l, phi_s0) (Eqs. 13-14, 40-41).
        inertia: I*(phi) (n_phi x n_phi); bias: N(phi, phidot) (n_phi) (Eq. 1).
        phidot: the actuated rates the step was evaluated at.
        v: the plant's generalized velocity on the closure (v = S phidot).
        extra: mechanism-specific data the mechanism itself may reuse (e.g. the velocity
            map S, s); code above the interface never reads it.
    """

    actual: TaskKinematics
    virtual: TaskKinematics
    inertia: np.ndarray
    bias: np.ndarray
    phidot: np.ndarray
    v: np.ndarray
    extra: Any = None

    @property
    def n_macro(self) -> int:
        return self.actual.n_macro

    @property
    def n_phi(self) -> int:
        return self.actual.G.shape[1]

    @property
    def n_micro(self) -> int:
        return self.n_phi - self.n_macro

    @property
    def task_dim(self) -> int:
        return self.actual.G.shape[0]

    @property
    def phi(self) -> np.ndarray:
        return self.actual.solution.phi

    @property
    def q(self) -> np.ndarray:
        """The plant's configuration on the closure."""
        return self.actual.solution.q

    @functools.cached_property
    def G_tilde(self) -> np.ndarray:
        """G~ = [[G_l, G_s], [G_hat_l, 0]] (Eqs. 38, 40); computed once per step."""
        return np.vstack([self.actual.G, self.virtual.G])

    @property
    def H_tilde_phidot(self) -> np.ndarray:
        """phidot^T (x) {H~} (x) phidot = (Gdot phidot, G_hat_dot phidot) (Eqs. 39, 41)."""
        return np.concatenate([self.actual.Gdot_phidot, self.virtual.Gdot_phidot])


@dataclass(frozen=True)
class ReducedState:
    """What a plant integrating Eq. 1 needs at (phi, phidot): no task terms.

    Attributes:
        solution: the closure at phi (q, and the warm start of the next solve).
        v: the plant's generalized velocity on the closure (v = S phidot).
        inertia: I*(phi); bias: N(phi, phidot).
    """

    solution: ClosureSolution
    v: np.ndarray
    inertia: np.ndarray
    bias: np.ndarray


@dataclass(frozen=True)
class Measurement:
    """What a controller reads from a plant state: phi, phidot and a warm start.

    ``hint`` is derived from the measured state alone (e.g. the plant's q), never carried
    between evaluations, so a result does not depend on the order of evaluations.
    """

    phi: np.ndarray
    phidot: np.ndarray
    hint: Any = None


def joint_group(model, group: str) -> np.ndarray:
    """phi indices of a mechanism's joint group: "macro" (phi's first n_macro) or "micro" (the
    rest): what a study locks or drives without knowing the mechanism's parts."""
    if group not in ("macro", "micro"):
        raise ValueError(f"joint group must be 'macro' or 'micro', got {group!r}")
    return np.arange(model.n_macro) if group == "macro" else np.arange(model.n_macro, model.n_phi)


@dataclass
class SapPlant:
    """Handles to a mechanism added to a diagram as Drake's discrete (SAP) plant."""

    plant: Any
    scene_graph: Any
    model_instance: Any


@runtime_checkable
class MacroMicroMechanism(Protocol):
    """A macro-micro manipulator as the controllers, plants and studies see it.

    Attributes:
        name: a short name ("parallel", "serial", or the description's).
        n_macro, n_micro: numbers of large and small actuated joints; n_phi = their sum.
        task_dim: number of task coordinates (2 task_dim = n_phi: G~ is square).
        phi0: the nominal configuration (small joints at their nominal phi_s0).
        home_pose: u = f(phi0).
        actuator_names: the actuated joints' names in phi's order.
        actuator_phi_indices: for each plant actuator (in the plant's order), its index in
            phi: ``u_plant = T_phi[actuator_phi_indices]``.
        phi_labels: how tables and figures name phi's entries, in phi's order (the paper's
            phi_1 .. phi_6 for its mechanism; the joint names otherwise).
        phi_lower, phi_upper: joint position limits in phi's order (+-inf where none).
        phi_position_indices: phi's entries in the plant's q: ``phi = q[phi_position_indices]``.
        phi_velocity_indices: phidot's entries in the plant's v (not in the state x = (q, v)):
            ``phidot = v[phi_velocity_indices]``, so ``x[num_positions + phi_velocity_indices]``.
        payload_mass: the payload body's mass in this model [kg].
        payload_body_name: the name of the plant body whose mass is the payload.
        default_torque_limits: (macro, micro): the largest |torque| of each group's actuators
            [N m] (N for a prismatic joint) when a scenario sets none; inf: unlimited.
        effort_limits: each actuated joint's own |torque| limit in phi's order [N m] (N for a
            prismatic joint; inf: none), what a scenario that sets no group limit applies; each
            group's largest is ``default_torque_limits``.
        prismatic_joints: the names of the actuated joints that slide (their phi in m, their
            effort in N); the others turn. Empty for a mechanism of revolute joints.
        has_joint_forces: whether N (Eq. 1) holds joint springs or joint damping
            (:meth:`joint_spring_force`).
        source: the mechanism description file (YAML) the mechanism was read from, which may
            hold its ``actuation:`` section; None for a mechanism built in code.
        num_positions, num_velocities: sizes of the plant's q and v (its state layout).
        plant: a finalized, continuous, query-only Drake ``MultibodyPlant`` of the mechanism
            (the tree the reduced dynamics are projected from; checks read Drake's quantities
            from it). Nothing may change it.
        ball_constraints: the loop closures as written in the model: each has ``body_A``,
            ``p_AP`` (point P in body A), ``body_B``, ``p_BQ``; P and Q coincide on the closure.
            Empty for a tree.
    """

    name: str
    n_macro: int
    n_micro: int
    task_dim: int
    phi0: np.ndarray
    home_pose: np.ndarray
    actuator_names: tuple[str, ...]
    actuator_phi_indices: np.ndarray
    phi_labels: tuple[str, ...]
    phi_lower: np.ndarray
    phi_upper: np.ndarray
    phi_position_indices: np.ndarray
    phi_velocity_indices: np.ndarray
    payload_mass: float
    payload_body_name: str
    default_torque_limits: tuple[float, float]
    effort_limits: np.ndarray
    prismatic_joints: tuple[str, ...]
    has_joint_forces: bool
    source: Path | None
    num_positions: int
    num_velocities: int
    plant: Any
    ball_constraints: tuple[Any, ...]

    @property
    def n_phi(self) -> int: ...

    def measured(self, plant_state) -> Measurement:
        """phi, phidot (and a warm start) from the plant's state (q, v): phi =
        q[phi_position_indices], phidot = v[phi_velocity_indices]."""

    def solve_closure(self, phi, hint=None) -> ClosureSolution:
        """The assembled configuration at phi (Newton warm-started from ``hint``, a nearby
        ClosureSolution, else from the home closure). Raises ClosureError when it cannot close."""

    def closure_residual(self, q) -> float:
        """The largest loop opening [m] of a plant configuration q (0 for a tree)."""

    def joint_spring_force(self, phi, phidot, hint=None, *, scratch=None) -> np.ndarray:
        """T_k (n_phi): the joint springs' and dampers' generalized force in phi's coordinates
        at (phi, phidot) on the closure; N (Eq. 1) already holds -T_k. Zero when
        :attr:`has_joint_forces` is False."""

    def compiled_kernel(self) -> Any:
        """This mechanism packed for the compiled kernel (a
        :class:`~mami_drake.kernels.mechanism.MechanismKernel`), built and checked against
        the mechanism once per object.

        Raises:
            KernelUnavailable (:mod:`mami_drake.kernels.mechanism`): the kernel cannot
                reproduce this mechanism (the message says why); callers then run the
                Python path.
        """

    def make_scratch(self) -> Any:
        """A new scratch object (e.g. Drake plant contexts) for :meth:`step` and
        :meth:`reduced_state`. A LeafSystem keeps one per Context in a cache entry, so no
        plant context is shared between Contexts."""

    def step(self, phi, phidot, hint=None, *, scratch=None) -> ModelStep:
        """Both closures, their task terms, I* and N at (phi, phidot) (Eqs. 1-3, 13-14).

        ``scratch`` (from :meth:`make_scratch`) is overwritten whole; None uses the
        mechanism's own. The result depends only on (phi, phidot) (and on ``hint`` only
        through which assembly mode Newton converges to)."""

    def reduced_state(self, phi, phidot, hint=None, *, scratch=None) -> ReducedState:
        """The closure, v, I* and N at (phi, phidot): what a plant integrating Eq. 1 needs."""

    def task_bias(self, step: ModelStep, phidot) -> np.ndarray:
        """Gdot(phi) phidot of the actual closure at ``step``'s configuration, for another
        ``phidot`` (the velocity-product split of Proposition 4, Eqs. 8-9)."""

    def payload_sensitivity(self, step: ModelStep) -> tuple[np.ndarray, np.ndarray]:
        """(I_m, N_m) = d(I*, N)/dm at the step: I* = I_0 + m I_m, N = N_0 + m N_m."""

    def inverse(self, u, phi_s=None, hint=None) -> ClosureSolution:
        """The configuration placing the end effector at u with the small joints at phi_s
        (phi_s0 when None), warm-started from ``hint`` (a nearby ClosureSolution) where the
        mechanism's inverse is iterative. Raises ClosureError when u is out of reach."""

    def with_payload_mass(self, mass: float) -> MacroMicroMechanism:
        """The same mechanism with another payload mass (the true plant of a study)."""

    def AddToBuilder(
        self, builder, *, time_step: float, discrete_contact_approximation: str = "sap", before_finalize=None
    ) -> SapPlant:
        """Adds the mechanism (with this payload) to ``builder`` as a discrete SAP plant;
        ``before_finalize(plant, instance)``, when given, is called just before Finalize (to add
        parts such as motor rotors)."""

    def MakeGeometryPlant(self, scene_graph):
        """A finalized, query-only plant registered with ``scene_graph`` (for drawing)."""
