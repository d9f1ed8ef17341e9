"""The macro robot as it is built on Drake's SAP plant: Drake's parts where they exist.

:func:`add_actuated_sap_plant` adds the mechanism's MultibodyPlant (with its loop constraints)
and, per joint (:mod:`mami_drake.plants.transmission`):

- rigid gear with a rotor: the joint's ``JointActuator`` gets the rotor inertia J_m and gear
  ratio N (``set_default_rotor_inertia`` / ``set_default_gear_ratio``: Drake adds J_m N^2 to
  the mass matrix);
- compliant gear: a rotor body on its own revolute joint coaxial with the link's, on the link
  joint's parent frame, its inertia B = J_m N^2 its own JointActuator's reflected inertia (the
  exact plant's model: no gyroscopic coupling of the rotor to a moving parent); a linear gear
  without transmission error is joined to the link by Drake's
  ``LinearBushingRollPitchYaw`` (torsional stiffness K and damping D about the axis); the
  three-slope curve and the transmission error are torques from :class:`SapActuation`;
- friction, the drives' torques and their current loops: :class:`SapActuation`, a LeafSystem on
  the plant's applied generalized forces. A current loop's state is advanced once per plant
  step by the exact exponential of its lag, and the step's mean torque is applied (the command
  is held over the step).

SapActuation's forces are evaluated at the start of each step (explicit), like SAP's own force
elements: the plant converges to the exact plant's motion to first order in the time step.
"""

from __future__ import annotations

import numpy as np
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem

from mami_drake.kernels.gear import friction_torque as _friction_torque
from mami_drake.kernels.gear import stiffness_torque as _stiffness_torque
from mami_drake.kernels.gear import transmission_error as _transmission_error
from mami_drake.plants.actuation_kernel import (  # the gear's parts, one text with the exact plant's
    P_D1,
    P_D2,
    P_DAMP,
    P_FC,
    P_FS,
    P_K1,
    P_K2,
    P_K3,
    P_N,
    P_VISC,
    P_VREG,
    P_VS,
)
from mami_drake.plants.transmission import Actuation, P, actuation_tables

__all__ = ["SapActuation", "add_actuated_sap_plant"]

_ROTOR_MASS = 1e-6
"""The rotor body's mass [kg]: the exact plant has no rotor mass (the stator is part of the
parent)."""
_ROTOR_AXIS_INERTIA = 1e-9
"""The rotor body's own inertia about its axis [kg m^2]; its inertia is its actuator's reflected
inertia J_m N^2 (Drake's JointActuator rotor inertia and gear ratio)."""


def _axis_is_z(joint) -> bool:
    a = np.asarray(joint.revolute_axis(), dtype=float)
    return bool(np.allclose(np.abs(a), [0.0, 0.0, 1.0], atol=1e-12))


