"""What a controller can know of its macro transmissions: deflection, friction and rotor torque.

Motor-side encoders report theta, the motor angle over the gear ratio. The link is at
phi = theta + e(theta_m) - delta, where the gear's deflection delta carries the transmission
torque tau_t = K(delta) (plants/transmission.py). The motor side obeys
B theta_ddot = tau_a - tau_t - F(theta_dot), B = J_m N^2 the rotor's reflected inertia, which the
mechanism's I* (the controller's model) does not hold. A controller that knows the nominal
actuation:

- adds the rotor's inertial torque B a to the law's torque. By default a is the desired joint
  acceleration phiddot_d = G~^-1 ((u_d_ddot, u_d_ddot) - H~ phidot) (Eqs. 38-41: the end effector
  and the virtual end effector on the desired motion, the micro joints at rest): the rotor fed
  forward but not fed back, so the law's feedback on a joint whose rotor outweighs its link is
  weaker than designed by I*_jj / (I*_jj + B_j). With ``rotor_feedback=True`` a is the joint
  acceleration the law commands, a = I*^-1 (T_law - N) on the controller's model at the
  encoders: feed-forward and feedback alike, as if the law's inertia were I* + diag(B). It is
  not the default: it stiffens the law against the end-point loops' corrections as well, and
  the macro-alone baseline loses by it (docs/micro_stage.md section 3: 175 -> 232 um);
- cancels the gear's friction with the nominal model, F(theta_dot) (Coulomb + Stribeck +
  viscous, at the encoder's rate);
- estimates the link angle as

      phi_est = theta - K^-1(tau_t,est),    tau_t,est = T_applied - F(theta_dot) - B a;

- corrects what the nominal model misses with a disturbance observer on each joint's motor side
  (as industrial drives run one on their encoder): per joint j with a rotor, friction and a
  compliant gear, the torque its motion shows beyond the commanded acceleration,
  d = J_j (theta_ddot_j - a_j) with J_j = I*_jj(phi0) + B_j, low-passed at g_j:

      d_hat = z + g J theta_dot,    z_dot = -g z - g^2 J theta_dot - g J a    (d_hat = g/(s+g) J (s theta_dot - a)),

  and -d_hat is added to the torque (``observer_ratio``, with ``rotor_feedback``; off by
  default: measured, it does not remove the friction-doubled fault and costs the macro-alone
  baseline, docs/micro_stage.md section 6). It needs no friction model (a plant whose friction
  is twice the nominal is what it is for) and no acceleration from differentiating the encoder.
  Its bandwidth g_j is ``observer_ratio`` (e.g. 0.25) of the joint's first torsional mode on the softest
  slope, sqrt(K1 (1/B + 1/I*_jj(phi0))): the same quarter-of-the-mode margin as the end-point
  loops (docs/micro_stage.md section 3). It runs at ``period`` (the law's, 1 ms; forward Euler,
  g h <= 0.12 on the shipped files).

:class:`MacroCompensation` computes the three from the nominal actuation description: the
macro-alone baseline's "deflection feed-forward from the nominal stiffness, friction
feed-forward from the nominal friction model", and the rotor's inertia a fair baseline knows,
given to the macro-alone and the macro-micro cases alike. Without the rotor term
(``inertia=False``) the controller's model misses B: on the paper's mechanism 5-10 % of the
transmission torque (B = 6.1 kg m^2), on the SCARA more than its links' own inertia.

a is taken at the controller's nominal payload, I~ and N~: against the law's I(m_hat), N(m_hat)
it differs by I~^-1 (m_hat - m~)(I_m a + N_m), the payload's torque error read as acceleration,
times B (on the paper's mechanism B / I*_jj ~ 0.14 of at most the 20 % payload error's torque).
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, LeafSystem, ValueProducer

from mami_drake.mechanisms.base import MacroMicroMechanism

__all__ = ["MacroCompensation", "transmission_error_harmonics"]


def transmission_error_harmonics(actuation, *, min_per_motor_turn: float = 1.0,
                                 per_motor_turn: tuple[float, ...] = ()) -> tuple[tuple[int, float], ...]:
    """The harmonics of the gears' transmission error that an end-point loop can cancel
    (:class:`~mami_drake.control.micro_loop.EndpointLoopSettings` ``harmonics``): per joint j and
    harmonic h_k of its error (cycles per motor turn, at least ``min_per_motor_turn``: a
    once-per-output-turn term is a slow drift the loop's integral action already follows), the
    pair (j, h_k N), the error's phase per radian of the encoder angle theta_j = theta_m / N.

    What the controller takes from the nominal description is the gear's geometry (a strain-wave
    gear errs twice per wave-generator turn), never the amplitudes or phases: those the loop
    learns at the plate. ``per_motor_turn``: harmonics [cycles per motor turn] to cancel on every
    such joint besides those its description names (e.g. (1.0,): once per wave-generator turn, the
    wave generator's eccentricity, which a datasheet's accuracy includes but the shipped files do
    not name; docs/micro_stage.md section 7 measured it: the industrial mechanism's (b) on a
    1 arcmin once-per-turn error, 2.66 -> 1.72 um). (): the description's alone (the study's)."""
    extra = tuple(float(h) for h in per_motor_turn)
    if any(not (h > 0 and np.isfinite(h)) for h in extra):
        raise ValueError(f"per_motor_turn must be positive harmonics [cycles per motor turn], got {per_motor_turn!r}")
    out = []
    for j, joint in enumerate(actuation.joints):
        te = joint.transmission_error
        if not (te.active and joint.compliance.active):
            continue
        n = float(joint.motor.gear_ratio)
        named = [float(h) for a, h in zip(te.amplitudes, te.harmonics, strict=True)
                 if a > 0 and h >= min_per_motor_turn]
        out += [(j, h * n) for h in named + [h for h in extra if h not in named]]
    return tuple(out)


class MacroCompensation(LeafSystem):
    """Deflection-corrected encoder state and the nominal friction feed-forward.

    .. pydrake_system::

        name: MacroCompensation
        input_ports:
        - motor_state
        - applied
        - desired
        - law_actuation
        output_ports:
        - link_state
        - feedforward

    - ``motor_state``: the encoders' plant state (ActuatedPlant's ``motor_state``).
    - ``applied`` (n_phi, actuator order): the torque the plant receives now.
    - ``desired`` (3 task_dim): (u_d, u_d_dot, u_d_ddot) now (read with ``inertia`` and without
      ``rotor_feedback`` only).
    - ``law_actuation`` (n_phi, actuator order): the law's torque T_law (the sampled controller's
      ``actuation``, held: no feedthrough), read with ``inertia`` and ``rotor_feedback`` only.
    - ``link_state``: ``motor_state`` with each compliant joint's angle replaced by
      theta - K^-1(applied - F(theta_dot) - B a) (``deflection``), its rate unchanged.
    - ``feedforward`` (n_phi, actuator order): F(theta_dot) (``friction``) + B a (``inertia``)
      of each joint that has them, 0 elsewhere.

    a is the law's commanded acceleration I*^-1 (T_law - N) (``rotor_feedback``) or the desired
    one phiddot_d (module docstring). With the disturbance observer (``observer_ratio``, needs
    ``rotor_feedback``) ``feedforward`` also holds -d_hat, and the system has its state z
    (n_phi, 0 off the observed joints), updated every ``period``; otherwise it has no state.
    Args: model (the controller's), actuation (the nominal
    :class:`~mami_drake.plants.transmission.Actuation`), deflection, friction, inertia (which
    parts to compute), rotor_feedback (which acceleration the rotor term multiplies),
    observer_ratio (the disturbance observer's bandwidth over each joint's mode; None: off),
    period (the observer's update period [s]), forced_at_samples (a forced update runs the
    observer only within this time [s] of its instants j period; None: at every one).
    """

    def __init__(self, *, model: MacroMicroMechanism, actuation, deflection: bool = True, friction: bool = True,
                 inertia: bool = True, rotor_feedback: bool = False, observer_ratio: float | None = None,
                 period: float = 1e-3, forced_at_samples: float | None = None):
        super().__init__()
        from mami_drake.plants.actuated import state_indices

        self.model = model
        n = model.n_phi
        self._n = n
        self._iq, self._iv = state_indices(model)
        self._nq = model.num_positions
        self._actuator_phi = np.asarray(model.actuator_phi_indices, dtype=int)
        joints = actuation.joints
        self._compliant = [j for j in range(n) if deflection and joints[j].compliance.active]
        self._frictional = [j for j in range(n) if friction and joints[j].friction.active]
        self._rotor = np.array([joints[j].motor.reflected_inertia if inertia else 0.0 for j in range(n)])
        self._joints = joints
        self._kin = None
        if np.any(self._rotor > 0):
            from mami_drake.kernels.mechanism import KernelUnavailable

            try:
                self._kin = model.compiled_kernel()
            except KernelUnavailable:
                self._kin = None
        nx = model.num_positions + model.num_velocities
        m = model.task_dim
        self._m = m
        self.motor_state_input = self.DeclareVectorInputPort("motor_state", nx)
        self.applied_input = self.DeclareVectorInputPort("applied", n)
        self.desired_input = self.DeclareVectorInputPort("desired", 3 * m)
        self.law_actuation_input = self.DeclareVectorInputPort("law_actuation", n)
        self.rotor_feedback = bool(rotor_feedback)
        self._scratch = self.DeclareCacheEntry(
            "model_scratch",
            ValueProducer(allocate=lambda: AbstractValue.Make(model.make_scratch()), calc=lambda c, v: None),
            {self.nothing_ticket()},
        )
        # The disturbance observer (module docstring): on each joint with a rotor, friction and a
        # compliant gear, at observer_ratio of the joint's first torsional mode.
        self._obs = []
        self._g = np.zeros(n)
        self._J = np.zeros(n)
        if observer_ratio is not None and not self.rotor_feedback:
            raise ValueError("MacroCompensation observer_ratio needs rotor_feedback=True (the observer's "
                             "model is the law's commanded acceleration)")
        if observer_ratio is not None:
            if not (0.0 < float(observer_ratio) < 1.0):
                raise ValueError(f"MacroCompensation observer_ratio must be in (0, 1) or None, got {observer_ratio!r}")
            if not (float(period) > 0.0):
                raise ValueError(f"MacroCompensation period must be > 0, got {period!r}")
            home = self._home_inertia()
            for j in range(n):
                if j in self._frictional and j in self._compliant and self._rotor[j] > 0:
                    k1 = float(joints[j].compliance.stiffness[0])
                    omega = np.sqrt(k1 * (1.0 / self._rotor[j] + 1.0 / home[j]))
                    self._obs.append(j)
                    self._g[j] = float(observer_ratio) * omega
                    self._J[j] = home[j] + self._rotor[j]
            if np.any(self._g * float(period) >= 0.5):
                raise ValueError(f"MacroCompensation: the observer's bandwidth {self._g.max():.4g} rad/s is too fast "
                                 f"for its period {period:g} s (g h < 0.5)")
        self._period = float(period)
        self._z = None
        if self._obs:
            self._z = self.DeclareDiscreteState(n)
            self.DeclarePeriodicDiscreteUpdateEvent(self._period, 0.0, self._update_observer)
            # A loop by hand (forced updates): the observer's update at its own instants j period only.
            self._forced_tolerance = forced_at_samples
            self.DeclareForcedDiscreteUpdateEvent(self._forced_observer)
        # B a once per context (both outputs read it): from the encoders and the motion or the law's torque.
        tickets = {self.input_port_ticket(p.get_index())
                   for p in (self.motor_state_input, self.desired_input, self.law_actuation_input)}
        self._rotor_cache = self.DeclareCacheEntry(
            "rotor_torque",
            ValueProducer(allocate=lambda: AbstractValue.Make(np.zeros(n)), calc=self._calc_rotor), tickets)
        self._pack_compiled()
        # Both outputs at once on the compiled path (one call per context).
        every = {self.input_port_ticket(p.get_index())
                 for p in (self.motor_state_input, self.applied_input, self.desired_input, self.law_actuation_input)}
        if self._z is not None:
            every.add(self.discrete_state_ticket(self._z))
        self._outputs_cache = self.DeclareCacheEntry(
            "compiled_outputs",
            ValueProducer(allocate=lambda: AbstractValue.Make((np.zeros(nx), np.zeros(n))),
                          calc=self._calc_compiled_outputs), every)
        self.link_state_output = self.DeclareVectorOutputPort("link_state", BasicVector(nx), self._calc_link)
        self.feedforward_output = self.DeclareVectorOutputPort("feedforward", BasicVector(n), self._calc_feedforward)

    def _pack_compiled(self) -> None:
        """``self.compiled`` = (MF, MI, CF, CI) for :func:`~mami_drake.kernels.endpoint.compensation_outputs`,
        or None (the Python path: a rotor term without the mechanism's compiled step, or a
        desired acceleration whose G~ is not square)."""
        from mami_drake.kernels.endpoint import C_COMPLIANCE, C_FRICTION, pack_compensation
        from mami_drake.kernels.mechanism import KernelUnavailable

        self.compiled = None
        n, m = self._n, self._m
        rotor = bool(np.any(self._rotor > 0))
        try:
            kernel = self.model.compiled_kernel()
        except KernelUnavailable:
            return
        if rotor and (self._kin is None or (not self.rotor_feedback and n != 2 * m)):
            return
        if sorted(self._actuator_phi.tolist()) != list(range(n)):
            return
        friction = np.zeros((n, C_FRICTION))
        for j in self._frictional:
            fr = self._joints[j].friction
            friction[j] = [1.0, fr.coulomb, fr.static_torque, fr.stribeck_velocity, fr.regularization_velocity,
                           fr.viscous]
        compliance = np.zeros((n, C_COMPLIANCE))
        for j in self._compliant:
            c = self._joints[j].compliance
            k1, k2, k3, d1, d2 = c.curve()
            t1, t2 = c.limit_torques if len(c.stiffness) == 3 else (math.inf, math.inf)
            compliance[j] = [1.0, len(c.stiffness), k1, k2, k3, t1, t2, d1, d2]
        CF, CI = pack_compensation(
            n=n, m=m, nq=self._nq, rotor=rotor, feedback=self.rotor_feedback, observer=bool(self._obs),
            iq=self._iq, iv=self._iv, actuator_phi=self._actuator_phi, B=self._rotor, g=self._g, J=self._J,
            friction=friction, compliance=compliance)
        self.compiled = (kernel.MF, kernel.MI, CF, CI)

    def _calc_compiled_outputs(self, context, value) -> None:
        from mami_drake.kernels.endpoint import compensation_outputs

        link, ff = value.get_mutable_value()
        MF, MI, CF, CI = self.compiled
        z = self._g if self._z is None else context.get_discrete_state(self._z).value()
        zero = np.zeros(self._n)

        def read(port, needed, size):
            # Each input as the Python path reads it: only where its output needs it (an
            # unconnected one then raises there, naming the port); zeros where it is not read.
            return port.Eval(context) if needed or port.HasValue(context) else np.zeros(size)

        rotor = bool(np.any(self._rotor > 0))
        status = compensation_outputs(MF, MI, CF, CI, self.motor_state_input.Eval(context),
                                      read(self.applied_input, False, self._n),
                                      read(self.desired_input, rotor and not self.rotor_feedback, 3 * self._m),
                                      read(self.law_actuation_input, rotor and self.rotor_feedback, self._n),
                                      zero if self._z is None else z, link, ff)
        if status != 0:  # the reference decides (the mechanism's Python step, or its error)
            link[:] = self._python_link(context)
            ff[:] = self._python_feedforward(context)

    def _home_inertia(self) -> np.ndarray:
        """diag I*(phi0) of the controller's model at home, at rest."""
        model = self.model
        return np.diag(model.step(np.asarray(model.phi0, dtype=float), np.zeros(self._n)).inertia).copy()

    def observer_estimate(self, z, thetadot) -> np.ndarray:
        """d_hat = z + g J theta_dot per observer joint (phi order, 0 elsewhere): the torque the
        joint's motion shows beyond what the law's commanded acceleration takes, J (theta_ddot - a)."""
        return np.where(self._g > 0, np.asarray(z) + self._g * self._J * np.asarray(thetadot), 0.0)

    def _update_observer(self, context, state) -> None:
        xs = np.asarray(self.motor_state_input.Eval(context), dtype=float)
        _, thetadot = self._phi_of(xs)
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        a = self.commanded_acceleration(xs, self.law_actuation_input.Eval(context), scratch)
        z = np.asarray(context.get_discrete_state(self._z).value(), dtype=float)
        g, J, h = self._g, self._J, self._period
        z_next = z + h * (-g * z - g * g * J * thetadot - g * J * a)
        state.get_mutable_vector(self._z).SetFromVector(np.where(g > 0, z_next, 0.0))

    def _forced_observer(self, context, state) -> None:
        t, tol = context.get_time(), self._forced_tolerance
        if tol is None or abs(t - round(t / self._period) * self._period) <= tol:
            self._update_observer(context, state)

    def friction_torque(self, thetadot) -> np.ndarray:
        """F(theta_dot) per joint in phi's order (0 where no friction is modelled)."""
        out = np.zeros(self._n)
        for j in self._frictional:
            out[j] = float(self._joints[j].friction.torque(thetadot[j]))
        return out

    def desired_acceleration(self, xs, desired, scratch=None) -> np.ndarray:
        """phiddot_d = G~^-1 ((u_d_ddot, u_d_ddot) - H~ phidot) at the encoder state ``xs`` (phi order)."""
        m = self._m
        u_dd = np.asarray(desired, dtype=float)[2 * m : 3 * m]
        Gt, H = self._model_at(xs, scratch, "G_tilde", "H_tilde_phidot")
        return np.linalg.solve(Gt, np.concatenate([u_dd, u_dd]) - H)

    def _model_at(self, xs, scratch, *names) -> tuple:
        """The controller's model step at the encoder state ``xs``: the named quantities (the
        compiled kernel's step, or the mechanism's Python step where it has none or it fails)."""
        model = self.model
        meas = model.measured(xs)
        if self._kin is not None:
            hint = self._kin.hint_from_positions(xs[: model.num_positions])
            out = self._kin.step(meas.phi, meas.phidot, hint)
            if out["status"] == 0:
                return tuple(out[k] for k in names)
        step = model.step(meas.phi, meas.phidot, meas.hint, scratch=scratch)
        return tuple(getattr(step, k) for k in names)

    def commanded_acceleration(self, xs, law_actuation, scratch=None) -> np.ndarray:
        """a = I*^-1 (T_law - N) at the encoder state ``xs`` on the controller's model (phi order;
        ``law_actuation`` in actuator order): the joint acceleration the law's torque asks for."""
        tau = np.zeros(self._n)
        tau[self._actuator_phi] = np.asarray(law_actuation, dtype=float)
        inertia, bias = self._model_at(xs, scratch, "inertia", "bias")
        return np.linalg.solve(inertia, tau - bias)

    def rotor_torque(self, xs, desired, scratch=None, law_actuation=None) -> np.ndarray:
        """B a per joint in phi's order (0 where no rotor is modelled or ``inertia`` is off): a the
        law's commanded acceleration when ``law_actuation`` is given, else the desired one."""
        if not np.any(self._rotor > 0):
            return np.zeros(self._n)
        if law_actuation is not None:
            return self._rotor * self.commanded_acceleration(xs, law_actuation, scratch)
        return self._rotor * self.desired_acceleration(xs, desired, scratch)

    def link_angles(self, theta, thetadot, applied_phi, rotor=None) -> np.ndarray:
        """phi_est = theta - K^-1(applied - F(theta_dot) - rotor) on the compliant joints
        (``rotor``: B a in phi's order; None: 0)."""
        phi = np.array(theta, dtype=float)
        f = self.friction_torque(thetadot)
        if rotor is not None:
            f = f + rotor
        for j in self._compliant:
            phi[j] = theta[j] - self._joints[j].compliance.deflection(float(applied_phi[j] - f[j]))
        return phi

    def _phi_of(self, xs):
        return xs[self._iq], xs[self._nq + self._iv]

    def _rotor_of(self, context, xs) -> np.ndarray | None:
        if not np.any(self._rotor > 0):
            return None
        return self._rotor_cache.Eval(context)

    def _calc_rotor(self, context, value) -> None:
        xs = np.asarray(self.motor_state_input.Eval(context), dtype=float)
        value.set_value(self._rotor_now(context, xs))

    def _rotor_now(self, context, xs) -> np.ndarray:
        scratch = self._scratch.get_mutable_cache_entry_value(context).GetMutableValueOrThrow()
        if self.rotor_feedback:
            return self.rotor_torque(xs, None, scratch, law_actuation=self.law_actuation_input.Eval(context))
        return self.rotor_torque(xs, self.desired_input.Eval(context), scratch)

    def _calc_link(self, context, output) -> None:
        if self.compiled is not None:
            self.applied_input.Eval(context)  # link_state reads it (raises, naming it, where unconnected)
            output.SetFromVector(self._outputs_cache.Eval(context)[0])
            return
        output.SetFromVector(self._python_link(context))

    def _python_link(self, context) -> np.ndarray:
        xs = np.array(self.motor_state_input.Eval(context), dtype=float)
        theta, thetadot = self._phi_of(xs)
        applied = np.empty(self._n)
        applied[self._actuator_phi] = self.applied_input.Eval(context)
        xs[self._iq] = self.link_angles(theta, thetadot, applied, self._rotor_of(context, xs))
        return xs

    def _calc_feedforward(self, context, output) -> None:
        if self.compiled is not None:
            output.SetFromVector(self._outputs_cache.Eval(context)[1])
            return
        output.SetFromVector(self._python_feedforward(context))

    def _python_feedforward(self, context) -> np.ndarray:
        xs = np.asarray(self.motor_state_input.Eval(context), dtype=float)
        _, thetadot = self._phi_of(xs)
        f = self.friction_torque(thetadot)
        rotor = self._rotor_of(context, xs)
        if rotor is not None:
            f = f + rotor
        if self._z is not None:
            f = f - self.observer_estimate(context.get_discrete_state(self._z).value(), thetadot)
        return f[self._actuator_phi]
