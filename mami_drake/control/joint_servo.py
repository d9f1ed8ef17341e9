"""A motor-side position loop on chosen macro joints, at a fraction of each one's own first mode.

The 1 kHz law's stiffness on a joint is the same task-space design for every macro joint: on
a joint whose rotor outweighs its link (B_j >> I*_jj) the law sees a fraction of the inertia
it moves, and a friction above the nominal model holds the joint still until an error of the
excess over that stiffness has built up. On the industrial SCARA with its quill's friction
doubled that is 0.6-0.8 rad, for a micro stage whose yaw stroke is 4 mrad
(docs/micro_stage.md section 6). A loop that holds the joint within e_max against a torque
excess dF needs J omega^2 e_max >= dF; one bandwidth for all macro joints cannot give it,
since the softest joint's torsional mode bounds it (a loop at a quarter of a 19 Hz mode is
4.7 Hz), while a light joint on a stiff gear allows far more.

:class:`JointServo` closes, on each joint it is given, the loop an industrial drive runs on
its own encoder: a proportional-derivative loop on the law's reading (the encoders corrected
for the deflection, :class:`~mami_drake.control.macro_compensation.MacroCompensation`'s
``link_state``) to the joint angle and rate of the planned motion,

    tau_j = J_j omega_j^2 (phi_d,j - phi_j) + 2 zeta J_j omega_j (phidot_d,j - phidot_j),

    phi_d = the closure placing the virtual end effector at u_d with the micro joints at
            nominal (the mechanism's inverse; Eqs. 38-41: the virtual end effector on the
            desired motion),
    phidot_d = G~^-1 (u_d_dot, u_d_dot) at the reading,

with J_j = I*_jj(phi0) + B_j (link and rotor at home) and omega_j = ``ratio`` x the joint's
first torsional mode on the softest slope, sqrt(K1 (1/B_j + 1/I*_jj(phi0))): the same quarter
of the mode the disturbance observer and the end-point loops keep (docs/micro_stage.md
section 3). The virtual end effector at u_d is what the law itself tracks, so the loop and
the law agree on the target; the loop adds stiffness where the law cannot. It is sampled at
the law's period and instants and held, so the 10 kHz side stays one compiled call; its
output is the law's torque plus its own, which the end-point stage then reads as the law's.

Nothing here knows a mechanism's parts: the joints are named by the scenario
(``endpoint.servo.joints``, the model's actuator names), their inertia, rotor and stiffness
come from the controller's model and the nominal actuation file.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import BasicVector, LeafSystem

from mami_drake.mechanisms.base import ClosureError, MacroMicroMechanism

__all__ = ["JointServo", "JointServoSettings"]


@dataclass(frozen=True)
class JointServoSettings:
    """Which joints get a motor-side position loop and how fast (module docstring)."""

    joints: tuple[str, ...] = ()
    """The model's actuator names of the joints with a loop (each a macro joint with a rotor and
    a compliant gear in the nominal actuation); (): none."""
    ratio: float = 0.25
    """omega_j over the joint's first torsional mode on K1 (a quarter: section 3's margin)."""
    damping: float = 0.7
    """zeta of the loop's closed-loop pair."""
    period: float = 1e-3
    """The loop's sample period [s] (the law's)."""

    def __post_init__(self):
        if not (isinstance(self.joints, tuple) and all(isinstance(j, str) and j for j in self.joints)):
            raise ValueError(f"endpoint.servo.joints must be a list of actuator names, got {self.joints!r}")
        if len(set(self.joints)) != len(self.joints):
            raise ValueError(f"endpoint.servo.joints names a joint twice: {list(self.joints)}")
        for name, lo, hi in (("ratio", 0.0, 1.0), ("damping", 0.0, 10.0)):
            v = getattr(self, name)
            if isinstance(v, bool) or not (isinstance(v, int | float) and lo < v < hi):
                raise ValueError(f"endpoint.servo.{name} must be a number in ({lo:g}, {hi:g}), got {v!r}")
        if isinstance(self.period, bool) or not (isinstance(self.period, int | float) and self.period > 0
                                                 and math.isfinite(self.period)):
            raise ValueError(f"endpoint.servo period must be a positive number of seconds, got {self.period!r}")


