"""The exact plant with the macro robot's actuation: motors, compliant gears, friction, drives.

:class:`ActuatedPlant` integrates the mechanism's exact reduced dynamics (Eq. 1, on the loop
closure, as :class:`~mami_drake.plants.exact.ReducedPlant` does) with each joint's
:class:`~mami_drake.plants.transmission.JointActuation` in its state and its derivative.
Everything is referred to the link side (angles divided, torques multiplied by the gear
ratio N). For a joint j:

- rigid gear (no compliance): its rotor adds B_j = J_m N^2 to I*'s diagonal and friction
  acts on phidot_j::

      (I* + diag(B)) phiddot + N(phi, phidot) = tau_a - tau_f(phidot)      (rigid joints)

- compliant gear: the motor side theta_j = theta_m / N is a state with its rate, and the
  gear's transmission torque tau_t = K(delta) + D delta_dot, delta = theta + e(N theta) - phi,
  drives the link::

      I* phiddot + N = tau_t                                                (on the link)
      B theta_ddot = tau_a - (1 + N e'(N theta)) tau_t - tau_f(theta_dot)  (the motor side)

  (the factor 1 + N e' is the virtual work of the transmission error: the gear's
  instantaneous ratio varies, and the power it passes is conserved);

- a current loop: tau_a' = 2 pi f_c (T_cmd - tau_a); without one tau_a = T_cmd, the
  commanded torque at the actuation input. The lag is integrated exactly, not by the
  integrator: the command is held between the controller's samples (a sampled controller
  changes it only at its discrete events, where the integrator's steps end), so over each step
  tau_a(t) = T_cmd + (tau_s - T_cmd) exp(-2 pi f_c (t - t_s)) from the value tau_s at the step's
  start t_s (a discrete state, advanced at every step by the same formula with the command of
  the step before). As a continuous state, the 1 kHz lag (eigenvalue -6.3e3 1/s) made the
  error-controlled RK3 take 1e-5 s steps to resolve its transient after each command change at
  1e-8 accuracy (119 000 steps in 0.2 s against 400 for the ideal plant).

The drives' transient on the motor side (``drive_transient="analytic"``, the default): the
exponential also drives a compliant joint's motor, B theta_ddot = T + (tau_s - T) exp(-r s) -
..., and resolving its 0.16 ms response after every sample cost the integrator several short
steps. Its particular solution from rest at the step's start,

    psi(t) = (tau_s - T) / (B r^2) (exp(-r s) - 1 + r s),   B psi'' = (tau_s - T) exp(-r s),

is taken out of the integrated state: the state holds theta~ = theta - psi(t) (and its rate),
whose equation B theta~_ddot = T - (1 + N e') tau_t - tau_f is the same with the held command T
in place of tau_a(t) and tau_t, tau_f at the true theta = theta~ + psi. This is a change of
variable, exact: the integrator sees the motor's smooth motion and the remaining coupling of psi
through the gear (K psi, D psi', 2e-3 of the forcing at the datasheet values). At every step's
start an unrestricted update re-bases the drives (t_s, tau_s) and adds psi, psi' into theta~, so
psi restarts from 0; the true state, every output and the log are unchanged by it
(:meth:`ActuatedPlant.true_state`). ``"integrated"`` keeps theta itself in the state (the
reference).

Error weights (``error_weights``, :func:`error_weights_for`): the context holds w x, w a power of
two per state, so that Drake's error norm (an infinity norm of the local error in each state's
own unit; pydrake does not bind the integrators' weight vectors) weighs each state by w. A
power of two changes no digit of any stage: on the same steps the trajectory is bit-identical;
only the steps the error control picks change. The link angles keep weight 1.

The continuous state is w x, x = (phi, phidot, theta~_c, theta~_dot_c) with theta_c over the
compliant joints in phi's order; the discrete state ``drive`` is (t_s, tau_s over the joints
with a current loop). The compiled derivative is one call (plants/actuation_kernel.py,
:func:`~mami_drake.plants.actuation_kernel.actuated_plant_derivative`: the command, the drives,
the mechanism's compiled closure ``reduced_state_warm`` and the gears); the reference path makes
the same calls one by one, interpreted (``.py_func``), so compiled and interpreted agree to
rounding.
"""

from __future__ import annotations

