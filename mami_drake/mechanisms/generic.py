"""A macro-micro mechanism for any Drake ``MultibodyPlant``: a model file plus a short YAML.

:class:`DrakeMechanism` implements :class:`~mami_drake.mechanisms.base.MacroMicroMechanism`
with Drake's own kinematics and dynamics, for any SDF or URDF model whose loops are closed
by ``<drake:ball_constraint>`` elements (or that is a tree). What the model file cannot
say (which joints are macro and micro, the micro joints' nominal positions, the end effector,
the payload, and optionally joint springs) is given by a :class:`MechanismDescription`, read
from a YAML file by :func:`load_mechanism_description`::

    name: parallel
    model: mami_parallel.sdf            # relative to the YAML file's folder
    macro_joints: [leg1_large_joint, leg2_large_joint, leg3_large_joint]
    micro_joints: [leg1_small_joint, leg2_small_joint, leg3_small_joint]
    micro_nominal: [0.0, 0.0, 0.0]
    end_effector_frame: plate
    payload_body: plate
    joint_springs:                      # optional: joint -> {stiffness, damping, nominal}
      leg1_small_joint: {stiffness: 50.0, damping: 0.1}

The rule on a mechanism: exactly 3 macro and 3 micro joints (n_macro = n_micro = task_dim = 3:
the task is planar, and G_l, G_s and G~ are square), each a 1-dof revolute or prismatic joint
with an actuator (phi of a prismatic joint in m, its effort in N); passive joints may be any
joint whose qdot = v. The module is split by concept: :mod:`.description` (the YAML),
:mod:`.model_file` (the XML edits before parsing: payload mass, URIs, ball constraints) and
:mod:`.solvers` (closure Newton, velocity map, task terms, dynamics); this module builds and
checks the mechanism and implements the interface.

The actuated coordinates are phi = (phi_l, phi_s) (the listed joints, in that order);
every other joint coordinate is passive. On the loop closure (paper Eqs. 1-3):

- closure: the passive coordinates q_p solve r(q) = 0, r_k = p_BP_k - p_BQ_k for each ball
  constraint k (P_k fixed on body A_k, Q_k on B_k; the loop's opening written in B_k, so
  |r_k| = |p_W(P_k) - p_W(Q_k)|), by Gauss-Newton (least squares: in a planar mechanism the
  z rows of r vanish identically and are left out of the steps) with backtracking,
  warm-started from a hint (a ClosureSolution or a plant q), else from the home closure;
- velocity map: with J = dr/dv = [J_a J_p] (``CalcJacobianTranslationalVelocity`` of P_k
  measured in B_k), v = S phidot with S's actuated rows the identity and its passive
  rows -J_p^+ J_a, and vdot = S phiddot + s with s_p = -J_p^+ (Jdot v) (Jdot v from
  ``CalcBiasTranslationalAcceleration``), s_a = 0;
- task terms: u = (x, y, theta) of the end-effector frame (theta its yaw about +z from its
  yaw at phi0); with J_E the rows (v_x, v_y, w_z) of ``CalcJacobianSpatialVelocity`` and
  a_E the same rows of ``CalcBiasSpatialAcceleration``, G = J_E S (Eq. 2) and
  Gdot phidot = J_E s + a_E (Eq. 3); the virtual closure (Eqs. 13-14, 40-41) is the same
  at (phi_l, phi_s0) with phidot_s = 0 and the micro columns of its G zeroed;
- reduced dynamics: I* = S^T M S (symmetrized) and N = S^T (C v - tau_g + M s) - T_k (Eq. 1)
  from ``CalcMassMatrix``, ``CalcBiasTerm`` and ``CalcGravityGeneralizedForces``, with
  T_k = S^T tau_k the joint springs' and dampers' generalized force, tau_k = -k (q - q0) - d qdot
  per joint (the description's ``joint_springs`` and any in the model file; on the SAP plant
  they are Drake's ``PrismaticSpring`` / ``RevoluteSpring`` and joint damping), so both plants
  and the controllers' model hold them; :meth:`DrakeMechanism.joint_spring_force` gives T_k;
- payload sensitivity: I* and N are linear in the bodies' spatial inertias, and scaling
  the payload's mass scales its whole spatial inertia (uniform density, centre of mass
  fixed), so (I_m, N_m) are the same formulas evaluated in a second context in which the
  payload has unit mass and every other body (and every rotor) none: exact, no
  differencing (the joint forces do not scale with the payload: not in N_m).

The query plant is continuous (time_step = 0) and private. Its contexts (the object's own
scratch, any :meth:`DrakeMechanism.make_scratch`, and the unit-payload context) are
overwritten whole on every call, so the object has no memory between calls (the same
inputs give the same outputs whatever was called before).

phi0 is the macro joints' default positions (the model's zero configuration) with the
micro joints at micro_nominal; the loops must close there, starting Newton from the
model's default configuration (a model whose default configuration is slightly open is
accepted: the home closure is then Newton's solution, not the file's configuration).
"""

from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import numpy as np
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import AddMultibodyPlant, MultibodyPlant, MultibodyPlantConfig
from pydrake.multibody.tree import (
    BodyIndex,
    ForceElementIndex,
    JacobianWrtVariable,
    PrismaticJoint,
    PrismaticSpring,
    RevoluteJoint,
    RevoluteSpring,
    SpatialInertia,
    UniformGravityFieldElement,
)