class JointServo(LeafSystem):
    """The law's torque plus a motor-side position loop on chosen joints (module docstring).

    .. pydrake_system::

        name: JointServo
        input_ports:
        - reading
        - desired
        - law_actuation
        output_ports:
        - actuation
        - servo_torque

    - ``reading`` (the model's state, q then v): what the law reads (the encoders corrected for
      the deflection).
    - ``desired`` (3 task_dim): (u_d, u_d_dot, u_d_ddot) as the law reads them.
    - ``law_actuation`` (n_phi, actuator order): the law's held torque.
    - ``actuation`` (n_phi, actuator order): ``law_actuation`` + ``servo_torque`` (a feedthrough
      of the law's torque: it reaches the plant at the law's instant, as without the loop).
    - ``servo_torque`` (n_phi, actuator order): the loop's held torque, 0 off its joints.

    State: the held torque (discrete, n_phi), updated every ``period`` from ``offset`` (the
    law's first sample), and by a forced update only within ``forced_at_samples`` of those
    instants (a loop by hand forcing every 10 kHz sample). Where the planned pose is out of the
    model's reach the loop holds its last torque and counts the sample (a second state, 1:
    :meth:`unreachable_count`).
    Args: model (the controller's), actuation (the nominal
    :class:`~mami_drake.plants.transmission.Actuation`), settings, offset [s],
    forced_at_samples [s] (None: a forced update at every call).
    """

    def __init__(self, *, model: MacroMicroMechanism, actuation, settings: JointServoSettings,
                 offset: float = 0.0, forced_at_samples: float | None = None):
        super().__init__()
        self.model = model
        self.settings = settings
        n, m = model.n_phi, model.task_dim
        self._n, self._m = n, m
        names = list(model.actuator_names)
        actuator_phi = np.asarray(model.actuator_phi_indices, dtype=int)
        self._actuator_phi = actuator_phi
        unknown = [j for j in settings.joints if j not in names]
        if unknown:
            raise ValueError(f"endpoint.servo.joints: no actuator named {unknown[0]!r} (the model's: {names})")
        home = np.diag(model.step(np.asarray(model.phi0, dtype=float), np.zeros(n)).inertia)
        self.kp = np.zeros(n)
        self.kd = np.zeros(n)
        self.omega = np.zeros(n)
        for name in settings.joints:
            i = names.index(name)
            p = int(actuator_phi[i])
            if p >= model.n_macro:
                raise ValueError(f"endpoint.servo.joints: {name!r} is a micro joint (the loop is the macro drives')")
            joint = actuation.joints[p]
            B = float(joint.motor.reflected_inertia)
            if not (joint.compliance.active and B > 0):
                raise ValueError(f"endpoint.servo.joints: {name!r} has no rotor and compliant gear in the nominal "
                                 "actuation (its loop's bandwidth is a fraction of that mode)")
            k1 = float(joint.compliance.stiffness[0])
            mode = math.sqrt(k1 * (1.0 / B + 1.0 / float(home[p])))
            w = settings.ratio * mode
            if w * settings.period >= 0.5:
                raise ValueError(f"endpoint.servo: {name!r}'s loop at {w:.4g} rad/s is too fast for its period "
                                 f"{settings.period:g} s (omega h < 0.5)")
            J = float(home[p]) + B
            self.omega[p] = w
            self.kp[p] = J * w * w
            self.kd[p] = 2.0 * settings.damping * J * w
        self._on = self.kp > 0
        from mami_drake.kernels.mechanism import KernelUnavailable

        try:
            self._kin = model.compiled_kernel()
        except KernelUnavailable:
            self._kin = None
        nx = model.num_positions + model.num_velocities
        self._nq = model.num_positions
        self.reading_input = self.DeclareVectorInputPort("reading", nx)
        self.desired_input = self.DeclareVectorInputPort("desired", 3 * m)
        self.law_actuation_input = self.DeclareVectorInputPort("law_actuation", n)
        self._torque = self.DeclareDiscreteState(n)
        self._unreachable = self.DeclareDiscreteState(1)
        self._period = float(settings.period)
        self._forced_tolerance = forced_at_samples
        self.DeclarePeriodicDiscreteUpdateEvent(self._period, float(offset), self._update)
        self.DeclareInitializationDiscreteUpdateEvent(self._update)
        self.DeclareForcedDiscreteUpdateEvent(self._forced)
        self._offset = float(offset)
        self.actuation_output = self.DeclareVectorOutputPort(
            "actuation", BasicVector(n), self._calc_actuation,
            {self.input_port_ticket(self.law_actuation_input.get_index()), self.discrete_state_ticket(self._torque)})
        self.servo_torque_output = self.DeclareVectorOutputPort(
            "servo_torque", BasicVector(n), lambda c, o: o.SetFromVector(c.get_discrete_state(self._torque).value()),
            {self.discrete_state_ticket(self._torque)})

    def servo_torque(self, reading, desired) -> np.ndarray | None:
        """The loop's torque (actuator order) at this reading and desired motion; None where the
        model's closure fails at the reading or G_hat_l is singular there.

        phi_d - phi and phidot_d - phidot on the macro joints are taken as one Newton step of the
        mechanism's inverse from the reading, G_hat_l^-1 (u_d - u_hat) and G_hat_l^-1 u_d_dot -
        phidot_l (u_hat, G_hat_l: the virtual end effector's pose and its Jacobian on the macro
        joints, Eqs. 13-14): exact to second order in the error, which the loop keeps at a few
        mrad (:meth:`planned_error` is the inverse's own, the tests' reference)."""
        out = self._model_step(reading)
        if out is None:
            return None
        U, G_tilde, phidot = out
        m, nl = self._m, self.model.n_macro
        desired = np.asarray(desired, dtype=float)
        e = desired[:m] - U[m:]
        e[2] = math.remainder(e[2], 2 * math.pi)  # the planar pose (x, y, theta): its angle
        G_hat_l = G_tilde[m:, :nl]
        try:
            de = np.linalg.solve(G_hat_l, np.stack([e, desired[m : 2 * m]], axis=1))
        except np.linalg.LinAlgError:
            return None
        tau_phi = np.zeros(self._n)
        tau_phi[:nl] = self.kp[:nl] * de[:, 0] + self.kd[:nl] * (de[:, 1] - phidot[:nl])
        return tau_phi[self._actuator_phi]

    def planned_error(self, reading, desired) -> tuple[np.ndarray, np.ndarray]:
        """(phi_d - phi, phidot_d - phidot) in phi's order on the macro joints through the
        mechanism's inverse (the closure placing the virtual end effector at u_d, micro joints
        at nominal) and G~^-1: the reference of :meth:`servo_torque`'s linearisation."""
        model, m, nl = self.model, self._m, self.model.n_macro
        meas = model.measured(np.asarray(reading, dtype=float))
        desired = np.asarray(desired, dtype=float)
        target = model.inverse(desired[:m], hint=model.solve_closure(meas.phi, meas.hint))
        step = model.step(meas.phi, meas.phidot, meas.hint)
        phidot_d = np.linalg.solve(step.virtual.G[:, :nl], desired[m : 2 * m])
        return (target.phi - meas.phi)[:nl], phidot_d - meas.phidot[:nl]

    def _model_step(self, reading):
        """(U, G~, phidot) at the reading: the compiled model step where it has one and it
        closes, else the mechanism's Python step; None where neither closes."""
        model = self.model
        reading = np.asarray(reading, dtype=float)
        meas = model.measured(reading)
        if self._kin is not None:
            out = self._kin.step(meas.phi, meas.phidot, self._kin.hint_from_positions(reading[: self._nq]))
            if out["status"] == 0:
                return out["U"], out["G_tilde"], meas.phidot
        try:
            step = model.step(meas.phi, meas.phidot, meas.hint)
        except ClosureError:
            return None
        U = np.concatenate([step.actual.u, step.virtual.u])
        return U, step.G_tilde, meas.phidot

    def unreachable_count(self, context) -> int:
        """How many samples found the planned pose out of the model's reach (held the last torque)."""
        return int(context.get_discrete_state(self._unreachable).GetAtIndex(0))

    def _update(self, context, state) -> None:
        if not self._on.any():
            return
        tau = self.servo_torque(self.reading_input.Eval(context), self.desired_input.Eval(context))
        if tau is None:
            count = state.get_mutable_vector(self._unreachable)
            count.SetAtIndex(0, count.GetAtIndex(0) + 1.0)
            return
        state.get_mutable_vector(self._torque).SetFromVector(tau)

    def _forced(self, context, state) -> None:
        t, tol = context.get_time() - self._offset, self._forced_tolerance
        if tol is None or abs(t - round(t / self._period) * self._period) <= tol:
            self._update(context, state)

    def _calc_actuation(self, context, output) -> None:
        output.SetFromVector(np.asarray(self.law_actuation_input.Eval(context))
                             + context.get_discrete_state(self._torque).value())