import math

import numpy as np
from pydrake.systems.framework import BasicVector

from mami_drake.kernels.gear import stiffness_torque as _stiffness_torque
from mami_drake.kernels.gear import transmission_error as _transmission_error
from mami_drake.mechanisms.base import MacroMicroMechanism, as_vector
from mami_drake.plants.actuation_kernel import (
    P_B,
    P_D1,
    P_D2,
    P_DAMP,
    P_K1,
    P_K2,
    P_K3,
    P_N,
    actuated_plant_derivative,
    actuated_xdot,
    actuated_xdot_shifted,
    drive_torques,
)
from mami_drake.plants.exact import ReducedPlant
from mami_drake.plants.transmission import Actuation, ActuationError, P, actuation_tables

__all__ = ["DRIVE_TRANSIENTS", "ActuatedPlant", "actuated_xdot", "actuated_xdot_shifted", "error_weights_for",
           "state_indices"]

DRIVE_TRANSIENTS = ("analytic", "integrated")
"""How a compliant joint's motor side takes its drive's transient: "analytic" (theta~ = theta -
psi(t) integrated, psi in closed form; the default) or "integrated" (theta itself; the reference)."""


def state_indices(model: MacroMicroMechanism) -> tuple[np.ndarray, np.ndarray]:
    """(phi's indices in the plant's q, phidot's in its v): the mechanism's
    ``phi_position_indices`` and ``phi_velocity_indices``."""
    nq, nv = model.num_positions, model.num_velocities
    iq = np.asarray(model.phi_position_indices, dtype=int)
    iv = np.asarray(model.phi_velocity_indices, dtype=int)
    if not (np.all((iq >= 0) & (iq < nq)) and np.all((iv >= 0) & (iv < nv))):
        raise ValueError(f"{model.name}: phi_position_indices / phi_velocity_indices are not in the plant's q / v")
    return iq, iv