class SapActuation(LeafSystem):
    """Motors, gears, friction and drives as generalized forces on an augmented SAP plant.

    .. pydrake_system::

        name: SapActuation
        input_ports:
        - actuation
        - plant_state
        output_ports:
        - generalized_force
        - state
        - motor_state

    - ``actuation`` (n_phi): the commanded joint torques in the mechanism's actuator order.
    - ``plant_state``: the augmented plant's (q, v) (links and rotors).
    - ``generalized_force`` (the plant's nv): to ``applied_generalized_force``.
    - ``state``: the links' (q, v) in the mechanism's own layout (as its ``measured`` reads).
    - ``motor_state``: the same with each compliant joint's coordinates replaced by its rotor's
      (what motor-side encoders read).
    """

    def __init__(self, *, actuation: Actuation, layout: dict, time_step: float):
        super().__init__()
        self.set_name("sap_actuation")
        t = actuation_tables(actuation)
        self._t = t
        self._n = n = len(actuation.joints)
        self._h = float(time_step)
        self._layout = layout
        self._loops = np.flatnonzero(t.loop_index >= 0)
        self._rates = t.params[self._loops, P["rate"]]
        self._actuation = self.DeclareVectorInputPort("actuation", n)
        self._plant_state = self.DeclareVectorInputPort("plant_state", layout["nx_plant"])
        self._tau = self.DeclareDiscreteState(np.zeros(max(len(self._loops), 1)))
        if len(self._loops):
            self.DeclarePeriodicDiscreteUpdateEvent(self._h, 0.0, self._update)
        self.DeclareVectorOutputPort("generalized_force", BasicVector(layout["nv_plant"]), self._calc_force)
        nx = len(layout["x_of_model"])
        self.DeclareVectorOutputPort("state", BasicVector(nx), self._calc_state, {self.input_port_ticket(
            self._plant_state.get_index())})
        self.DeclareVectorOutputPort("motor_state", BasicVector(nx), self._calc_motor_state, {self.input_port_ticket(
            self._plant_state.get_index())})

    def get_actuation_input_port(self):
        return self._actuation

    def _command(self, context):
        u = np.asarray(self._actuation.Eval(context), dtype=float)
        cmd = np.empty(self._n)
        cmd[self._layout["actuator_phi"]] = u
        return cmd

    def _update(self, context, discrete_state) -> None:
        cmd = self._command(context)[self._loops]
        tau = context.get_discrete_state(int(self._tau)).value()[: len(self._loops)]
        new = cmd + (tau - cmd) * np.exp(-self._rates * self._h)
        discrete_state.get_mutable_vector(int(self._tau)).SetFromVector(new)

    def _drive(self, context) -> np.ndarray:
        """The drives' mean torques over the coming step (phi's order)."""
        cmd = self._command(context)
        if len(self._loops):
            tau = context.get_discrete_state(int(self._tau)).value()[: len(self._loops)]
            lh = self._rates * self._h
            c = cmd[self._loops]
            cmd[self._loops] = c + (tau - c) * (-np.expm1(-lh)) / lh
        return cmd

    def _calc_force(self, context, output) -> None:
        x = np.asarray(self._plant_state.Eval(context), dtype=float)
        L = self._layout
        nq = L["nq_plant"]
        f = np.zeros(L["nv_plant"])
        tau_a = self._drive(context)
        p_all, te = self._t.params, self._t.te
        for j in range(self._n):
            p = p_all[j]
            vl = L["v_link"][j]
            fr = (p[P_FC], p[P_FS], p[P_VS], p[P_VISC], p[P_VREG])
            if L["q_rotor"][j] < 0:
                f[vl] += tau_a[j] - _friction_torque.py_func(x[nq + vl], *fr)
                continue
            qr, vr, ql = L["q_rotor"][j], L["v_rotor"][j], L["q_link"][j]
            theta, thetadot = x[qr], x[nq + vr]
            f[vr] += tau_a[j] - _friction_torque.py_func(thetadot, *fr)
            if L["bushing"][j]:
                continue  # the linear spring-damper is Drake's force element
            e, de = _transmission_error.py_func(p[P_N] * theta, te[j])
            ratio = 1.0 + p[P_N] * de
            delta = theta + e - x[ql]
            tt = _stiffness_torque.py_func(delta, p[P_K1], p[P_K2], p[P_K3], p[P_D1], p[P_D2]) + p[P_DAMP] * (
                ratio * thetadot - x[nq + vl]
            )
            f[vl] += tt
            f[vr] -= ratio * tt
        output.SetFromVector(f)

    def _calc_state(self, context, output) -> None:
        x = np.asarray(self._plant_state.Eval(context), dtype=float)
        output.SetFromVector(x[self._layout["x_of_model"]])

    def _calc_motor_state(self, context, output) -> None:
        x = np.asarray(self._plant_state.Eval(context), dtype=float)
        output.SetFromVector(x[self._layout["x_motor"]])

    def plant_positions(self, q_model, phidot_zero=True) -> np.ndarray:
        """The augmented plant's q for a model configuration ``q_model`` with every gear unloaded
        (each rotor at its link's angle; a transmission error's offset is below 1e-4 rad and left to
        the first steps)."""
        L = self._layout
        q = np.zeros(L["nq_plant"])
        q[L["q_of_model"]] = q_model
        for j in range(self._n):
            if L["q_rotor"][j] >= 0:
                q[L["q_rotor"][j]] = q[L["q_link"][j]]
        return q


