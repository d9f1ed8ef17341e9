"""The numerics of a generic mechanism on its query plant: closure, velocity map, dynamics.

:class:`DrakeSolvers` is the numerical half of
:class:`~mami_drake.mechanisms.generic.DrakeMechanism` (the paper's Eqs. 1-3 evaluated
with Drake's own kinematics and dynamics): Gauss-Newton on the loop closure r(q) = 0 over
the passive coordinates, the velocity map v = S phidot with its acceleration bias s, the
task terms (Eqs. 2-3) and the reduced dynamics I* = S^T M S, N = S^T (C v - tau_g + M s)
(Eq. 1). It holds no state between calls: every evaluation overwrites a :class:`Scratch`
whole. The index maps it reads (declared below) are set by the mechanism's constructor,
which also checks the model; the formulas are those of the generic module's docstring.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mami_drake.kernels.jit import CLOSURE_NO_CONVERGENCE, CLOSURE_SINGULAR, CLOSURE_STALLED, NON_FINITE, OK
from mami_drake.kernels.newton import python_newton
from mami_drake.mechanisms.base import ClosureError, ClosureSolution, TaskKinematics

__all__ = ["DrakeSolvers", "Scratch", "StepCache"]


@dataclass(frozen=True)
class StepCache:
    """The velocity map of a solved closure, kept in ``ModelStep.extra``.

    S (nv x n_phi), s (nv): v = S phidot, vdot = S phiddot + s; P = J_p^+ (n_p x 3K);
    J_E: the task rows (v_x, v_y, w_z) of the end effector's spatial velocity Jacobian.
    """

    S: np.ndarray
    s: np.ndarray
    P: np.ndarray
    J_E: np.ndarray
    scratch: Scratch | None = None
    """The scratch the step was computed in: the payload sensitivity and the velocity-product
    split of the same step reuse it, so a step never touches another Context's contexts."""


class Scratch:
    """A plant context and a state buffer (q, v), overwritten whole by each evaluation;
    ``unit`` is the same for the payload-sensitivity context (see ``_configure_unit_mass``)."""

    def __init__(self, context, n: int, unit: Scratch | None = None):
        self.context = context
        self.x = np.zeros(n)
        self.unit = unit

    def __deepcopy__(self, memo) -> Scratch:
        # Drake copies cache-entry values when it clones a Context; a clone is another scratch.
        unit = None if self.unit is None else self.unit.__deepcopy__(memo)
        return Scratch(self.context.Clone(), self.x.size, unit)



def _newton_residual(mech: DrakeSolvers, scr: Scratch, phi, q):
    """(max_k |r_k|, r, that size again): the size rides as the iterate's aux, so the caller
    gets the accepted iterate's without recomputing it."""
    r = mech._residual(scr, q)
    err = mech._max_loop_norm(r)
    return err, r, err


def _newton_direction(mech: DrakeSolvers, scr: Scratch, phi, q, r, _):
    """The Gauss-Newton step J_p^+ r on the active rows at the context's q (the residual
    evaluation left it there); (None, False) when J_p is singular."""
    J_p = mech._constraint_jacobian(scr)[mech._rows][:, mech._pas_v]
    try:
        return mech._passive_step(J_p, r[mech._rows]), True
    except np.linalg.LinAlgError:
        return None, False


def _newton_retract(mech: DrakeSolvers, scr: Scratch, q, t, step):
    """A copy of q with its passive coordinates moved by -t step."""
    q_new = q.copy()
    q_new[mech._pas_q] -= t * step
    return q_new


_NEWTON = python_newton(_newton_residual, _newton_direction, _newton_retract)
_FAILURE = {
    CLOSURE_NO_CONVERGENCE: "no convergence",
    CLOSURE_SINGULAR: "singular closure Jacobian",
    CLOSURE_STALLED: "residual stopped decreasing",
    NON_FINITE: "non-finite residual",
}