# ----------------------------------------------------------------------------- the plant
class ActuatedPlant(ReducedPlant):
    """The exact reduced dynamics with each joint's motor, gear, friction and current loop.

    .. pydrake_system::

        name: ActuatedPlant
        input_ports:
        - actuation
        output_ports:
        - state
        - phi_state
        - motor_state
        - motor_phi_state

    - ``actuation`` (n_phi): the commanded joint (output-side) torques in the plant's actuator
      order, as on :class:`~mami_drake.plants.exact.ReducedPlant`.
    - ``state``: the link side's tree state (q, v), the true configuration (as ReducedPlant).
    - ``phi_state`` (2 n_phi): the link side (phi, phidot).
    - ``motor_state``: what motor-side encoders report, in the layout of ``state``: the link
      state with each compliant joint's phi, phidot replaced by the motor side theta = theta_m / N
      and its rate (the other coordinates only warm-start a controller's closure solve). The
      compliance and the transmission error are invisible in it.
    - ``motor_phi_state`` (2 n_phi): (theta, theta_dot) in phi's order, theta = phi on rigid joints.

    The continuous state is (phi, phidot, theta_c, theta_dot_c), the discrete state ``drive``
    (t_s, tau_s) (module docstring); the default is ``default_phi`` at rest with every gear
    unloaded and every drive at zero torque. A current loop needs a command held between
    discrete events (a sampled controller), which the exact lag assumes.

    ``locked_joints`` (phi indices): joints held by a mechanical lock at their initial angle
    (a brake or a weld, not a servo): their acceleration and rate are exactly 0, the other
    joints move as the robot with those joints welded, and the torque commanded to a locked
    joint is taken by the lock (the macro-alone baseline: a macro robot with its micro joints
    welded at nominal, docs/micro_stage.md). A locked joint must have a rigid transmission.

    ``drive_transient``: "analytic" (the compliant joints' motor sides integrated as theta -
    psi(t), module docstring) or "integrated" (the reference). ``error_weights``: the
    integrator's weight per continuous state, (phi, phidot, theta_c, theta_dot_c), positive
    powers of two with 1 on phi (:func:`error_weights_for` argues a run's); None: all 1.

    Raises (construction):
        ActuationError: ``actuation`` is not one JointActuation per actuated joint,
            ``locked_joints`` is not a set of rigid joints' phi indices, or ``drive_transient``
            or ``error_weights`` is not one of the above.
    Raises (simulation): as ReducedPlant; and RuntimeError naming the time when I* + diag(B)
        is singular.
    """

    def __init__(
        self,
        model: MacroMicroMechanism,
        actuation: Actuation,
        *,
        name: str = "ActuatedPlant",
        default_phi=None,
        default_phidot=None,
        compiled: bool = False,
        joint_ranges: bool = True,
        locked_joints=(),
        drive_transient: str = "analytic",
        error_weights=None,
    ):
        if not isinstance(actuation, Actuation):
            raise ActuationError(f"actuation must be an Actuation, got {type(actuation).__name__}")
        n = model.n_phi
        if len(actuation.joints) != n:
            raise ActuationError(
                f"{actuation.source or 'actuation'}: {len(actuation.joints)} joints for a mechanism with {n}"
            )
        tables = actuation_tables(actuation)
        comp = np.flatnonzero(tables.compliant_index >= 0)
        loops = np.flatnonzero(tables.loop_index >= 0)
        locked = self._locked_indices(locked_joints, n)
        if set(locked) & set(comp.tolist()):
            raise ActuationError(
                f"locked_joints {locked}: a locked joint must have a rigid transmission (compliant: {comp.tolist()}); "
                "the lock holds the link side"
            )
        phi0 = model.phi0 if default_phi is None else as_vector("default_phi", default_phi, n)
        phidot0 = np.zeros(n) if default_phidot is None else as_vector("default_phidot", default_phidot, n)
        if len(locked):
            phidot0 = phidot0.copy()
            phidot0[locked] = 0.0
        w = self._error_weights(error_weights, n, len(comp))
        extra = np.concatenate(self._unloaded(tables, phi0, phidot0, comp)) * w[2 * n :]
        super().__init__(
            model,
            name=name,
            default_phi=phi0,
            default_phidot=phidot0 * w[n : 2 * n],
            compiled=compiled,
            joint_ranges=joint_ranges,
            extra_state=extra,
        )
        self._actuation_settings = actuation
        self._tables = tables
        self._comp = comp
        self._loops = loops
        self._nc, self._nl = len(comp), len(loops)
        self._iq, self._iv = state_indices(model)
        self._locked = locked
        self._xdot = actuated_xdot_shifted if compiled else actuated_xdot_shifted.py_func
        self._rates = tables.params[loops, P["rate"]]
        if drive_transient not in DRIVE_TRANSIENTS:
            raise ActuationError(f"drive_transient must be one of {list(DRIVE_TRANSIENTS)}, got {drive_transient!r}")
        self._drive_transient = drive_transient
        # The compliant joints with a current loop whose motor side is integrated in theta~ =
        # theta - psi(t) (module docstring): (their index among the compliant ones, among the loops,
        # their phi index), and their B.
        shifted = [j for j in comp if tables.loop_index[j] >= 0] if drive_transient == "analytic" else []
        self._shift_c = np.array([int(np.flatnonzero(comp == j)[0]) for j in shifted], dtype=int)
        self._shift_l = np.array([int(tables.loop_index[j]) for j in shifted], dtype=int)
        self._shift_j = np.array(shifted, dtype=int)
        self._shift_B = tables.params[self._shift_j, P_B] if shifted else np.zeros(0)
        self._no_shift = np.zeros(2 * len(comp))
        self._shifted_flags = np.zeros(n, dtype=np.int64)
        self._shifted_flags[self._shift_j] = 1
        self._no_flags = np.zeros(n, dtype=np.int64)
        self._drives = drive_torques if compiled else drive_torques.py_func
        # The state's units: the context holds w x (w = 1 on phi, phidot), so that the integrator's
        # error norm weighs each motor-side state by w (powers of two: exact).
        self._w = w
        # The drives' lag, integrated exactly over each step: (t_s, tau_s) at the step's start.
        self._drive = self.DeclareDiscreteState(np.zeros(1 + len(loops)))
        if len(shifted):
            self.DeclarePerStepUnrestrictedUpdateEvent(self._rebase_drive)
        elif len(loops):
            self.DeclarePerStepDiscreteUpdateEvent(self._update_drive)
        nx = model.num_positions + model.num_velocities
        # With shifted motor sides theta = theta~ + psi(t), and psi depends on the time and the
        # held command (the actuation input) as well as the state.
        motor_deps = {self.all_sources_ticket()} if len(shifted) else {self.all_state_ticket()}
        self.DeclareVectorOutputPort("motor_state", BasicVector(nx), self._calc_motor_state, motor_deps)
        self.DeclareVectorOutputPort("motor_phi_state", BasicVector(2 * n), self._calc_motor_phi_state, motor_deps)

    # ------------------------------------------------------------------ accessors
    @property
    def actuation(self) -> Actuation:
        return self._actuation_settings

    @property
    def compliant_joints(self) -> np.ndarray:
        """phi indices of the compliant joints (the order of theta_c)."""
        return self._comp.copy()

    @property
    def current_loop_joints(self) -> np.ndarray:
        return self._loops.copy()

    @property
    def drive_transient(self) -> str:
        """"analytic" (the motor side's response to the drives' transient in closed form) or
        "integrated" (by the integrator; the reference)."""
        return self._drive_transient

    @property
    def shifted_joints(self) -> np.ndarray:
        """phi indices of the compliant joints whose motor side is integrated as theta - psi(t)."""
        return self._shift_j.copy()

    @property
    def locked_joints(self) -> np.ndarray:
        """phi indices of the joints held by the mechanical lock (empty: none)."""
        return self._locked.copy()

    @staticmethod
    def _locked_indices(locked_joints, n: int) -> np.ndarray:
        try:
            idx = np.asarray(locked_joints, dtype=float).ravel()
        except (TypeError, ValueError):
            raise ActuationError(f"locked_joints must be phi indices, got {locked_joints!r}") from None
        if np.any(~np.isfinite(idx)) or np.any(idx != np.round(idx)) or np.any((idx < 0) | (idx >= n)):
            raise ActuationError(f"locked_joints must be phi indices in [0, {n}), got {locked_joints!r}")
        out = np.unique(idx.astype(int))
        if len(out) != len(idx):
            raise ActuationError(f"locked_joints has a repeated index: {locked_joints!r}")
        return out

    def get_motor_state_output_port(self):
        return self.GetOutputPort("motor_state")

    @staticmethod
    def _unloaded(tables, phi, phidot, comp):
        """(theta_c, theta_dot_c) with every compliant gear unloaded at (phi, phidot):
        theta + e(N theta) = phi (a fixed point; |N e'| << 1), theta_dot (1 + N e') = phidot."""
        theta = np.array([phi[j] for j in comp], dtype=float)
        thetadot = np.array([phidot[j] for j in comp], dtype=float)
        for k, j in enumerate(comp):
            N = tables.params[j, P_N]
            row = tables.te[j]
            t = phi[j]
            for _ in range(50):
                e, de = _transmission_error.py_func(N * t, row)
                step = (t + e - phi[j]) / (1.0 + N * de)
                t -= step
                if abs(step) < 1e-16:
                    break
            _, de = _transmission_error.py_func(N * t, row)
            theta[k] = t
            thetadot[k] = phidot[j] / (1.0 + N * de)
        return theta, thetadot

    def SetPhiState(self, context, phi, phidot=None) -> None:
        """Sets the link side (phi, phidot) with every gear unloaded and every drive at zero torque."""
        n = self._n
        phi = as_vector("phi", phi, n)
        phidot = np.zeros(n) if phidot is None else as_vector("phidot", phidot, n)
        if len(self._locked) and np.any(phidot[self._locked] != 0.0):
            raise ValueError(
                f"{self.get_name()}: the locked joints {self._locked.tolist()} cannot move (phidot "
                f"{phidot[self._locked].tolist()})"
            )
        theta, thetadot = self._unloaded(self._tables, phi, phidot, self._comp)
        self.ValidateContext(context)
        context.SetContinuousState(np.concatenate([phi, phidot, theta, thetadot]) * self._w)
        context.SetDiscreteState(int(self._drive), np.concatenate([[context.get_time()], np.zeros(self._nl)]))

    def SetActuatorState(self, context, theta=None, thetadot=None, torque=None) -> None:
        """Sets the motor sides (theta_c, theta_dot_c, over the compliant joints) and the drives'
        torques now (over the joints with a current loop); None keeps a part."""
        n, nc, nl = self._n, self._nc, self._nl
        if torque is not None:
            context.SetDiscreteState(
                int(self._drive), np.concatenate([[context.get_time()], as_vector("torque", torque, nl)])
            )
        x = self.true_state(context)
        if theta is not None:
            x[2 * n : 2 * n + nc] = as_vector("theta", theta, nc)
        if thetadot is not None:
            x[2 * n + nc : 2 * n + 2 * nc] = as_vector("thetadot", thetadot, nc)
        context.SetContinuousState((x - self._full_shift(context)) * self._w)

    def true_state(self, context) -> np.ndarray:
        """The continuous state with the true motor sides, (phi, phidot, theta_c, theta_dot_c), from
        the context's own: w (phi, phidot, theta~_c, theta~_dot_c), whose shifted joints hold
        theta~ = theta - psi(t) and whose motor sides are weighted by w (module docstring)."""
        return context.get_continuous_state_vector().CopyToVector() / self._w + self._full_shift(context)

    @property
    def error_weights(self) -> np.ndarray:
        """The integrator's error weight of each continuous state, in the order (phi, phidot,
        theta_c, theta_dot_c) (:func:`error_weights_for`; all 1: unweighted)."""
        return self._w.copy()

    @staticmethod
    def _error_weights(weights, n: int, nc: int) -> np.ndarray:
        size = 2 * n + 2 * nc
        if weights is None:
            return np.ones(size)
        try:
            w = np.asarray(weights, dtype=float)
        except (TypeError, ValueError):
            raise ActuationError(f"error_weights must be {size} numbers (phi, phidot, theta_c, theta_dot_c), got "
                                 f"{weights!r}") from None
        if w.shape != (size,):
            raise ActuationError(f"error_weights must be {size} numbers (phi, phidot, theta_c, theta_dot_c), got "
                                 f"shape {w.shape}")
        if not np.all(np.isfinite(w)) or np.any(w <= 0) or np.any(np.frexp(w)[0] != 0.5):
            raise ActuationError(f"error_weights must be positive powers of two (a change of units, exact in "
                                 f"binary), got {w.tolist()}")
        if np.any(w[:n] != 1.0):
            raise ActuationError("error_weights of phi must be 1 (the link angles are the plate's: unweighted)")
        return w

    def _phi_phidot(self, context) -> tuple[np.ndarray, np.ndarray]:
        x = context.get_continuous_state_vector().CopyToVector()
        return x[: self._n], x[self._n : 2 * self._n] / self._w[self._n : 2 * self._n]

    def _calc_phi_state(self, context, output) -> None:
        output.SetFromVector(np.concatenate(self._phi_phidot(context)))

    def _full_shift(self, context) -> np.ndarray:
        """The context's state's offset to the true one (0 on phi, phidot)."""
        return np.concatenate([np.zeros(2 * self._n), self._motor_shift(context)])

    def _motor_shift(self, context, cmd=None) -> np.ndarray:
        """(psi, psi_dot) over the compliant joints at the context's time under the held command
        ``cmd`` (phi's order; default: the actuation input's): on a shifted joint, the motor side's
        response from rest at the step's start t_s to the drive's transient,

            B psi'' = (tau_s - T) exp(-r (t - t_s)),  psi(t_s) = psi'(t_s) = 0:
            psi = (tau_s - T) / (B r^2) (exp(-r s) - 1 + r s),  psi' = (tau_s - T) / (B r) (1 - exp(-r s)),

        s = t - t_s, r = 2 pi f_c (:func:`~mami_drake.plants.actuation_kernel.drive_torques`); 0 elsewhere."""
        if not len(self._shift_j):
            return self._no_shift
        return self._drive_now(context, cmd, self._shifted_flags)[1]

    def _drive_now(self, context, cmd, flags):
        cmd = self._torque(context) if cmd is None else np.asarray(cmd, dtype=float)
        t = self._tables
        d = context.get_discrete_state(int(self._drive)).value()
        return self._drives(context.get_time(), d, cmd, t.params, t.loop_index, t.compliant_index, flags)

    def DriveTorque(self, context, torque=None) -> np.ndarray:
        """The drives' torques tau_a at the context's time (phi's order) under the commanded
        ``torque`` (phi's order; default: the actuation input's)."""
        if not self._nl:
            return (self._torque(context) if torque is None else np.asarray(torque, dtype=float)).copy()
        return self._drive_now(context, torque, self._no_flags)[0]

    def motor_phi(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(theta, theta_dot) in phi's order from a continuous state x (phi on rigid joints)."""
        n, nc = self._n, self._nc
        theta = np.array(x[:n], dtype=float)
        thetadot = np.array(x[n : 2 * n], dtype=float)
        theta[self._comp] = x[2 * n : 2 * n + nc]
        thetadot[self._comp] = x[2 * n + nc : 2 * n + 2 * nc]
        return theta, thetadot

    def transmission_torque(self, x) -> np.ndarray:
        """tau_t of every compliant joint (phi's order; 0 on rigid joints) at a state x [N m]."""
        n, nc = self._n, self._nc
        out = np.zeros(n)
        for c, j in enumerate(self._comp):
            p = self._tables.params[j]
            theta, thetadot = x[2 * n + c], x[2 * n + nc + c]
            e, de = _transmission_error.py_func(p[P_N] * theta, self._tables.te[j])
            delta = theta + e - x[j]
            out[j] = _stiffness_torque.py_func(delta, p[P_K1], p[P_K2], p[P_K3], p[P_D1], p[P_D2]) + p[P_DAMP] * (
                (1.0 + p[P_N] * de) * thetadot - x[n + j]
            )
        return out

    # ------------------------------------------------------------------ internals
    def _lock(self, inertia, bias, tau_a):
        """The locked joints' rows and columns of (I*, N, tau_a) replaced so that their
        acceleration is exactly 0: the free joints then solve I*_ff phiddot_f + N_f = tau_f,
        the dynamics of the robot with the locked joints welded (their rates are 0 in the
        state, so N is already that of the welded robot; a rigid gear's rotor and friction
        act at phidot = 0, i.e. not at all). The lock's reaction takes whatever torque is
        commanded there."""
        k = self._locked
        M = np.array(inertia, dtype=float)
        M[k, :] = 0.0
        M[:, k] = 0.0
        M[k, k] = 1.0
        b = np.array(bias, dtype=float)
        b[k] = 0.0
        tau = np.array(tau_a, dtype=float)
        tau[k] = 0.0
        return M, b, tau

    def _rebase_drive(self, context, state) -> None:
        # At a step's start (before every discrete update: Drake's order), with the command of
        # the step before: the drives' torques now become (t_s, tau_s), and the shifted motor
        # sides absorb psi, psi' (so that psi restarts from 0). The true state is unchanged.
        tau = self.DriveTorque(context)
        x = self.true_state(context)
        state.get_mutable_continuous_state().get_mutable_vector().SetFromVector(x * self._w)
        state.get_mutable_discrete_state().get_mutable_vector(int(self._drive)).SetFromVector(
            np.concatenate([[context.get_time()], tau[self._loops]])
        )

    def _update_drive(self, context, discrete_state) -> None:
        # At a step's start every discrete update reads the inputs as they were over the step
        # before (Drake's simultaneous updates), so this is tau_a at the end of that step.
        tau = self.DriveTorque(context)
        discrete_state.get_mutable_vector(int(self._drive)).SetFromVector(
            np.concatenate([[context.get_time()], tau[self._loops]])
        )

    def _calc_motor_phi_state(self, context, output) -> None:
        theta, thetadot = self.motor_phi(self.true_state(context))
        output.SetFromVector(np.concatenate([theta, thetadot]))

    def _calc_motor_state(self, context, output) -> None:
        r = self._closure.Eval(context)
        q = np.array(r.solution.q, dtype=float)
        v = np.array(r.v, dtype=float)
        theta, thetadot = self.motor_phi(self.true_state(context))
        q[self._iq] = theta
        v[self._iv] = thetadot
        output.SetFromVector(np.concatenate([q, v]))

    def DoCalcTimeDerivatives(self, context, derivatives) -> None:
        y = context.get_continuous_state_vector().CopyToVector()
        if self._kernel is not None and not len(self._locked) and self._actuation.HasValue(context):
            # One compiled call (the reference path below, fused); on a failure the reference
            # path raises the error with its message.
            t = self._tables
            status, ydot = actuated_plant_derivative(
                self._kernel.MF, self._kernel.MI, y, self._w, self._actuation.Eval(context),
                context.get_discrete_state(self._warm_start_index).value(), self._payload_change(context),
                context.get_time(), context.get_discrete_state(int(self._drive)).value(), t.params, t.te,
                t.compliant_index, t.loop_index, self._shifted_flags,
            )
            if status == 0:
                derivatives.get_mutable_vector().SetFromVector(ydot)
                return
        x = y / self._w
        n = self._n
        if self._nl:  # on the shifted joints tau_a = T: their transient is in psi
            tau_a, shift = self._drive_now(context, None, self._shifted_flags)
        else:
            tau_a, shift = self._torque(context), self._no_shift
        inertia = bias = None
        if self._kernel is not None:
            from mami_drake.kernels.compiled import reduced_state_warm

            warm = context.get_discrete_state(self._warm_start_index).value()
            status, _, _, inertia, bias = reduced_state_warm(
                self._kernel.MF, self._kernel.MI, x[:n], x[n : 2 * n], warm, self._payload_change(context)
            )
            if status != 0:
                inertia = None  # the reference below raises the closure error with its message
        if inertia is None:
            r = self._closure.Eval(context)
            inertia, bias = r.inertia, r.bias
        if len(self._locked):
            inertia, bias, tau_a = self._lock(inertia, bias, tau_a)
        t = self._tables
        ok, xdot = self._xdot(x, shift, tau_a, inertia, bias, t.params, t.te, t.compliant_index)
        if not ok:
            raise RuntimeError(
                f"{self.get_name()}: the actuated dynamics are not finite at t = {context.get_time():.9g} s "
                "(a non-finite state, or I* + diag(B) not positive definite)"
            )
        derivatives.get_mutable_vector().SetFromVector(xdot * self._w)


# ----------------------------------------------------------------------------- the wiring
def scenario_actuation(scenario, model) -> Actuation:
    """The run's :class:`Actuation`: the scenario's ``actuation`` file, "ideal", or (None) the
    mechanism description's ``actuation:`` section (ideal for a mechanism without one), off its
    file by ``plant.deviation``."""
    from mami_drake.plants.transmission import deviated_actuation, load_actuation

    a = scenario.plant.actuation
    if a == "ideal":
        return Actuation.ideal_for(model)
    if a is None:
        source = model.source
        actuation = load_actuation(source, model) if source is not None else Actuation.ideal_for(model)
    else:
        actuation = load_actuation(a, model)
    d = scenario.plant.deviation  # the plant off its file (what the controller does not know)
    return deviated_actuation(actuation, stiffness=d.stiffness, friction=d.friction,
                              transmission_error=d.transmission_error,
                              transmission_error_phase=d.transmission_error_phase)


def make_exact_plant(scenario, plant_model, default_phi, *, actuation=None, locked_joints=()):
    """The exact plant of a run: :class:`ReducedPlant` with ideal actuators (the paper's), else
    :class:`ActuatedPlant` with the run's actuation (``actuation``: in place of the scenario's),
    and with ``locked_joints`` (phi indices) welded (ActuatedPlant, whatever the actuation)."""
    actuation = scenario_actuation(scenario, plant_model) if actuation is None else actuation
    compiled = scenario.control.backend == "compiled"
    if actuation.current_loop_joints and not (scenario.held and scenario.plant.kind == "exact"):
        raise ActuationError(
            f"{actuation.source}: a current loop on the exact plant needs a sampled controller (controller_sampling "
            "sampled): its lag is integrated exactly for a command held between samples"
        )
    if actuation.ideal and not len(locked_joints):
        return ReducedPlant(plant_model, default_phi=default_phi, compiled=compiled)
    weights = error_weights_for(actuation, encoders=scenario.sensors.encoders,
                                law_rate=float(np.min(scenario.gains.lambdas)))
    return ActuatedPlant(plant_model, actuation, default_phi=default_phi, compiled=compiled,
                         locked_joints=locked_joints, error_weights=weights)


def _time_weight(seconds: float) -> float:
    """The power of two at or above ``seconds`` (a weight no looser than the time it stands for)."""
    return float(2.0 ** np.ceil(np.log2(seconds)))


def error_weights_for(actuation: Actuation, *, encoders: str = "motor", law_rate: float = 5.0) -> np.ndarray | None:
    """The integrator's error weights of a run's actuated plant, per state (phi, phidot,
    theta_c, theta_dot_c); None (unweighted) without a compliant joint.

    The error-controlled integrator bounds each state's local error by the accuracy in that
    state's own unit: rad for an angle, rad/s for a rate. What the studies report is the plate's
    pose, i.e. the link angles phi (weight 1, as on the idealized plant). A rate error dv made in
    one step becomes an angle error dv tau, tau the time it lasts; so a rate's weight is a time,
    rounded up to a power of two (never looser than the argument; exact units):

    - a rate the controller reads (a motor rate under motor-side encoders, a rigid joint's rate,
      a link rate under link-side encoders) lasts until the law's slowest loop removes it:
      tau = 1 / lambda_min (``law_rate``: the paper's lambda = 5 1/s on e_bar, Eqs. 115-116:
      0.2 s, weight 2^-2);
    - a rate it does not read (a compliant joint's link rate under motor-side encoders, a motor
      rate under link-side ones) rings in the gear's torsional mode and displaces the angle by
      dv / omega: tau = 1 / omega_1, omega_1 = min sqrt(K_min / B), the softest gear against its
      rotor with the link held, the slowest such mode (a size-32 gear at ratio 100 on the
      CHA-32A's rotor: sqrt(6.7e4 / 6.1) = 105 rad/s, 9.5 ms, weight 2^-6);
    - the motor angles: 1 (an angle error reaches the link through the gear's spring whole).

    docs/macro_actuation.md ("Cost") measures the plate's error against a tight reference.
    """
    comp = actuation.compliant_joints
    if not comp:
        return None
    if encoders not in ("motor", "link"):
        raise ActuationError(f"encoders must be 'motor' or 'link', got {encoders!r}")
    if not (math.isfinite(law_rate) and law_rate > 0):
        raise ActuationError(f"law_rate must be a positive rate [1/s], got {law_rate!r}")
    n = len(actuation.joints)
    omega = min(math.sqrt(min(actuation.joints[j].compliance.stiffness) / actuation.joints[j].motor.reflected_inertia)
                for j in comp)
    read = _time_weight(1.0 / law_rate)
    unread = _time_weight(1.0 / omega)
    link_rate = np.full(n, read)
    if encoders == "motor":
        link_rate[list(comp)] = unread
    motor_rate = np.full(len(comp), read if encoders == "motor" else unread)
    return np.concatenate([np.ones(n), link_rate, np.ones(len(comp)), motor_rate])


def sensed_state_port(scenario, plant):
    """The port the controller reads: the motor-side encoders' ``motor_state`` of an
    ActuatedPlant with compliant joints under ``sensors.encoders = "motor"``, else ``state``."""
    if isinstance(plant, ActuatedPlant) and len(plant.compliant_joints) and scenario.sensors.encoders == "motor":
        return plant.GetOutputPort("motor_state")
    return plant.GetOutputPort("state")


def add_motor_logger(builder, scenario, plant) -> dict:
    """{"motor_logger": a logger of ``motor_phi_state`` at the control period} for an
    ActuatedPlant (what motor-side encoders would read, beside the link-side log), else {}."""
    if not isinstance(plant, ActuatedPlant):
        return {}
    from pydrake.systems.primitives import LogVectorOutput

    logger = LogVectorOutput(plant.GetOutputPort("motor_phi_state"), builder, scenario.control.period)
    logger.set_name("log_motor")
    return {"motor_logger": logger}


MOTOR_LOG_FIELDS = ("theta", "thetadot", "compliant_joints")
"""A log's actuated-plant fields: theta, thetadot (the motor sides theta_m / N, phi's order, one
row per sample; phi on rigid joints) and compliant_joints (phi indices of the compliant ones)."""


def motor_log(built, context, n: int) -> dict:
    """The motor-side log fields (:data:`MOTOR_LOG_FIELDS`) of a finished run, ``n`` rows."""
    data = built.motor_logger.FindLog(context).data().T[:n]
    k = data.shape[1] // 2
    return {
        "theta": data[:, :k],
        "thetadot": data[:, k:],
        "compliant_joints": np.asarray(built.exact_plant.compliant_joints, dtype=int),
    }