from mami_drake.mechanisms.base import (
    ClosureError,
    ClosureSolution,
    Measurement,
    ModelStep,
    ReducedState,
    SapPlant,
    TaskKinematics,
    as_vector,
)
from mami_drake.mechanisms.description import (
    TASK_DIM,
    JointSpring,
    MechanismDescription,
    load_mechanism_description,
)
from mami_drake.mechanisms.model_file import (
    BallConstraint,
    absolute_uris,
    ball_constraints,
    override_payload,
    package_xml,
    parse_xml,
)
from mami_drake.mechanisms.solvers import DrakeSolvers, Scratch, StepCache

__all__ = [
    "BallConstraint",
    "DrakeMechanism",
    "JointSpring",
    "MechanismDescription",
    "load_mechanism_description",
]

# Joint types whose qdot = v (so Newton may update q with a v-space step, and S, s apply
# to qdot as well as to v).
_QDOT_IS_V = {"revolute", "prismatic", "planar", "universal", "screw", "weld"}
_SAP_FAMILY = ("sap", "similar", "lagged")


class DrakeMechanism(DrakeSolvers):
    """A macro-micro mechanism from a model file and a :class:`MechanismDescription`.

    Args:
        description: the mechanism description (see :func:`load_mechanism_description`).
        payload_mass: the payload body's mass [kg] (its inertia scaled with it); the
            model's own when None. Applied to the model text before parsing, so every
            plant made from this object (the query plant, :meth:`AddToBuilder`,
            :meth:`MakeGeometryPlant`) has it as its default.
        tolerance: loop-closure tolerance [m] (largest constraint residual norm).
        max_iterations: Newton iterations allowed per solve.

    Raises:
        MechanismError: the model does not match the description or is not a MAMI
            mechanism (the message names the file, the field and the reason).
    """

    task_dim = TASK_DIM

    def __init__(
        self,
        description: MechanismDescription,
        *,
        payload_mass: float | None = None,
        tolerance: float = 1e-13,
        max_iterations: int = 50,
    ):
        desc = description
        if payload_mass is not None and not (
            isinstance(payload_mass, (int, float)) and math.isfinite(payload_mass) and payload_mass > 0
        ):
            raise ValueError(f"payload mass must be a positive finite number of kg, got {payload_mass!r}")
        self.description = desc
        self.name = desc.name
        self.tolerance = float(tolerance)
        self.max_iterations = int(max_iterations)
        self._payload_override = None if payload_mass is None else float(payload_mass)
        self._kernel = None  # compiled_kernel(), packed on first use
        root, self._file_type = parse_xml(desc)
        self.ball_constraints = ball_constraints(desc, root, self._file_type)
        if self._payload_override is not None:
            override_payload(desc, root, self._file_type, self._payload_override)
            absolute_uris(root, desc.model.parent)
            self._text = ET.tostring(root, encoding="unicode")
        else:
            self._text = None  # parse the file itself
        self.plant = MultibodyPlant(time_step=0.0)
        self._instance = self._parse_into(self.plant)
        self.plant.Finalize()
        self._check_and_index()
        self._make_contexts()
        self._find_active_rows()
        self._check_home()

    @classmethod
    def from_yaml(cls, path, *, payload_mass: float | None = None) -> DrakeMechanism:
        """The mechanism described by the YAML file at ``path``."""
        return cls(load_mechanism_description(path), payload_mass=payload_mass)

    # ----------------------------------------------------------------- construction
    def _parse_into(self, plant: MultibodyPlant):
        desc = self.description
        parser = Parser(plant)
        package = package_xml(desc.model)
        if package is not None:
            parser.package_map().AddPackageXml(str(package))
        try:
            if self._text is None:
                instances = parser.AddModels(str(desc.model))
            else:
                instances = parser.AddModelsFromString(self._text, self._file_type)
        except Exception as exc:  # Drake raises RuntimeError with the parser's diagnostic
            raise desc.error("model", f"Drake could not parse {desc.model}: {exc}") from exc
        if len(instances) != 1:
            raise desc.error("model", f"{desc.model} must hold exactly one model, it holds {len(instances)}")
        self._add_joint_springs(plant, instances[0])
        return instances[0]

    def _add_joint_springs(self, plant: MultibodyPlant, instance) -> None:
        """The description's joint springs: a Drake ``PrismaticSpring`` / ``RevoluteSpring``
        per stiffness and the joint's default damping (replacing the model file's) per damping."""
        desc = self.description
        for spring in desc.joint_springs:
            field = f"joint_springs: {spring.joint}"
            if not plant.HasJointNamed(spring.joint, instance):
                raise desc.error(field, f"no joint named '{spring.joint}' in {desc.model.name}")
            joint = plant.GetJointByName(spring.joint, instance)
            if isinstance(joint, PrismaticJoint):
                kind = PrismaticSpring
            elif isinstance(joint, RevoluteJoint):
                kind = RevoluteSpring
            else:
                raise desc.error(
                    field, f"joint '{spring.joint}' is a {joint.type_name()} joint; a joint spring needs a 1-dof "
                    "revolute or prismatic joint"
                )
            nominal = spring.nominal
            if nominal is None:
                if spring.joint in desc.micro_joints:
                    nominal = desc.micro_nominal[desc.micro_joints.index(spring.joint)]
                else:
                    nominal = float(joint.default_positions()[0])
            if spring.stiffness > 0:
                plant.AddForceElement(kind(joint, float(nominal), spring.stiffness))
            joint.set_default_damping(spring.damping)

    def _check_and_index(self) -> None:
        desc, plant = self.description, self.plant
        inst = self._instance
        for index in plant.GetJointIndices():
            joint = plant.get_joint(index)
            if joint.type_name() not in _QDOT_IS_V:
                raise desc.error(
                    "model",
                    f"joint '{joint.name()}' is a {joint.type_name()} joint; only joints with qdot = v "
                    f"({sorted(_QDOT_IS_V)}) are supported (weld a free root link to the world)",
                )
        if plant.num_positions() != plant.num_velocities():
            raise desc.error("model", "the model's q and v differ in size (a quaternion joint?)")
        actuated = {plant.get_joint_actuator(a).joint().index() for a in plant.GetJointActuatorIndices()}

        def joint(field, name):
            if not plant.HasJointNamed(name, inst):
                raise desc.error(field, f"no joint named '{name}' in {desc.model.name}")
            j = plant.GetJointByName(name, inst)
            if not isinstance(j, (RevoluteJoint, PrismaticJoint)):
                raise desc.error(
                    field, f"joint '{name}' is a {j.type_name()} joint; it must be a 1-dof revolute or prismatic joint"
                )
            if j.index() not in actuated:
                raise desc.error(
                    field, f"joint '{name}' is passive (it has no actuator) but is listed as actuated"
                )
            return j

        joints = tuple(joint("macro_joints", n) for n in desc.macro_joints) + tuple(
            joint("micro_joints", n) for n in desc.micro_joints
        )
        listed = {j.index(): i for i, j in enumerate(joints)}
        phi_of_actuator = []
        for a in plant.GetJointActuatorIndices():
            j = plant.get_joint_actuator(a).joint()
            if j.index() not in listed:
                raise desc.error(
                    "macro_joints, micro_joints",
                    f"joint '{j.name()}' has an actuator but is listed in neither macro_joints nor "
                    "micro_joints",
                )
            phi_of_actuator.append(listed[j.index()])
        if not plant.HasFrameNamed(desc.end_effector_frame, inst):
            raise desc.error(
                "end_effector_frame", f"no frame named '{desc.end_effector_frame}' in {desc.model.name}"
            )
        if not plant.HasBodyNamed(desc.payload_body, inst):
            raise desc.error("payload_body", f"no body named '{desc.payload_body}' in {desc.model.name}")
        self._ee = plant.GetFrameByName(desc.end_effector_frame, inst)
        self._payload = plant.GetBodyByName(desc.payload_body, inst)
        mass = self._payload.default_mass()
        if not (math.isfinite(mass) and mass > 0):
            raise desc.error(
                "payload_body", f"body '{desc.payload_body}' has mass {mass}; it must be positive"
            )
        if plant.num_constraints() != len(self.ball_constraints):
            raise desc.error(
                "model",
                f"the plant has {plant.num_constraints()} constraints but the file "
                f"{len(self.ball_constraints)} drake:ball_constraint elements: only ball constraints are "
                "supported as loop closures",
            )
        # Each loop's residual is written in its body B: r_k = p_BP_k - p_BQ_k (P_k on A_k), whose
        # derivatives are the velocity and acceleration of P_k measured in B_k: one Drake
        # call per loop for each of r, dr/dv and the bias.
        loops = []
        for k, ball in enumerate(self.ball_constraints):
            for body in (ball.body_A, ball.body_B):
                if not plant.HasBodyNamed(body, inst):
                    raise desc.error(
                        "model", f"drake:ball_constraint #{k + 1} names no body of the model: '{body}'"
                    )
            loops.append(
                (
                    plant.GetBodyByName(ball.body_A, inst).body_frame(),
                    ball.p_AP.reshape(3, 1).copy(),
                    plant.GetBodyByName(ball.body_B, inst).body_frame(),
                    ball.p_BQ.copy(),
                )
            )
        self._loops = tuple(loops)
        self._n_loops = len(self.ball_constraints)

        self.n_macro = desc.n_macro
        self.n_micro = desc.n_micro
        self.num_positions = plant.num_positions()
        self.num_velocities = plant.num_velocities()
        self._joints = joints
        self.actuator_names = tuple(j.name() for j in joints)
        self.actuator_phi_indices = np.array(phi_of_actuator, dtype=int)
        self.phi_lower = np.array([j.position_lower_limits()[0] for j in joints])
        self.phi_upper = np.array([j.position_upper_limits()[0] for j in joints])
        self._phi_q = np.array([j.position_start() for j in joints], dtype=int)
        self._phi_v = np.array([j.velocity_start() for j in joints], dtype=int)
        self.phi_position_indices = self._phi_q.copy()
        """phi's entries in the plant's q: phi = q[phi_position_indices]."""
        self.phi_velocity_indices = self._phi_v.copy()
        """phidot's entries in the plant's v: phidot = v[phi_velocity_indices]."""
        self.phi_labels = self.actuator_names
        """The joints' names (a generic mechanism has no paper numbering)."""
        self.source = desc.source
        """The description file this mechanism was read from (None when built in code)."""
        self._pas_q = np.setdiff1d(np.arange(self.num_positions), self._phi_q)
        self._pas_v = np.setdiff1d(np.arange(self.num_velocities), self._phi_v)
        self._q_default = plant.GetDefaultPositions()
        self.phi0 = np.concatenate(
            [self._q_default[self._phi_q[: self.n_macro]], np.array(desc.micro_nominal)]
        )
        outside = (self.phi0 < self.phi_lower) | (self.phi0 > self.phi_upper)
        if outside.any():
            j = int(np.flatnonzero(outside)[0])
            field = "micro_nominal" if j >= self.n_macro else "macro_joints"
            where = "micro_nominal" if j >= self.n_macro else "the model's default position"
            raise desc.error(
                field,
                f"joint '{self.actuator_names[j]}' starts at {self.phi0[j]:.6g} ({where}), outside its limits "
                f"[{self.phi_lower[j]:.6g}, {self.phi_upper[j]:.6g}]",
            )
        self.payload_mass = float(mass)
        self.payload_body_name = desc.payload_body
        # The model file's actuator effort limits (<limit><effort>), inf where it gives none.
        effort = {plant.get_joint_actuator(a).joint().index(): plant.get_joint_actuator(a).effort_limit()
                  for a in plant.GetJointActuatorIndices()}
        macro = [effort[j.index()] for j in joints[: desc.n_macro]]
        micro = [effort[j.index()] for j in joints[desc.n_macro :]]
        self.default_torque_limits = (float(max(macro)), float(max(micro)))
        """Largest |torque| of each (macro, micro) actuator [N m] when a scenario sets none:
        the largest effort limit the model file gives each group (inf: unlimited)."""
        self.effort_limits = np.array(macro + micro, dtype=float)
        """Each actuated joint's effort limit in phi's order [N m, N for a slide] (inf: none):
        the model file's, what a scenario that sets no group limit applies per joint."""
        self.prismatic_joints = tuple(j.name() for j in joints if isinstance(j, PrismaticJoint))
        """The actuated joints that slide (their phi in m, their effort in N): the rest turn."""
        self._index_joint_forces()

    def _index_joint_forces(self) -> None:
        """The plant's joint springs and joint damping, for N (Eq. 1): per entry (q index,
        v index, stiffness, nominal) and the damping per velocity; any other force element
        but gravity is refused (the reduced dynamics would not see it)."""
        desc, plant = self.description, self.plant
        springs = []
        for i in range(plant.num_force_elements()):
            element = plant.get_force_element(ForceElementIndex(i))
            if isinstance(element, UniformGravityFieldElement):
                continue
            if isinstance(element, RevoluteSpring):
                nominal, stiffness = element.default_nominal_angle(), element.default_stiffness()
            elif isinstance(element, PrismaticSpring):
                nominal, stiffness = element.nominal_position(), element.stiffness()
            else:
                raise desc.error(
                    "model",
                    f"force element #{i} is a {type(element).__name__}: only joint springs (RevoluteSpring, "
                    "PrismaticSpring) and gravity enter the reduced dynamics",
                )
            joint = element.joint()
            springs.append((joint.position_start(), joint.velocity_start(), float(stiffness), float(nominal)))
        self._springs = tuple(springs)
        damping = np.zeros(self.num_velocities)
        for index in plant.GetJointIndices():
            joint = plant.get_joint(index)
            if joint.num_velocities():
                damping[joint.velocity_start() : joint.velocity_start() + joint.num_velocities()] += (
                    joint.default_damping_vector()
                )
        self._damping = damping
        self.has_joint_forces = bool(springs) or bool(np.any(damping))
        """True when the model has joint springs or joint damping (they are part of N)."""

    def _make_contexts(self) -> None:
        plant = self.plant
        self._world = plant.world_frame()
        self._wrt = JacobianWrtVariable.kV
        self._scratch = self.make_scratch()

    def _configure_unit_mass(self, ctx_m) -> None:
        """The sensitivity context: the payload at unit mass (its unit inertia and centre of
        mass unchanged), every other body massless, no reflected rotor inertia. Its M, C v
        and tau_g are d/dm of the real ones, since those are linear in the inertias."""
        plant = self.plant
        for i in range(1, plant.num_bodies()):
            body = plant.get_body(BodyIndex(i))
            if body.index() == self._payload.index():
                M = body.default_spatial_inertia()
                body.SetSpatialInertiaInBodyFrame(
                    ctx_m, SpatialInertia(1.0, M.get_com(), M.get_unit_inertia())
                )
            else:
                body.SetSpatialInertiaInBodyFrame(ctx_m, SpatialInertia.Zero())
        for a in plant.GetJointActuatorIndices():
            plant.get_joint_actuator(a).SetRotorInertia(ctx_m, 0.0)

    def _find_active_rows(self) -> None:
        """The rows of r that vary with q, and whether J_p restricted to them is square.

        In a planar mechanism the z rows of every ball constraint vanish identically (all
        axes are +z): their Jacobian rows are exactly zero at any q. Rows whose Jacobian is
        zero at the default and at four random configurations are dropped from the Newton
        steps and the velocity map (their residual still counts in the convergence test),
        so that J_p is square for a planar mechanism and its solves are LU solves.
        """
        desc = self.description
        n_rows = 3 * self._n_loops
        self._rows = np.arange(n_rows)
        self._square = False
        if not self._n_loops:
            if self._pas_v.size:
                raise desc.error(
                    "model",
                    f"the model is a tree but has {self._pas_v.size} passive coordinates: nothing "
                    "determines them",
                )
            return
        scr = self._scratch
        rng = np.random.default_rng(0)
        peak = np.zeros(n_rows)
        for k in range(5):
            q = self._q_default if k == 0 else rng.uniform(-np.pi, np.pi, self.num_positions)
            self._set_state(scr, q)
            peak = np.maximum(peak, np.max(np.abs(self._constraint_jacobian(scr)), axis=1))
        self._rows = np.flatnonzero(peak > 1e-14 * max(1.0, float(np.max(peak))))
        if self._rows.size < self._pas_v.size:
            raise desc.error(
                "model",
                f"the loops give {self._rows.size} independent constraint rows for {self._pas_v.size} "
                "passive coordinates: the passive joints are not determined by the actuated ones",
            )
        self._square = self._rows.size == self._pas_v.size

    def make_scratch(self) -> Scratch:
        """A new scratch object (a plant context and a state buffer) for :meth:`step`,
        :meth:`reduced_state` and :meth:`solve_closure`; each evaluation overwrites it whole."""
        n = self.num_positions + self.num_velocities
        ctx_m = self.plant.CreateDefaultContext()
        self._configure_unit_mass(ctx_m)
        return Scratch(self.plant.CreateDefaultContext(), n, Scratch(ctx_m, n))

    def _scratch_of(self, scratch) -> Scratch:
        if scratch is None:
            return self._scratch
        if isinstance(scratch, Scratch):
            return scratch
        raise TypeError(f"scratch must come from make_scratch(), got {type(scratch).__name__}")

    def _check_home(self) -> None:
        """The loops close at phi0, S is a velocity map there, and G_s, G_hat_l are invertible."""
        desc = self.description
        scr = self._scratch
        self._yaw0 = 0.0
        self._home_q = self._q_default.copy()
        q0 = self._q_default.copy()
        q0[self._phi_q] = self.phi0
        open0 = self._loop_norms(self._residual(scr, q0))
        try:
            home = self._closure(scr, self.phi0, q0)
            S, P, J_E, J = self._velocity_map(scr, home.q)
        except ClosureError as exc:
            how = ""
            if open0.size:
                k = int(np.argmax(open0))
                how = f" (at the default configuration loop {k + 1} is open by {open0[k]:.3g} m)"
            raise desc.error(
                "model",
                f"the loops do not close at phi0 = {np.array2string(self.phi0, precision=4)} "
                f"(macro joints at their default positions, micro joints at micro_nominal){how}: {exc}",
            ) from exc
        if self._pas_v.size:
            J_p = J[self._rows][:, self._pas_v]
            sv = np.linalg.svd(J_p, compute_uv=False)
            if not sv[-1] > 1e-9 * sv[0]:
                raise desc.error(
                    "model",
                    "the closure Jacobian w.r.t. the passive coordinates is singular at phi0 (singular "
                    f"values {np.array2string(sv, precision=3)}): the loops do not determine the passive "
                    "joints",
                )
        if J.size:
            leak = float(np.max(np.abs(J @ S)))
            if leak > 1e-9 * max(1.0, float(np.max(np.abs(J)))):
                raise desc.error(
                    "macro_joints, micro_joints",
                    f"the loops constrain the actuated joints at phi0 (|J S| = {leak:.3g}): the listed "
                    "joints cannot move independently",
                )
        # The task is planar: theta is the yaw, whose rate is w_z only if the end effector
        # turns about the vertical (its w_x, w_y vanish for every phidot at phi0).
        J_W = self.plant.CalcJacobianSpatialVelocity(
            scr.context, self._wrt, self._ee, np.zeros(3), self._world, self._world
        )
        tilt = float(np.max(np.abs(J_W[:2] @ S)))
        if tilt > 1e-9:
            raise desc.error(
                "end_effector_frame",
                f"frame '{desc.end_effector_frame}' does not turn about the vertical at phi0 (its angular "
                f"velocity has x, y components up to {tilt:.3g} rad/s per rad/s): the task (x, y, theta) "
                "must be planar",
            )
        X = self._ee.CalcPoseInWorld(scr.context)
        R = X.rotation().matrix()
        self._yaw0 = math.atan2(R[1, 0], R[0, 0])
        self._home_q = home.q.copy()
        self.home_pose = np.array([X.translation()[0], X.translation()[1], 0.0])
        self._home = ClosureSolution(
            home.phi, home.y, home.q, home.residual, home.iterations, self.home_pose.copy()
        )
        G = J_E @ S
        for field, block, what in (
            ("micro_joints", G[:, self.n_macro :], "G_s (the task Jacobian w.r.t. the micro joints)"),
            (
                "macro_joints",
                G[:, : self.n_macro],
                "G_hat_l (the virtual task Jacobian w.r.t. the macro joints)",
            ),
        ):
            sv = np.linalg.svd(block, compute_uv=False)
            if block.shape[0] != block.shape[1] or not sv[-1] > 1e-9 * sv[0]:
                raise desc.error(
                    field,
                    f"{what} is not invertible at phi0: shape {block.shape}, singular values "
                    f"{np.array2string(sv, precision=3)}",
                )

    # ----------------------------------------------------------------- kinematics internals
    # ----------------------------------------------------------------- the interface
    @property
    def n_phi(self) -> int:
        return self.n_macro + self.n_micro

    @property
    def home(self) -> ClosureSolution:
        """The closure at phi0."""
        return self._home

    def measured(self, plant_state) -> Measurement:
        """phi, phidot from the plant's state x = (q, v); the hint is the measured q."""
        xs = np.asarray(plant_state, dtype=float)
        n = self.num_positions + self.num_velocities
        if xs.shape != (n,):
            raise ValueError(f"plant state must have shape ({n},), got {xs.shape}")
        q = xs[: self.num_positions]
        v = xs[self.num_positions :]
        return Measurement(q[self._phi_q].copy(), v[self._phi_v].copy(), q.copy())

    def solve_closure(self, phi, hint=None, *, scratch=None) -> ClosureSolution:
        """The assembled configuration at phi (Newton from ``hint``, else from home)."""
        phi = as_vector("phi", phi, self.n_phi)
        return self._solved(self._scratch_of(scratch), phi, self._start(phi, hint))

    def step(self, phi, phidot, hint=None, *, scratch=None) -> ModelStep:
        """Both closures, their task terms, I* and N at (phi, phidot) (Eqs. 1-3, 13-14, 38-41).

        ``hint`` warm-starts the actual closure. The virtual closure at (phi_l, phi_s0),
        with phidot_s = 0, starts from the actual one moved to second order along
        phi_v - phi. ``extra`` holds the actual closure's velocity map (S, s, J_p^+, J_E).
        ``scratch`` (from :meth:`make_scratch`) is overwritten whole; None uses the object's.
        """
        scr = self._scratch_of(scratch)
        phi = as_vector("phi", phi, self.n_phi)
        phidot = as_vector("phidot", phidot, self.n_phi)
        actual, cache, v = self._task(scr, phi, phidot, self._start(phi, hint))
        inertia, bias = self._dynamics(scr, cache.S, cache.s)
        if self.has_joint_forces:
            bias = bias - cache.S.T @ self._joint_forces(actual.solution.q, v)
        phi_v = phi.copy()
        phi_v[self.n_macro :] = self.phi0[self.n_macro :]
        phidot_v = phidot.copy()
        phidot_v[self.n_macro :] = 0.0
        # Second-order predictor: along phi(t) = phi + t dphi the closure moves as
        # q(t) = q + t S dphi + t^2/2 s(dphi) + O(t^3) (qdot = v here), s(dphi) being the
        # acceleration bias at phidot = dphi; it saves Newton a step.
        dphi = phi_v - phi
        s_dphi = self._acceleration_terms(scr, cache.S, cache.P, cache.J_E, dphi)[1]
        q_v = actual.solution.q + cache.S @ dphi + 0.5 * s_dphi
        q_v[self._phi_q] = phi_v
        tv, _, _ = self._task(scr, phi_v, phidot_v, q_v)
        G_v = tv.G.copy()
        G_v[:, self.n_macro :] = 0.0  # Eq. 40: [G_hat_l 0]
        virtual = TaskKinematics(tv.solution, tv.u, G_v, G_v @ phidot, tv.Gdot_phidot, self.n_macro)
        return ModelStep(actual, virtual, inertia, bias, phidot, v, cache)

    def reduced_state(self, phi, phidot, hint=None, *, scratch=None) -> ReducedState:
        """The closure, v = S phidot, I* and N at (phi, phidot) (Eq. 1): no virtual closure."""
        scr = self._scratch_of(scratch)
        phi = as_vector("phi", phi, self.n_phi)
        phidot = as_vector("phidot", phidot, self.n_phi)
        sol = self._solved(scr, phi, self._start(phi, hint))
        S, P, J_E, _ = self._velocity_map(scr, sol.q)
        v, s, _ = self._acceleration_terms(scr, S, P, J_E, phidot)
        inertia, bias = self._dynamics(scr, S, s)
        if self.has_joint_forces:
            bias = bias - S.T @ self._joint_forces(sol.q, v)
        return ReducedState(sol, v, inertia, bias)

    def joint_spring_force(self, phi, phidot, hint=None, *, scratch=None) -> np.ndarray:
        """T_k = S^T tau_k (n_phi): the joint springs' and dampers' generalized force in phi's
        coordinates at (phi, phidot) on the closure; N (Eq. 1) already holds -T_k.

        tau_k = -k (q - q0) - d qdot per joint (``joint_springs`` of the description, and any
        joint spring or damping of the model file). Zero when the model has none.
        """
        phi = as_vector("phi", phi, self.n_phi)
        phidot = as_vector("phidot", phidot, self.n_phi)
        if not self.has_joint_forces:
            return np.zeros(self.n_phi)
        scr = self._scratch_of(scratch)
        sol = self._solved(scr, phi, self._start(phi, hint))
        S, _, _, _ = self._velocity_map(scr, sol.q)
        return S.T @ self._joint_forces(sol.q, S @ phidot)

    def task_bias(self, step: ModelStep, phidot) -> np.ndarray:
        """Gdot(phi) phidot at ``step``'s actual configuration for another phidot (Eqs. 8-9)."""
        phidot = as_vector("phidot", phidot, self.n_phi)
        cache = self._cache(step)
        scr = cache.scratch
        self._set_state(scr, step.q)
        return self._acceleration_terms(scr, cache.S, cache.P, cache.J_E, phidot)[2]

    def payload_sensitivity(self, step: ModelStep) -> tuple[np.ndarray, np.ndarray]:
        """(I_m, N_m) = d(I*, N)/dm: I* = I_0 + m I_m, N = N_0 + m N_m (docs/paper-errata.md §3.9).

        Exact: Eq. 1's formulas in the context where the payload has unit mass and
        nothing else has any (the payload's centre of mass and unit inertia fixed).
        """
        cache = self._cache(step)
        unit = cache.scratch.unit
        self._set_state(unit, step.q, step.v)
        return self._dynamics(unit, cache.S, cache.s)

    def _cache(self, step: ModelStep) -> StepCache:
        if isinstance(step.extra, StepCache):
            return step.extra
        # A step of another object: rebuild the velocity map at its configuration.
        scr = self._scratch
        self._set_state(scr, step.q)
        S, P, J_E, _ = self._velocity_map(scr, step.q)
        _, s, _ = self._acceleration_terms(scr, S, P, J_E, step.phidot)
        return StepCache(S, s, P, J_E, scr)

    def inverse(self, u, phi_s=None, hint=None) -> ClosureSolution:
        """The configuration placing the end effector at u with the micro joints at phi_s.

        Newton on f(phi_l, phi_s) - u over phi_l (G_l is square: n_macro = task_dim), with
        backtracking, from phi0 (or from ``hint``, a nearby ClosureSolution), each closure
        warm-started from the previous one. phi_s = phi_s0 when None.

        Raises:
            ClosureError: u is out of reach (no convergence, singular G_l, or the closure
                fails at the start); the message names the pose.
        """
        u = as_vector("u", u, self.task_dim)
        phi_s = self.phi0[self.n_macro :].copy() if phi_s is None else as_vector("phi_s", phi_s, self.n_micro)
        scr = self._scratch
        if isinstance(hint, ClosureSolution):
            phi, q = np.array(hint.phi, dtype=float), np.array(hint.q, dtype=float)
        else:
            phi, q = self.phi0.copy(), self._home_q.copy()
        phi[self.n_macro :] = phi_s
        tol = 1e-12  # [m] and [rad]: ~1e4 times the rounding of f at this scale
        it = 0

        def evaluate(phi_try, q_try):
            q_try = q_try.copy()
            q_try[self._phi_q] = phi_try
            sol = self._solved(scr, phi_try, q_try)
            e = sol.pose - u
            e[2] = math.remainder(e[2], 2 * math.pi)
            return sol, e, float(np.max(np.abs(e)))

        def unreachable(why, err, sol_phi):
            raise ClosureError(
                f"pose u={np.array2string(u, precision=6)} is out of reach with "
                f"phi_s={np.array2string(phi_s, precision=4)}: task residual {err:.3g} after {it} "
                f"Newton iterations ({why})",
                loop=0,
                residual=float(err),
                phi=sol_phi,
            )

        try:
            sol, e, err = evaluate(phi, q)
        except ClosureError as exc:
            raise ClosureError(
                f"pose u={np.array2string(u, precision=6)}: the inverse's start cannot close: {exc}",
                loop=exc.loop,
                residual=exc.residual,
                phi=exc.phi,
            ) from exc
        while not err <= tol:  # NaN-safe
            if it >= self.max_iterations:
                unreachable("no convergence", err, sol.phi)
            S, _, J_E, _ = self._velocity_map(scr, sol.q)
            G_l = (J_E @ S)[:, : self.n_macro]
            try:
                dphi = np.linalg.solve(G_l, e)
            except np.linalg.LinAlgError:
                unreachable("singular G_l", err, sol.phi)
            t = 1.0
            best = None
            while t >= 1e-4:
                phi_new = sol.phi.copy()
                phi_new[: self.n_macro] -= t * dphi
                try:
                    trial = evaluate(phi_new, sol.q + t * (S[:, : self.n_macro] @ -dphi))
                except ClosureError:
                    t *= 0.5
                    continue
                if trial[2] < err:
                    best = trial
                    break
                t *= 0.5
            it += 1
            if best is None:
                if err <= 10 * tol:
                    break
                unreachable("residual stopped decreasing", err, sol.phi)
            sol, e, err = best
        return sol

    def closure_residual(self, q) -> float:
        """The largest loop opening [m] of a plant configuration q (0 for a tree)."""
        if not self._n_loops:
            return 0.0
        return float(np.max(self._loop_norms(self._residual(self._scratch, np.asarray(q, dtype=float)))))

    def compiled_kernel(self):
        """This mechanism packed for the compiled kernel (:mod:`mami_drake.kernels`): a planar
        tree of revolute joints about the vertical and prismatic joints along the plane, with
        planar point loops and joint springs and dampers; built and checked against this
        implementation once per object.

        Raises:
            KernelUnavailable: the mechanism is not of that kind, or the packed kernel does not
                reproduce this implementation (the message names the mechanism and says why).
        """
        if self._kernel is None:
            from mami_drake.kernels.mechanism import KernelUnavailable, MechanismKernel

            try:
                self._kernel = self._pack_kernel(MechanismKernel)
            except KernelUnavailable as exc:
                raise KernelUnavailable(
                    f"mechanism {self.name!r}: {exc}; the compiled kernel models planar trees of revolute joints "
                    "about the vertical and prismatic joints along the plane (with point loops, joint springs "
                    "and damping, no gravity in the plane), so this mechanism runs on the Python path"
                ) from exc
        return self._kernel

    def _pack_kernel(self, kernel_class):
        """The packed planar tree with its point loops, the end-effector point, the unit-payload
        tree and the joint springs and dampers, checked against this implementation (tree
        dynamics and the step)."""
        from mami_drake.kernels import compiled as K
        from mami_drake.kernels.mechanism import KernelUnavailable, Packer, home_context, planar_tree, point_chains

        plant = self.plant
        g = plant.gravity_field().gravity_vector()
        if np.linalg.norm(g[:2]) > 1e-12 * max(1.0, float(np.linalg.norm(g))):
            raise KernelUnavailable("gravity has a component in the plane of motion")
        n_loops = self._n_loops
        if 2 * n_loops != self._pas_v.size:
            raise KernelUnavailable(
                f"{n_loops} planar loops give {2 * n_loops} rows for {self._pas_v.size} passive coordinates"
            )
        tree = planar_tree(plant)
        ctx = home_context(plant)
        # Points: the end-effector frame's origin, then P_k (on A_k) and Q_k (on B_k) per loop.
        points = [(self._ee.body(), self._ee.CalcPoseInWorld(ctx).translation())]
        for frame_A, p_AP, frame_B, p_BQ in self._loops:
            points.append((frame_A.body(), frame_A.CalcPoseInWorld(ctx).multiply(np.ravel(p_AP))))
            points.append((frame_B.body(), frame_B.CalcPoseInWorld(ctx).multiply(np.ravel(p_BQ))))
        R_E = self._ee.CalcPoseInWorld(ctx).rotation().matrix()
        if abs(R_E[2, 2] - 1.0) > 1e-12:
            raise KernelUnavailable("the end-effector frame's z axis is not world +z at home")
        chains = point_chains(plant, points)
        # The unit-payload tree: the payload at unit mass (its unit inertia fixed), nothing else.
        mass_u = (tree.body_index == int(self._payload.index())).astype(float)
        izz_u = np.where(mass_u > 0, tree.izz / np.where(tree.mass > 0, tree.mass, 1.0), 0.0)
        rotor = np.zeros(plant.num_velocities())
        for a in plant.GetJointActuatorIndices():
            act = plant.get_joint_actuator(a)
            rotor[act.joint().velocity_start()] += act.default_reflected_inertia()
        yaw_q0 = math.atan2(R_E[1, 0], R_E[0, 0])
        p = Packer()
        p.sizes_and_tree(K.KIND_PLANAR, self, tree, max_iterations=self.max_iterations, tolerance=self.tolerance)
        p.header[K.H_NPOINTS] = len(points)
        p.header[K.H_NLOOPS] = n_loops
        p.header[K.H_NPAS] = self._pas_v.size
        p.floats(K.H_F_MASSU, mass_u)
        p.floats(K.H_F_IZZU, izz_u)
        p.floats(K.H_F_ROTOR, rotor)
        p.floats(K.H_F_PSIGN, chains["sign"])
        p.floats(K.H_F_PD, chains["d"])
        p.floats(K.H_F_PAXIS, chains["axis"])
        p.floats(K.H_F_PBASE, chains["base"])
        p.floats(K.H_F_QHOME, self.home.q)
        p.floats(K.H_F_THETA0, [self._yaw0 - yaw_q0])
        p.ints(K.H_I_PHIX, self._phi_q)
        p.ints(K.H_I_PHIDOTX, self.num_positions + self._phi_v)
        p.ints(K.H_I_PSTART, chains["start"])
        p.ints(K.H_I_PJOINT, chains["joint"])
        p.ints(K.H_I_PASQ, self._pas_q)
        p.ints(K.H_I_PASV, self._pas_v)
        # The joint springs and dampers (tau_k of N, Eq. 1), as _joint_forces has them.
        p.header[K.H_JFORCES] = int(self.has_joint_forces)
        p.header[K.H_NSPRING] = len(self._springs)
        p.ints(K.H_I_SPRQ, [iq for iq, _, _, _ in self._springs])
        p.ints(K.H_I_SPRV, [iv for _, iv, _, _ in self._springs])
        p.floats(K.H_F_SPRK, [k for _, _, k, _ in self._springs])
        p.floats(K.H_F_SPRQ0, [q0 for _, _, _, q0 in self._springs])
        p.floats(K.H_F_DAMP, self._damping)
        kernel = kernel_class(*p.arrays(), self)
        kernel.check_tree()
        kernel.check_step()
        return kernel

    def with_payload_mass(self, mass: float) -> DrakeMechanism:
        """The same mechanism with the payload body's mass (inertia scaled with it) set to ``mass``."""
        return DrakeMechanism(
            self.description, payload_mass=mass, tolerance=self.tolerance, max_iterations=self.max_iterations
        )

    def AddToBuilder(
        self, builder, *, time_step: float, discrete_contact_approximation: str = "sap", before_finalize=None
    ) -> SapPlant:
        """Adds the model (with this payload mass as its default) to ``builder`` as a discrete plant.

        The payload override is in the parsed text, so it survives Drake resetting
        contexts to their defaults. Loop closures need the SAP family of approximations.
        """
        if not (isinstance(time_step, (int, float)) and math.isfinite(time_step) and time_step > 0):
            raise ValueError(f"time_step must be positive and finite, got {time_step!r}")
        if self._n_loops and discrete_contact_approximation not in _SAP_FAMILY:
            raise ValueError(
                f"discrete_contact_approximation must be one of {_SAP_FAMILY} (only SAP simulates loop "
                f"closures), got {discrete_contact_approximation!r}"
            )
        config = MultibodyPlantConfig(
            time_step=float(time_step), discrete_contact_approximation=discrete_contact_approximation
        )
        plant, scene_graph = AddMultibodyPlant(config, builder)
        instance = self._parse_into(plant)
        if before_finalize is not None:  # parts added before finalizing (motor rotors)
            before_finalize(plant, instance)
        plant.Finalize()
        return SapPlant(plant, scene_graph, instance)

    def MakeGeometryPlant(self, scene_graph):
        """A finalized, query-only plant of the model registered with ``scene_graph`` (for drawing).

        It is not added to any diagram; the caller keeps it alive as long as the diagram.
        """
        plant = MultibodyPlant(time_step=0.0)
        plant.RegisterAsSourceForSceneGraph(scene_graph)
        self._parse_into(plant)
        plant.Finalize()
        return plant

    def __repr__(self) -> str:
        return (
            f"DrakeMechanism(name={self.name!r}, model={self.description.model.name!r}, "
            f"n_macro={self.n_macro}, n_micro={self.n_micro}, loops={self._n_loops}, "
            f"payload_mass={self.payload_mass:g})"
        )
