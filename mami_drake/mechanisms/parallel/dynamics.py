"""Reduced dynamics of the closed chain in the actuated coordinates (paper Eq. 1).

With v = S(phi) phidot and vdot = S phiddot + s(phi, phidot) on the loop closure
(:meth:`MamiKinematics.generalized_velocity_map`; S spans the null space of the
closure Jacobian), the tree's equations M vdot + C(q, v) v - tau_g = B u + J_c^T lambda
projected onto S (S^T J_c^T = 0, S^T B = I because the actuated rows of S are the
identity and the passive joints carry no actuator) give

    I*(phi) phiddot + N(phi, phidot) = T_phi,                               (Eq. 1)
    I* = S^T M S,     N = S^T (C v - tau_g + M s).

M, C v and tau_g are Drake's tree quantities (``CalcMassMatrix``, ``CalcBiasTerm``,
``CalcGravityGeneralizedForces``). Both I* and N are affine in the plate mass m
(docs/paper-errata.md §3.9): I* = I_0 + m I_m, N = N_0 + m N_m.

On the paper's mechanism every joint turns about the vertical and gravity is vertical
(section 3.4: the plane of motion is horizontal), so tau_g = 0 identically; this is
checked once per model (:meth:`ReducedDynamics._tau_g_vanishes`) and the term skipped.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.multibody.tree import RevoluteJoint

from mami_drake.mechanisms.base import (
    ClosureSolution,
    Measurement,
    ModelStep,
    ReducedState,
    SapPlant,
    as_vector,
)
from mami_drake.mechanisms.parallel.geometry import ModelParameters
from mami_drake.mechanisms.parallel.kinematics import NUM_LEGS, MamiKinematics, TaskKinematics
from mami_drake.mechanisms.parallel.sdf import PAPER_PHI_NAMES, AddMamiPlant, MakeMamiGeometryPlant, MamiPlant

__all__ = ["ReducedDynamics", "MamiModel", "ModelStep", "ParallelMechanism"]

_as_vector = as_vector


class ReducedDynamics:
    """I*(phi) and N(phi, phidot) from Drake's tree dynamics.

    Holds one plant context of its own. It is overwritten whole (all positions and
    velocities) on each call, so the object has no memory between calls and may be
    used from a Calc method.
    """

    def __init__(self, mami: MamiPlant, kinematics: MamiKinematics):
        self.mami = mami
        self.kinematics = kinematics
        self.plant = mami.plant
        self.context = self.plant.CreateDefaultContext()
        self._nq = self.plant.num_positions()
        self._x = np.zeros(self._nq + self.plant.num_velocities())
        self._gravity_free = self._tau_g_vanishes()

    @property
    def gravity_free(self) -> bool:
        """Whether tau_g vanishes identically on this plant (so N omits it; see :meth:`_tau_g_vanishes`)."""
        return self._gravity_free

    def _tau_g_vanishes(self, samples: int = 5, atol: float = 1e-12) -> bool:
        """Whether tau_g(q) = 0 for every q, so that N may omit it (checked once, at construction).

        True when gravity is zero, or when every joint is revolute with its axis parallel
        to gravity at the home pose and tau_g vanishes (to ``atol``) at ``samples`` random
        configurations. Parallel axes at home stay parallel everywhere (every body then
        only turns about the gravity direction), so gravity does no work on any motion
        and tau_g = -dV/dq = 0 identically; the random samples confirm it numerically.
        Otherwise :meth:`evaluate` keeps the term. (A gravity field changed on the plant
        after this object is built is not seen: build a new model instead.)
        """
        plant = self.plant
        ctx = plant.CreateDefaultContext()
        g = plant.gravity_field().gravity_vector()
        g_norm = float(np.linalg.norm(g))
        if g_norm == 0.0:
            return True
        for index in plant.GetJointIndices():
            joint = plant.get_joint(index)
            if joint.num_velocities() == 0:
                continue
            if not isinstance(joint, RevoluteJoint):
                return False
            axis_W = joint.frame_on_parent().CalcPoseInWorld(ctx).rotation().multiply(joint.revolute_axis())
            if np.linalg.norm(np.cross(axis_W, g / g_norm)) > 1e-12:
                return False
        rng = np.random.default_rng(0)
        for _ in range(samples):
            plant.SetPositions(ctx, rng.uniform(-np.pi, np.pi, plant.num_positions()))
            if np.max(np.abs(plant.CalcGravityGeneralizedForces(ctx))) > atol:
                return False
        return True

    def evaluate(self, tk: TaskKinematics, phidot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(I*, N) at the closure of ``tk`` with actuated velocity ``phidot`` (Eq. 1)."""
        inertia, bias, _ = self.evaluate_with_velocity(tk, phidot)
        return inertia, bias

    def evaluate_with_velocity(self, tk: TaskKinematics, phidot: np.ndarray, context=None):
        """(I*, N, v) at the closure of ``tk`` with actuated velocity ``phidot`` (Eq. 1).

        I* = S^T M S (symmetrized), N = S^T (C v - tau_g + M s), with v = S phidot and
        S, s from :meth:`MamiKinematics.generalized_velocity_map`. One
        ``SetPositionsAndVelocities`` and two Drake calls (three when tau_g is not zero).
        """
        S, s = self.kinematics.generalized_velocity_map(tk)
        plant = self.plant
        ctx = self.context if context is None else context
        x = self._x
        x[: self._nq] = tk.solution.q
        np.matmul(S, phidot, out=x[self._nq :])  # v = S phidot
        plant.SetPositionsAndVelocities(ctx, x)
        M = plant.CalcMassMatrix(ctx)
        Cv = plant.CalcBiasTerm(ctx)
        if not self._gravity_free:
            Cv = Cv - plant.CalcGravityGeneralizedForces(ctx)
        inertia = S.T @ (M @ S)
        inertia = 0.5 * (inertia + inertia.T)
        bias = S.T @ (Cv + M @ s)
        return inertia, bias, x[self._nq :].copy()

    def kinetic_energy(self, q: np.ndarray, v: np.ndarray) -> float:
        """The plant's kinetic energy of a full state (for checks)."""
        self.plant.SetPositionsAndVelocities(self.context, np.concatenate([q, v]))
        return self.plant.CalcKineticEnergy(self.context)