def add_actuated_sap_plant(builder, model, actuation: Actuation, *, time_step: float):
    """The mechanism's SAP plant with ``actuation`` (module docstring).

    Returns (sap, actuation system): ``sap`` the SapPlant handles; the system's ``actuation``
    input takes the commanded torques and its ``state`` / ``motor_state`` outputs are in the
    mechanism's layout.
    """
    from pydrake.multibody.tree import (
        LinearBushingRollPitchYaw,
        RevoluteJoint,
        SpatialInertia,
        UnitInertia,
    )

    names = tuple(model.actuator_names)
    added = {}

    def add_rotors(plant, instance):
        for j, joint_act in enumerate(actuation.joints):
            joint = plant.GetJointByName(names[j], instance)
            if not joint_act.motor.active:
                continue
            if not joint_act.compliant:
                continue  # the actuator's reflected inertia, set below
            if not isinstance(joint, RevoluteJoint):
                raise ValueError(f"joint {names[j]!r}: a compliant transmission on SAP needs a revolute joint")
            axis = np.asarray(joint.revolute_axis(), dtype=float)
            I_axis = np.outer(axis, axis)
            # The rotor's inertia is its joint actuator's reflected inertia J_m N^2 (set below), the
            # same model as the exact plant's (no gyroscopic coupling to a moving parent, an
            # O(1 / N) term). A body of inertia J_m N^2 turning at the output speed would be
            # another machine: on a moving parent its absolute rate adds B times the parent's.
            # The body itself: a negligible thin disc (valid inertia, 1e-9 kg m^2 about the axis).
            M = (_ROTOR_AXIS_INERTIA * I_axis + 0.5 * _ROTOR_AXIS_INERTIA * (np.eye(3) - I_axis)) / _ROTOR_MASS
            G = UnitInertia(M[0, 0], M[1, 1], M[2, 2], M[0, 1], M[0, 2], M[1, 2])
            rotor = plant.AddRigidBody(f"{names[j]}_rotor", instance, SpatialInertia(_ROTOR_MASS, np.zeros(3), G))
            rj = plant.AddJoint(
                RevoluteJoint(f"{names[j]}_rotor_joint", joint.frame_on_parent(), rotor.body_frame(), axis, 0.0)
            )
            plant.AddJointActuator(f"{names[j]}_rotor_actuator", rj)
            linear = len(joint_act.compliance.stiffness) == 1
            bushing = linear and not joint_act.transmission_error.active and _axis_is_z(joint)
            if bushing:
                K, D = joint_act.compliance.stiffness[0], joint_act.compliance.damping
                plant.AddForceElement(
                    LinearBushingRollPitchYaw(
                        rotor.body_frame(), joint.frame_on_child(), [0.0, 0.0, K], [0.0, 0.0, D],
                        [0.0, 0.0, 0.0], [0.0, 0.0, 0.0],
                    )
                )
            added[j] = (rj, bushing)

    sap = model.AddToBuilder(builder, time_step=time_step, before_finalize=add_rotors)
    plant = sap.plant
    for a in plant.GetJointActuatorIndices():
        act = plant.get_joint_actuator(a)
        name = act.joint().name()
        rotor_joint = name.endswith("_rotor_joint")
        joint_act = actuation.joints[names.index(name[: -len("_rotor_joint")] if rotor_joint else name)]
        if joint_act.motor.active and joint_act.compliant == rotor_joint:
            # Drake's own part: J_m N^2 added to the mass matrix's diagonal (a rigid gear's link
            # joint, or a compliant gear's rotor joint).
            act.set_default_rotor_inertia(joint_act.motor.rotor_inertia)
            act.set_default_gear_ratio(joint_act.motor.gear_ratio)
    # The mechanism's own layout, from the same model without rotors.
    ref = model.AddToBuilder(DiagramBuilder(), time_step=time_step).plant
    nq, nv = plant.num_positions(), plant.num_velocities()
    q_of_model = np.empty(ref.num_positions(), dtype=int)
    v_of_model = np.empty(ref.num_velocities(), dtype=int)
    for index in ref.GetJointIndices():
        jr = ref.get_joint(index)
        jp = plant.GetJointByName(jr.name(), jr.model_instance())
        for k in range(jr.num_positions()):
            q_of_model[jr.position_start() + k] = jp.position_start() + k
        for k in range(jr.num_velocities()):
            v_of_model[jr.velocity_start() + k] = jp.velocity_start() + k
    n = len(names)
    q_link = np.array([plant.GetJointByName(nm, sap.model_instance).position_start() for nm in names])
    v_link = np.array([plant.GetJointByName(nm, sap.model_instance).velocity_start() for nm in names])
    q_rotor = np.full(n, -1)
    v_rotor = np.full(n, -1)
    bushing = np.zeros(n, dtype=bool)
    for j, (rj, b) in added.items():
        q_rotor[j], v_rotor[j], bushing[j] = rj.position_start(), rj.velocity_start(), b
    x_of_model = np.concatenate([q_of_model, nq + v_of_model])
    x_motor = x_of_model.copy()
    ref_q = {ref.GetJointByName(nm).position_start(): j for j, nm in enumerate(names)}
    ref_v = {ref.GetJointByName(nm).velocity_start(): j for j, nm in enumerate(names)}
    for k, j in ref_q.items():
        if q_rotor[j] >= 0:
            x_motor[k] = q_rotor[j]
    for k, j in ref_v.items():
        if v_rotor[j] >= 0:
            x_motor[ref.num_positions() + k] = nq + v_rotor[j]
    layout = {
        "nq_plant": nq, "nv_plant": nv, "nx_plant": nq + nv,
        "q_of_model": q_of_model, "x_of_model": x_of_model, "x_motor": x_motor,
        "q_link": q_link, "v_link": v_link, "q_rotor": q_rotor, "v_rotor": v_rotor, "bushing": bushing,
        "actuator_phi": np.asarray(model.actuator_phi_indices, dtype=int),
    }
    system = builder.AddSystem(SapActuation(actuation=actuation, layout=layout, time_step=time_step))
    builder.Connect(plant.get_state_output_port(), system.GetInputPort("plant_state"))
    builder.Connect(system.GetOutputPort("generalized_force"), plant.get_applied_generalized_force_input_port())
    from pydrake.systems.primitives import ConstantVectorSource

    zero = builder.AddSystem(ConstantVectorSource(np.zeros(plant.num_actuated_dofs())))
    zero.set_name("link_actuators_zero")
    builder.Connect(zero.get_output_port(), plant.get_actuation_input_port())
    return sap, system


def add_sap_plant(builder, scenario, plant_model):
    """The run's SAP plant: the mechanism's own (ideal actuators), or with the run's actuation.

    Returns (sap, state port, actuation port, extras); the extras hold ``sap_actuation`` (the
    system) and ``sensed_state_port`` (its ``motor_state`` under motor-side encoders) when the
    actuation is not ideal."""
    from mami_drake.plants.actuated import scenario_actuation

    actuation = scenario_actuation(scenario, plant_model)
    if actuation.ideal:
        sap = plant_model.AddToBuilder(builder, time_step=scenario.plant.time_step)
        return sap, sap.plant.get_state_output_port(), sap.plant.get_actuation_input_port(), {}
    sap, system = add_actuated_sap_plant(builder, plant_model, actuation, time_step=scenario.plant.time_step)
    motor = actuation.compliant_joints and scenario.sensors.encoders == "motor"
    extras = {
        "sap_actuation": system,
        "sensed_state_port": system.GetOutputPort("motor_state" if motor else "state"),
    }
    return sap, system.GetOutputPort("state"), system.get_actuation_input_port(), extras