class DrakeSolvers:
    """Closure Newton, velocity map, task terms and reduced dynamics on a finalized plant.

    A base class: the mechanism's constructor sets the attributes below (and checks the
    model they come from) before any method is called.

    Attributes:
        plant: the finalized, continuous query plant.
        num_positions, num_velocities, n_macro, n_micro, n_phi: the sizes.
        tolerance, max_iterations: the closure's residual tolerance [m] and iteration cap.
        ball_constraints: the loops as written in the model (error messages name them).
        _loops: per loop (frame A, p_AP (3x1), frame B, p_BQ).
        _n_loops: the number of loops.
        _phi_q, _phi_v: phi's entries in q and v; _pas_q, _pas_v: the passive ones.
        _rows: the constraint rows that vary with q; _square: J_p on them is square.
        _ee, _world, _wrt: the end-effector frame, the world frame, JacobianWrtVariable.kV.
        _yaw0: the end effector's yaw at phi0 [rad]; _home_q: the home closure's q.
        _springs: per joint spring (q index, v index, stiffness, nominal); _damping: the
            joint damping per velocity (nv); has_joint_forces: any of them nonzero.
    """

    def _set_state(self, scr: Scratch, q, v=None) -> None:
        """Overwrites the whole state of the scratch context: positions q, velocities v (zero when None)."""
        x = scr.x
        x[: self.num_positions] = q
        if v is None:
            x[self.num_positions :] = 0.0
        else:
            x[self.num_positions :] = v
        self.plant.SetPositionsAndVelocities(scr.context, x)

    def _residual(self, scr: Scratch, q) -> np.ndarray:
        """r(q) (3K,), loop by loop, p_BP_k - p_BQ_k in B_k [m]; leaves the context at (q, 0).

        |r_k| = |p_W(P_k) - p_W(Q_k)|: the loop's opening, whatever frame it is written in.
        """
        self._set_state(scr, q)
        if not self._n_loops:
            return np.zeros(0)
        r = np.empty((self._n_loops, 3))
        ctx, calc = scr.context, self.plant.CalcPointsPositions
        for k, (frame_A, p_AP, frame_B, p_BQ) in enumerate(self._loops):
            r[k] = calc(ctx, frame_A, p_AP, frame_B)[:, 0] - p_BQ
        return r.ravel()

    def _loop_norms(self, r) -> np.ndarray:
        r3 = np.reshape(r, (self._n_loops, 3))
        return np.sqrt(np.add.reduce(r3 * r3, axis=1))

    def _max_loop_norm(self, r) -> float:
        """max_k |r_k| (NaN when r is not finite), with as few NumPy calls as it takes."""
        r3 = (r * r).reshape(self._n_loops, 3)
        return math.sqrt(float(r3.sum(axis=1).max()))

    def _constraint_jacobian(self, scr: Scratch) -> np.ndarray:
        """J = dr/dv (3K x nv) at the context's configuration: the Jacobians of the velocity of
        P_k measured in B_k, expressed in B_k."""
        J = np.empty((self._n_loops, 3, self.num_velocities))
        ctx, calc, wrt = scr.context, self.plant.CalcJacobianTranslationalVelocity, self._wrt
        for k, (frame_A, p_AP, frame_B, _) in enumerate(self._loops):
            J[k] = calc(ctx, wrt, frame_A, p_AP, frame_B, frame_B)
        return J.reshape(3 * self._n_loops, self.num_velocities)

    def _constraint_bias(self, scr: Scratch) -> np.ndarray:
        """Jdot v (3K) at the context's state: the bias of P_k's acceleration measured in B_k.

        On the closure (r = 0, rdot = 0) its vanishing with J vdot is the world condition
        d^2/dt^2 (p_W(P_k) - p_W(Q_k)) = 0: the frame's rotation terms multiply r and rdot.
        """
        b = np.empty((self._n_loops, 3))
        ctx, calc, wrt = scr.context, self.plant.CalcBiasTranslationalAcceleration, self._wrt
        for k, (frame_A, p_AP, frame_B, _) in enumerate(self._loops):
            b[k] = calc(ctx, wrt, frame_A, p_AP, frame_B, frame_B)[:, 0]
        return b.ravel()

    def _passive_inverse(self, J_p: np.ndarray) -> np.ndarray:
        """J_p^+ on the active rows: the inverse when square, else the pseudo-inverse (SVD).

        Raises:
            np.linalg.LinAlgError: J_p is singular (rank deficient).
        """
        if self._square:
            return np.linalg.inv(J_p)
        U, sv, Vt = np.linalg.svd(J_p, full_matrices=False)
        if not sv[-1] > 1e-12 * sv[0]:
            raise np.linalg.LinAlgError("singular closure Jacobian")
        return (Vt.T / sv) @ U.T

    def _passive_step(self, J_p: np.ndarray, r: np.ndarray) -> np.ndarray:
        """The Gauss-Newton step J_p^+ r on the active rows."""
        if self._square:
            return np.linalg.solve(J_p, r)
        return self._passive_inverse(J_p) @ r

    def _fail(self, phi, r, iterations: int, why: str):
        norms = self._loop_norms(r)
        k = int(np.nanargmax(norms)) if np.isfinite(norms).any() else 0
        ball = self.ball_constraints[k]
        raise ClosureError(
            f"loop {k + 1} (drake:ball_constraint {ball.body_A} -> {ball.body_B}) cannot close at "
            f"phi={np.array2string(np.asarray(phi), precision=4)}: residual {norms[k]:.3g} m after "
            f"{iterations} Newton iterations ({why})",
            loop=k + 1,
            residual=float(norms[k]),
            phi=np.array(phi, dtype=float),
        )

    def _start(self, phi, hint) -> np.ndarray:
        """The Newton start q (phi inserted): from a ClosureSolution, a q, a passive y, or home."""
        if hint is None:
            q = self._home_q.copy()
        elif isinstance(hint, ClosureSolution):
            q = np.array(hint.q, dtype=float)
        else:
            g = np.asarray(hint, dtype=float)
            if g.shape == (self.num_positions,):
                q = g.copy()
            elif g.shape == (self._pas_q.size,):
                q = self._home_q.copy()
                q[self._pas_q] = g
            else:
                raise ValueError(
                    f"hint must be a ClosureSolution, a ({self.num_positions},) q or a ({self._pas_q.size},) "
                    f"passive y; got shape {g.shape}"
                )
        if q.shape != (self.num_positions,) or not np.isfinite(q).all():
            raise ValueError(f"the closure hint must be a finite ({self.num_positions},) q, got {q}")
        q[self._phi_q] = phi
        return q

    def _closure(self, scr: Scratch, phi, q) -> ClosureSolution:
        """Gauss-Newton on r(q) = 0 over the passive coordinates from q (phi already in it):
        the damped Newton iteration of :mod:`mami_drake.kernels.newton` (the one text the
        parallel kinematics and the compiled kernel run too).

        Backtracking keeps Newton from jumping to another assembly mode; no iteration is
        made when q already meets the tolerance. Leaves the context at (q, 0). The pose of
        the returned solution is left empty (the callers fill it in).
        """
        it = 0
        residual = 0.0
        if self._n_loops:
            status, q, r, err, it = _NEWTON(self, scr, phi, q, self.tolerance, self.max_iterations)
            if status != OK:
                self._fail(phi, r, it, _FAILURE[status])
            residual = err
        else:
            self._set_state(scr, q)
        return ClosureSolution(
            np.array(phi, dtype=float), q[self._pas_q].copy(), q, residual, it, np.zeros(0)
        )

    def _velocity_map(self, scr: Scratch, q):
        """(S, P, J_E, J) at the context's configuration q (after :meth:`_closure`).

        S: v = S phidot (actuated rows the identity, passive rows -J_p^+ J_a); P = J_p^+ on
        the active rows; J_E: the task rows (v_x, v_y, w_z) of the end effector's spatial
        velocity Jacobian; J: the constraint Jacobian (3K x nv).
        """
        nv = self.num_velocities
        S = np.zeros((nv, self.n_phi))
        S[self._phi_v, np.arange(self.n_phi)] = 1.0
        J = self._constraint_jacobian(scr) if self._n_loops else np.zeros((0, nv))
        if self._pas_v.size:
            J_rows = J[self._rows]
            try:
                P = self._passive_inverse(J_rows[:, self._pas_v])
            except np.linalg.LinAlgError:
                self._fail(q[self._phi_q], self._residual(scr, q), 0, "singular closure Jacobian")
            S[self._pas_v] = -(P @ J_rows[:, self._phi_v])
        else:
            P = np.zeros((0, self._rows.size))
        J_E = self.plant.CalcJacobianSpatialVelocity(
            scr.context, self._wrt, self._ee, np.zeros(3), self._world, self._world
        )[[3, 4, 2]]
        return S, P, J_E, J

    def _acceleration_terms(self, scr: Scratch, S, P, J_E, phidot):
        """(v, s, Gdot phidot) at the context's q with v = S phidot (sets the velocities).

        s_p = -J_p^+ (Jdot v) so that J vdot + Jdot v = 0 with vdot = S phiddot + s; the
        task acceleration is J_E vdot + Jdot_E v, so Gdot phidot = J_E s + Jdot_E v (Eq. 3).
        """
        v = S @ phidot
        self.plant.SetVelocities(scr.context, v)
        s = np.zeros(self.num_velocities)
        if self._pas_v.size:
            s[self._pas_v] = -(P @ self._constraint_bias(scr)[self._rows])
        a_E = self.plant.CalcBiasSpatialAcceleration(
            scr.context, self._wrt, self._ee, np.zeros(3), self._world, self._world
        ).get_coeffs()[[3, 4, 2]]
        return v, s, J_E @ s + a_E

    def _pose(self, scr: Scratch) -> np.ndarray:
        """u = (x, y, theta) of the end effector at the context's configuration (theta from its home yaw)."""
        X = self._ee.CalcPoseInWorld(scr.context)
        R = X.rotation().matrix()
        theta = math.remainder(math.atan2(R[1, 0], R[0, 0]) - self._yaw0, 2 * math.pi)
        p = X.translation()
        return np.array([p[0], p[1], theta])

    def _solved(self, scr: Scratch, phi, q_start) -> ClosureSolution:
        """The closure with its pose filled in; context left at (q, 0)."""
        sol = self._closure(scr, phi, q_start)
        return ClosureSolution(sol.phi, sol.y, sol.q, sol.residual, sol.iterations, self._pose(scr))

    def _task(self, scr: Scratch, phi, phidot, q_start):
        """Closure, task kinematics (Eqs. 2-3) and the velocity map; context left at (q, v)."""
        sol = self._solved(scr, phi, q_start)
        S, P, J_E, _ = self._velocity_map(scr, sol.q)
        v, s, Gdot_phidot = self._acceleration_terms(scr, S, P, J_E, phidot)
        G = J_E @ S
        tk = TaskKinematics(sol, sol.pose, G, G @ phidot, Gdot_phidot, self.n_macro)
        return tk, StepCache(S, s, P, J_E, scr), v

    def _dynamics(self, scr: Scratch, S, s):
        """(S^T M S symmetrized, S^T (C v - tau_g + M s)) at the state of the context (Eq. 1)."""
        plant, ctx = self.plant, scr.context
        M = plant.CalcMassMatrix(ctx)
        Cv = plant.CalcBiasTerm(ctx) - plant.CalcGravityGeneralizedForces(ctx)
        inertia = S.T @ (M @ S)
        return 0.5 * (inertia + inertia.T), S.T @ (Cv + M @ s)

    def _joint_forces(self, q, v) -> np.ndarray:
        """tau_k (nv): the joint springs' and dampers' generalized force at (q, v),
        -k (q_j - q_j0) on each spring's coordinate and -d v on every damped velocity."""
        tau = -(self._damping * v)
        for iq, iv, stiffness, nominal in self._springs:
            tau[iv] -= stiffness * (q[iq] - nominal)
        return tau