class MamiModel:
    """The paper's parallel mechanism: a :class:`~mami_drake.mechanisms.base.MacroMicroMechanism`
    with closed-form closure kinematics and Drake's reduced dynamics.

    Besides the mechanism interface (``step``, ``measured``, ``payload_sensitivity``, ...),
    it answers the parallel mechanism's own questions::

        model = MamiModel()                       # the SDF, 30 kg plate
        sol = model.solve_closure(phi)            # full configuration, Newton
        u = model.end_effector_pose(phi)          # f(phi)
        G_l, G_s = model.task_jacobians(phi)      # Eq. 2
        I, N = model.reduced_dynamics(phi, phidot)  # Eq. 1

    Args:
        parameters: overrides (plate mass, payload error, link masses, time step).
        model_path: another SDF of the same mechanism.
    """

    def __init__(
        self,
        parameters: ModelParameters = ModelParameters(),
        *,
        model_path=None,
        mami: MamiPlant | None = None,
    ):
        self.mami = mami if mami is not None else AddMamiPlant(None, parameters, model_path=model_path)
        self.parameters = self.mami.parameters
        self.plant = self.mami.plant
        self.kinematics = MamiKinematics(self.mami)
        self.dynamics = ReducedDynamics(self.mami, self.kinematics)
        self._plate_gyration = None
        self._kernel = None
        self._model_path = model_path
        kin = self.kinematics
        self.phi_position_indices, self.phi_velocity_indices = kin.phi_indices()
        # phidot's entries in the plant state x = (q, v), for measured().
        self._phidot_x = kin.num_positions + self.phi_velocity_indices
        joints = self.mami.actuated_joints
        self.actuator_names = tuple(j.name() for j in joints)
        self.actuator_phi_indices = self.mami.actuator_phi_indices()
        self.phi_lower = np.array([j.position_lower_limits()[0] for j in joints])
        self.phi_upper = np.array([j.position_upper_limits()[0] for j in joints])
        self.home_pose = kin.home_pose.copy()
        # The paper's names in phi's order: phi_1, phi_3, phi_5 large, phi_2, phi_4, phi_6 small.
        paper = self.mami.paper_phi_indices()
        self.phi_labels = tuple(PAPER_PHI_NAMES[int(np.where(paper == i)[0][0])] for i in range(self.n_phi))
        self.num_positions = kin.num_positions
        self.num_velocities = kin.num_velocities

    # ------------------------------------------------------- the mechanism interface
    name = "parallel"
    n_macro = NUM_LEGS
    n_micro = NUM_LEGS
    task_dim = 3
    n_phi = 2 * NUM_LEGS

    @property
    def payload_body_name(self) -> str:
        """The name of the body whose mass is the payload (the plate)."""
        return self.mami.plate.name()

    prismatic_joints: tuple[str, ...] = ()
    """Every actuated joint of the paper's mechanism turns."""
    has_joint_forces = False
    """The SDF has no joint springs or damping."""
    source = None
    """Built in code from its SDF: no mechanism description file (so no ``actuation:`` section)."""

    @property
    def ball_constraints(self) -> tuple:
        """The loop closures of legs 2 and 3 as written in the SDF."""
        return self.mami.ball_constraints

    def joint_spring_force(self, phi, phidot, hint=None, *, scratch=None) -> np.ndarray:
        """T_k = 0: the paper's mechanism has no joint springs or damping (validates its arguments)."""
        as_vector("phi", phi, self.n_phi)
        as_vector("phidot", phidot, self.n_phi)
        return np.zeros(self.n_phi)

    default_torque_limits = (250.0, 8.0)
    """Largest |torque| of each (macro, micro) actuator [N m], when a scenario sets none.

    Sized for the paper's motion with a 100 % margin. In the horizontal plane gravity does no
    work, so the torques are those that accelerate the links and the plate: over the paper's
    comparison (every controller but Prop. 2, both plants, +-20 % payload) the macro joints
    peak at 126-137 N m (a 20 kg, 1 m proximal and distal link pair carrying a third of the
    30 kg plate through 1.5 m/s^2) and the micro joints at 3.7-3.9 N m (a 5 kg, 5 cm link
    correcting the plate's error); 250 and 8 N m leave the paper's controllers unsaturated and
    stop a law that asks for much more (Prop. 2 asks its micro joints for 71 N m)."""

    @property
    def effort_limits(self) -> np.ndarray:
        """Each actuated joint's |torque| limit in phi's order [N m]: its group's
        (:attr:`default_torque_limits`; the three legs' actuators are alike)."""
        macro, micro = self.default_torque_limits
        return np.array([macro] * self.n_macro + [micro] * self.n_micro, dtype=float)

    @property
    def payload_mass(self) -> float:
        """The plate's mass with its payload [kg] (the payload body is the plate)."""
        return self.mami.plate_mass

    def measured(self, plant_state) -> Measurement:
        """phi, phidot from the plant's state (q, v); the hint is the measured q."""
        xs = np.asarray(plant_state, dtype=float)
        n = self.num_positions + self.num_velocities
        if xs.shape != (n,):
            raise ValueError(f"plant state must have shape ({n},), got {xs.shape}")
        return Measurement(xs[self.phi_position_indices], xs[self._phidot_x], xs[: self.num_positions])

    def make_scratch(self):
        """A plant context of this model's plant (overwritten whole by each evaluation)."""
        return self.plant.CreateDefaultContext()

    def reduced_state(self, phi, phidot, hint=None, *, scratch=None) -> ReducedState:
        """The closure, v = S phidot, I* and N at (phi, phidot) (Eq. 1)."""
        tk = self.kinematics.task_kinematics(phi, phidot, hint)
        inertia, bias, v = self.dynamics.evaluate_with_velocity(
            tk, as_vector("phidot", phidot, NUM_LEGS * 2), scratch
        )
        return ReducedState(tk.solution, v, inertia, bias)

    def task_bias(self, step: ModelStep, phidot) -> np.ndarray:
        """Gdot(phi) phidot at the step's configuration for another phidot (Eqs. 8-9)."""
        return self.kinematics.task_kinematics(step.phi, phidot, step.actual.solution).Gdot_phidot

    def payload_sensitivity(self, step: ModelStep) -> tuple[np.ndarray, np.ndarray]:
        """(I_m, N_m): see :meth:`mass_derivative`."""
        return self.mass_derivative(step.actual)

    def inverse(self, u, phi_s=None, hint=None) -> ClosureSolution:
        """The closed-form inverse (:func:`~mami_drake.mechanisms.parallel.inverse.inverse_closure`);
        ``hint`` is not needed and ignored."""
        from mami_drake.mechanisms.parallel.inverse import inverse_closure

        return inverse_closure(self.kinematics, u, phi_s)

    def closure_residual(self, q) -> float:
        """The largest loop opening [m] of a plant configuration q (e.g. SAP's, whose loops
        close only to its compliance): legs 2 and 3's tips against the plate that leg 1 places."""
        q = np.asarray(q, dtype=float)
        kin = self.kinematics
        r = kin.residual(kin.phi_from_positions(q), kin.y_from_positions(q)).reshape(NUM_LEGS, 2)
        return float(np.max(np.linalg.norm(r, axis=1)))

    def compiled_kernel(self):
        """This mechanism packed for the compiled kernel (:mod:`mami_drake.kernels`), built
        and checked against this implementation once per model.

        Raises:
            KernelUnavailable: the kernel cannot reproduce this model (see its message).
        """
        if self._kernel is None:
            self._kernel = _pack_kernel(self)
        return self._kernel

    def with_payload_mass(self, mass: float) -> MamiModel:
        """The same SDF with the plate's mass (and its inertia, uniform density) set to ``mass``."""
        if not (isinstance(mass, (int, float)) and math.isfinite(mass) and mass > 0):
            raise ValueError(f"payload mass must be a positive finite number of kg, got {mass!r}")
        params = self.parameters.replace(plate_mass=float(mass), payload_error=0.0)
        return MamiModel(params, model_path=self._model_path)

    def AddToBuilder(
        self, builder, *, time_step: float, discrete_contact_approximation: str = "sap", before_finalize=None
    ) -> SapPlant:
        """Adds the SDF (this plate mass) to ``builder`` as a discrete SAP plant
        (``before_finalize(plant, instance)`` adds parts before it is finalized)."""
        params = self.parameters.replace(
            time_step=time_step, discrete_contact_approximation=discrete_contact_approximation
        )
        mami = AddMamiPlant(builder, params, model_path=self._model_path, before_finalize=before_finalize)
        return SapPlant(mami.plant, mami.scene_graph, mami.model_instance)

    def MakeGeometryPlant(self, scene_graph):
        """A query-only plant of the SDF registered with ``scene_graph`` (for drawing)."""
        return MakeMamiGeometryPlant(scene_graph, self.parameters, model_path=self._model_path)

    # Kinematics, delegated (see MamiKinematics for the documentation).
    @property
    def plate_mass(self) -> float:
        return self.mami.plate_mass

    @property
    def phi0(self) -> np.ndarray:
        return self.kinematics.phi0.copy()

    def solve_closure(self, phi, guess=None):
        return self.kinematics.solve_closure(phi, guess)

    def end_effector_pose(self, phi, guess=None):
        return self.kinematics.end_effector_pose(phi, guess)

    def virtual_end_effector_pose(self, phi, guess=None):
        return self.kinematics.virtual_end_effector_pose(phi, guess)

    def task_jacobians(self, phi, guess=None):
        return self.kinematics.task_jacobians(phi, guess)

    def velocity_product(self, phi, phidot, guess=None):
        return self.kinematics.velocity_product(phi, phidot, guess)

    def virtual_task_jacobian(self, phi, guess=None) -> np.ndarray:
        """G_hat_l (3x3), the virtual pose's Jacobian w.r.t. phi_l (Eqs. 14, 40)."""
        tk = self.kinematics.virtual_task_kinematics(phi, np.zeros(6), guess)
        return tk.G_l.copy()

    def virtual_velocity_product(self, phi, phidot, guess=None) -> np.ndarray:
        """G_hat_dot phidot_l (Eq. 41)."""
        return self.kinematics.virtual_task_kinematics(phi, phidot, guess).Gdot_phidot

    def reduced_dynamics(self, phi, phidot, guess=None) -> tuple[np.ndarray, np.ndarray]:
        """(I*(phi), N(phi, phidot)) of Eq. 1."""
        tk = self.kinematics.task_kinematics(phi, phidot, guess)
        return self.dynamics.evaluate(tk, np.asarray(phidot, dtype=float))

    def step(self, phi, phidot, hint=None, *, scratch=None) -> ModelStep:
        """All of one control step's model work: both closures, G~, H~ phidot, I*, N.

        ``hint`` warm-starts the actual closure (e.g. the plant's measured q); the
        virtual closure starts from the actual one.
        """
        kin = self.kinematics
        phi = _as_vector("phi", phi, 2 * NUM_LEGS)
        phidot = _as_vector("phidot", phidot, 2 * NUM_LEGS)
        # Same work as task_kinematics + virtual_task_kinematics, validating once.
        actual = kin._task(phi, phidot, kin._guess(hint))
        phi_v = phi.copy()
        phi_v[NUM_LEGS:] = kin.phi0[NUM_LEGS:]
        phidot_v = phidot.copy()
        phidot_v[NUM_LEGS:] = 0.0
        virtual = kin._virtual_task(phi_v, phidot_v, actual.solution.y)
        inertia, bias, v = self.dynamics.evaluate_with_velocity(actual, phidot, scratch)
        return ModelStep(actual, virtual, inertia, bias, phidot, v)

    @property
    def plate_gyration(self) -> np.ndarray:
        """W = diag(1, 1, k^2): the plate's spatial inertia per unit mass in the plane.

        k^2 = I_zz / m about the plate's centre of mass, read from the plant; the plate
        frame's origin must be its centre of mass (the centroid), as in the SDF.
        """
        if self._plate_gyration is None:
            plate = self.mami.plate
            ctx = self.plant.CreateDefaultContext()
            M = plate.CalcSpatialInertiaInBodyFrame(ctx)
            if np.linalg.norm(M.get_com()) > 1e-12:
                raise ValueError("the plate frame's origin must be the plate's centre of mass")
            k2 = M.CalcRotationalInertia().get_moments()[2] / M.get_mass()
            self._plate_gyration = np.array([1.0, 1.0, k2])
        return self._plate_gyration

    def mass_derivative(self, actual: TaskKinematics) -> tuple[np.ndarray, np.ndarray]:
        """(I_m, N_m) = d(I*, N)/dm, the derivatives w.r.t. the plate mass m.

        The plate (centre of mass at the origin of u = (x, y, theta)) contributes
        m G^T W G to I* and m G^T W Gdot phidot to N (a planar rigid body has no
        gyroscopic term), with W = :attr:`plate_gyration`. So I* = I_0 + m I_m and
        N = N_0 + m N_m (docs/paper-errata.md §3.9) with I_m = G^T W G, N_m = G^T W Gdot phidot,
        from the task kinematics alone: no second evaluation of the tree.
        """
        G = actual.G
        WG = self.plate_gyration[:, None] * G
        return G.T @ WG, WG.T @ actual.Gdot_phidot

    def forward_dynamics(self, phi, phidot, torque, guess=None) -> np.ndarray:
        """phiddot = I*^-1 (T - N)."""
        inertia, bias = self.reduced_dynamics(phi, phidot, guess)
        return np.linalg.solve(inertia, np.asarray(torque, dtype=float) - bias)


def _pack_kernel(model: MamiModel):
    """The parallel mechanism for the compiled kernel: its closed-form closure (the legs'
    geometry and the configuration's slots in q and v) and the tree's dynamics read from Drake."""
    from mami_drake.kernels import compiled as K
    from mami_drake.kernels.mechanism import KernelUnavailable, MechanismKernel, Packer, planar_tree

    if not model.dynamics.gravity_free:
        raise KernelUnavailable("gravity does work on this mechanism (the kernel has no gravity term)")
    kin = model.kinematics
    layout = kin.kernel_layout()
    p = Packer()
    p.sizes_and_tree(K.KIND_PARALLEL, model, planar_tree(model.plant), max_iterations=kin.max_iterations,
                     tolerance=kin.tolerance)
    p.floats(K.H_F_GEOM, layout["geometry"])
    p.floats(K.H_F_YHOME, kin.y_home)
    p.floats(K.H_F_W, model.plate_gyration)
    p.ints(K.H_I_QSLOT, layout["q_slots"])
    p.ints(K.H_I_VSLOT, layout["v_slots"])
    p.ints(K.H_I_PHIX, model.phi_position_indices)
    p.ints(K.H_I_PHIDOTX, model.num_positions + model.phi_velocity_indices)
    kernel = MechanismKernel(*p.arrays(), model)
    kernel.check_tree()
    return kernel


ParallelMechanism = MamiModel
"""The paper's three-leg parallel mechanism (the name it has in the mechanism registry)."""
