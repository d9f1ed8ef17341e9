"""Closure kinematics of the parallel MAMI manipulator (paper Eqs. 2-3, 13-14, 33-41).

Unknowns of the loop closure, for the 6 actuated angles phi = (phi_l, phi_s):
y = (q_e1, q_e2, q_e3, x, y, theta), the three passive elbows and the plate pose.
Leg k's residual is the vector from plate vertex k to the tip of leg k's small link,

    r_k(y, phi) = p_W_tip_k(phi_l,k, q_e,k, phi_s,k) - (p_W_c + R(theta) p_P_vertex_k),

six equations in six unknowns, solved by Newton's method. The geometry (base points,
link lengths, home angles, plate vertices) is read back from the loaded plant at its
zero configuration, which the SDF defines as the assembled home pose, so the SDF is
the only place the mechanism is described.

Differentiating r = 0 once and twice gives, with D = -(dr/dy)^-1 dr/dphi,

    ydot = D phidot,                 G = [G_l G_s] = D[3:6]                 (Eq. 2)
    yddot = D phiddot + b,           b = -(dr/dy)^-1 c(phidot, ydot)        (Eq. 3)

where c is r's acceleration at zero angular accelerations (centripetal terms), so
Gdot phidot = b[3:6]. The virtual end effector u_hat = f(phi_l, phi_s0) (Eq. 13) is the
same closure with phi_s held at phi_s0, and its Jacobian is G_hat_l (Eqs. 14, 40-41).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mami_drake.kernels import compiled as K
from mami_drake.kernels.jit import CLOSURE_NO_CONVERGENCE, CLOSURE_SINGULAR, CLOSURE_STALLED, NON_FINITE, OK
from mami_drake.kernels.newton import python_newton
from mami_drake.mechanisms.base import ClosureError, ClosureSolution
from mami_drake.mechanisms.base import TaskKinematics as BaseTaskKinematics
from mami_drake.mechanisms.base import as_vector as _as_vector
from mami_drake.mechanisms.parallel.sdf import NUM_LEGS, MamiPlant, ModelError

__all__ = [
    "ClosureError",
    "ClosureSolution",
    "MamiKinematics",
    "TaskKinematics",
]

@dataclass(frozen=True)
class TaskKinematics(BaseTaskKinematics):
    """:class:`~mami_drake.mechanisms.base.TaskKinematics` of a parallel closure, with the
    closure's own derivatives (what the velocity map S, s is made of).

    Attributes:
        D: 6x6 derivative of y (elbows, plate pose) w.r.t. phi; b: y's acceleration bias (6).
    """

    D: np.ndarray
    b: np.ndarray


def _max_abs(r) -> float:
    """max_i |r_i| of a list of floats, NaN when any r_i is NaN (as ``np.max(np.abs(r))``)."""
    m = max(map(abs, r))
    if m != m or any(map(math.isnan, r)):
        return math.nan
    return m


def _residual(kin, _, phi, y):
    """newton.RESIDUAL on Python lists (what the loops' few floats are fastest as)."""
    r, parts = kin._terms(phi, y)
    return _max_abs(r), r, parts


def _direction(kin, _, phi, y, r, parts):
    try:
        return kin._newton_step(parts, r), True
    except np.linalg.LinAlgError:
        return None, False


def _retract(kin, _, y, t, step):
    return [yi - t * float(si) for yi, si in zip(y, step, strict=True)]


_NEWTON = python_newton(_residual, _direction, _retract)
"""The closure's damped Newton iteration (kernels.newton, the compiled kernel's text)."""
_FAILURES = {CLOSURE_NO_CONVERGENCE: "no convergence", CLOSURE_SINGULAR: "singular closure Jacobian",
             CLOSURE_STALLED: "residual stopped decreasing"}


class MamiKinematics:
    """Closure kinematics, read from a loaded :class:`MamiPlant`.

    The geometry is extracted once from the plant's default (home) context; after
    construction no Drake call is made. Each Newton iteration makes two compiled calls (the
    residual and the structured step, the kernel's own text), and a solved closure's Jacobians
    a handful of NumPy calls (``benchmarks/bench_model_step.py`` times it).
    """

    def __init__(self, mami: MamiPlant, *, tolerance: float = 1e-13, max_iterations: int = 50):
        self.mami = mami
        self.tolerance = tolerance
        self.max_iterations = max_iterations
        plant = mami.plant
        ctx = plant.CreateDefaultContext()
        world = plant.world_frame()

        def p_W(frame, p=(0.0, 0.0, 0.0)):
            return plant.CalcPointsPositions(ctx, frame, np.array(p), world)[:2, 0]

        self.base = np.array([p_W(j.frame_on_parent()) for j in mami.large_joints])
        elbow = np.array([p_W(j.frame_on_parent()) for j in mami.elbow_joints])
        small = np.array([p_W(j.frame_on_parent()) for j in mami.small_joints])
        tip = np.array([p_W(f) for f in mami.tip_frames])
        self.lengths = np.stack(
            [
                np.linalg.norm(elbow - self.base, axis=1),
                np.linalg.norm(small - elbow, axis=1),
                np.linalg.norm(tip - small, axis=1),
            ],
            axis=1,
        )  # (3 legs, 3 links): proximal, distal, small
        vertex_joint_W = p_W(mami.vertex_joint.frame_on_child())
        if np.linalg.norm(vertex_joint_W - tip[0]) > 1e-9:
            raise ModelError(
                f"{mami.model_path}: joint '{mami.vertex_joint.name()}' must sit at frame "
                f"'{mami.tip_frames[0].name()}' (it is {np.linalg.norm(vertex_joint_W - tip[0]):.3g} m away)"
            )
        d = np.stack([elbow - self.base, small - elbow, tip - small], axis=1)
        self.home_angles = np.arctan2(d[..., 1], d[..., 0])  # (3, 3) absolute at home
        X_WP = plant.EvalBodyPoseInWorld(ctx, mami.plate)
        self.plate_home_yaw = math.atan2(X_WP.rotation().matrix()[1, 0], X_WP.rotation().matrix()[0, 0])
        # Plate vertices in a frame at the plate origin with the plate's home yaw removed
        # (so theta = 0 is the home orientation in world).
        R0 = X_WP.rotation().matrix()[:2, :2]
        self.vertices_P = np.array(
            [R0 @ f.GetFixedPoseInBodyFrame().translation()[:2] for f in mami.vertex_frames]
        )
        self.home_pose = np.array([X_WP.translation()[0], X_WP.translation()[1], 0.0])
        self.phi0 = np.zeros(2 * NUM_LEGS)
        """Nominal configuration (phi_l0, phi_s0): the home pose, all joint angles zero."""
        self.y_home = np.concatenate([np.zeros(NUM_LEGS), self.home_pose])
        self._y_home_list = self.y_home.tolist()
        self._q_index_l = np.array([j.position_start() for j in mami.large_joints])
        self._q_index_s = np.array([j.position_start() for j in mami.small_joints])
        self._q_index_e = np.array([j.position_start() for j in mami.elbow_joints])
        self._q_index_v = mami.vertex_joint.position_start()
        self._v_index_l = np.array([j.velocity_start() for j in mami.large_joints])
        self._v_index_s = np.array([j.velocity_start() for j in mami.small_joints])
        self._v_index_e = np.array([j.velocity_start() for j in mami.elbow_joints])
        self._v_index_v = mami.vertex_joint.velocity_start()
        self.num_positions = plant.num_positions()
        self.num_velocities = plant.num_velocities()
        # The geometry per leg (bx, by, L1, L2, L3, h1, h2, h3, vx, vy), and as the 3 x 10
        # array the closure's compiled text reads.
        self._geometry = tuple(
            (*map(float, self.base[k]), *map(float, self.lengths[k]), *map(float, self.home_angles[k]),
             *map(float, self.vertices_P[k]))
            for k in range(NUM_LEGS)
        )
        self._geometry_array = np.array(self._geometry)
        self._q_slots = (
            tuple(int(i) for i in self._q_index_l),
            tuple(int(i) for i in self._q_index_s),
            tuple(int(i) for i in self._q_index_e),
            int(self._q_index_v),
        )
        # v = S phidot, vdot = S phiddot + s: S = P D + S_0 and s = P b, where P copies
        # D's elbow rows and forms the vertex row D[5] - D[0], and S_0 holds the identity
        # rows of the actuated joints and the vertex joint's -1 entries
        # (q_v = theta - q_l1 - q_e1 - q_s1; see generalized_velocity_map).
        n_phi = 2 * NUM_LEGS
        self._velocity_P = np.zeros((self.num_velocities, n_phi))
        self._velocity_P[self._v_index_e, np.arange(NUM_LEGS)] = 1.0
        self._velocity_P[self._v_index_v, 5] = 1.0
        self._velocity_P[self._v_index_v, 0] = -1.0
        self._velocity_S0 = np.zeros((self.num_velocities, n_phi))
        self._velocity_S0[self._v_index_l, np.arange(NUM_LEGS)] = 1.0
        self._velocity_S0[self._v_index_s, NUM_LEGS + np.arange(NUM_LEGS)] = 1.0
        self._velocity_S0[self._v_index_v, 0] = -1.0
        self._velocity_S0[self._v_index_v, NUM_LEGS] = -1.0
        r0 = self._residual_parts(self.phi0, self.y_home)[0]
        if np.max(np.abs(r0)) > 1e-9:
            k = int(np.argmax(np.linalg.norm(r0.reshape(3, 2), axis=1)))
            raise ClosureError(
                f"{mami.model_path}: the zero configuration is not assembled: loop of leg "
                f"{k + 1} is open by {np.linalg.norm(r0.reshape(3, 2)[k]):.3g} m",
                loop=k + 1,
                residual=float(np.linalg.norm(r0.reshape(3, 2)[k])),
                phi=self.phi0,
            )

    # ----------------------------------------------------------------- internals
    #
    # The closure's residual, Jacobian and structured Newton step are the compiled kernel's
    # (kernels/compiled.py, ``closure_terms``, ``closure_jacobian``, ``closure_newton_step``):
    # one text, called here from the Python Newton iteration (kernels/newton.py) with its
    # arrays. What stays here is the reference for the rest: the task Jacobians by NumPy's
    # inverse (the kernel factors by its own LU), checked against the kernel in tests.

    def _terms(self, phi, y):
        """The residual r(y, phi) and the link vectors it is made of.

        With alpha_k = (h_k1 + q_l,k, h_k2 + q_l,k + q_e,k, h_k3 + q_l,k + q_e,k + q_s,k)
        the absolute angles of leg k's proximal, distal and small links (h: home angles),

            r_k = b_k + sum_i L_ki e(alpha_ki) - (p_c + R(theta) v_k),   e(a) = (cos a, sin a).

        Args:
            phi, y: sequences of 6 floats.

        Returns:
            (r, parts): r (6,), the residuals, leg by leg (x, y) [m]; parts (3 x 8), per leg
            (L1 cos a1, L1 sin a1, L2 cos a2, L2 sin a2, L3 cos a3, L3 sin a3, (R v_k)_x,
            (R v_k)_y), what :meth:`_jacobian`, :meth:`_newton_step` and the bias term need.
            A non-finite iterate gives NaN (Newton then backs off).
        """
        return K.closure_terms(self._geometry_array, np.asarray(phi, dtype=float), np.asarray(y, dtype=float))

    def _residual_parts(self, phi, y):
        """Residual r (6,) and the per-leg parts of :meth:`_terms`."""
        return self._terms(phi, y)

    @staticmethod
    def _jacobian(parts) -> np.ndarray:
        """[dr/dy | dr/dphi] (6x12) from the parts of :meth:`_terms`.

        The planar derivative of L e(alpha) w.r.t. alpha is L e(alpha)^perp = L (-sin, cos);
        so, for leg k (rows 2k, 2k+1), with d_s, d_e, d_l the sums of L e^perp over the
        small link, the distal and small links, and all three links,

            dr_k/dq_e,k = d_e,  dr_k/dp_c = -I,  dr_k/dtheta = -(R v_k)^perp,
            dr_k/dphi_l,k = d_l,  dr_k/dphi_s,k = d_s.
        """
        return K.closure_jacobian(parts)

    @staticmethod
    def _newton_step(parts, r):
        """dy = (dr/dy)^-1 r, using the structure of dr/dy.

        Leg k's two rows read d_e,k dq_e,k - dp_c + p_k dtheta = r_k, with d_e,k as in
        :meth:`_jacobian` and p_k = -(R v_k)^perp. Dotting them with n_k = d_e,k^perp
        eliminates the elbow, leaving three equations in (dp_c, dtheta),

            -n_k . dp_c + (n_k . p_k) dtheta = n_k . r_k,       k = 1..3,

        solved by Cramer's rule; then dq_e,k = d_e,k . (r_k + dp_c - p_k dtheta) / |d_e,k|^2.

        Raises:
            np.linalg.LinAlgError: dr/dy is singular.
        """
        step, ok = K.closure_newton_step(parts, r)
        if not ok:
            raise np.linalg.LinAlgError("singular closure Jacobian")
        return step

    def _jacobians(self, parts):
        """dr/dy (6x6) and dr/dphi (6x6) as arrays."""
        J = self._jacobian(parts)
        return J[:, :6], J[:, 6:]

    def _fail(self, phi, r, iterations, why):
        norms = np.linalg.norm(np.reshape(r, (NUM_LEGS, 2)), axis=1)
        k = int(np.argmax(norms))
        raise ClosureError(
            f"loop of leg {k + 1} cannot close at phi={np.array2string(np.asarray(phi), precision=4)}: "
            f"residual {norms[k]:.3g} m after {iterations} Newton iterations ({why})",
            loop=k + 1,
            residual=float(norms[k]),
            phi=np.array(phi, dtype=float),
        )

    def _solve(self, phi, y0):
        """Newton's method on r(y, phi) = 0 from y0 (the home pose when None).

        No iteration is made when y0 already meets the tolerance (a warm start at a
        converged solution). Each step is damped by backtracking, which keeps Newton
        from jumping to another assembly mode.

        Args:
            phi: (6,) array of actuated angles.
            y0: None or a sequence of 6 floats.

        Returns:
            (y, r, parts, iterations), y and r lists of 6 floats, parts as in :meth:`_terms`.

        Raises:
            ValueError: y0 is not finite.
            ClosureError: no convergence, a singular Jacobian, or a stalled residual.
        """
        phi_f = phi.tolist()
        if y0 is None:
            y = self._y_home_list
        elif isinstance(y0, np.ndarray):
            y = y0.tolist()
        else:
            y = [float(v) for v in y0]
        status, y, r, parts, it = _NEWTON(self, None, phi_f, y, self.tolerance, self.max_iterations)
        if status == NON_FINITE:  # phi is validated by the callers, so the guess is not finite.
            raise ValueError(f"the closure guess must be finite, got y = {np.array(y)}")
        if status != OK:
            self._fail(phi, r, it, _FAILURES[status])
        return y, r, parts, it

    def _q_from(self, phi, y):
        """The plant's q (10,) from phi and y (sequences of 6 floats)."""
        q = [0.0] * self.num_positions
        (l1, l2, l3), (s1, s2, s3), (e1, e2, e3), v = self._q_slots
        q[l1], q[l2], q[l3] = phi[0], phi[1], phi[2]
        q[s1], q[s2], q[s3] = phi[3], phi[4], phi[5]
        q[e1], q[e2], q[e3] = y[0], y[1], y[2]
        # Plate yaw = home yaw + q_l1 + q_e1 + q_s1 + q_v1 (all axes are +z).
        q[v] = y[5] - (phi[0] + y[0] + phi[NUM_LEGS])
        return np.array(q)

    def _task_from_solution(self, phi, phidot, closure) -> TaskKinematics:
        """Task kinematics (Eqs. 2-3) at a solved closure ``closure = _solve(phi, .)``.

        D = -(dr/dy)^-1 dr/dphi, ydot = D phidot and b = -(dr/dy)^-1 c(phidot, ydot), where
        c = -sum_i w_i^2 L_i e(alpha_i) + thetadot^2 R v_k is r_k's acceleration at zero
        angular accelerations (w_1 = phidot_l,k, w_2 = w_1 + qdot_e,k, w_3 = w_2 + phidot_s,k,
        the absolute rates of leg k's links).

        Args:
            phi, phidot: (6,) arrays.
        """
        y, r, parts, it = closure
        J = self._jacobian(parts)
        try:
            # One inverse serves D and b: at 6x6, np.linalg.solve costs as much as inv
            # (its overhead is per call), and inv + two products is cheaper than two solves.
            J_y_inv = np.linalg.inv(J[:, :6])
        except np.linalg.LinAlgError:
            self._fail(phi, r, it, "singular closure Jacobian")
        D = -(J_y_inv @ J[:, 6:])
        ydot = D @ phidot
        yd = ydot.tolist()
        pd = phidot.tolist()
        thetadot2 = yd[5] * yd[5]
        c = []
        for k, (c1, s1, c2, s2, c3, s3, Rvx, Rvy) in enumerate(parts):
            w1 = pd[k]
            w2 = w1 + yd[k]
            w3 = w2 + pd[NUM_LEGS + k]
            w1, w2, w3 = w1 * w1, w2 * w2, w3 * w3
            c.append(-(w1 * c1 + w2 * c2 + w3 * c3) + thetadot2 * Rvx)
            c.append(-(w1 * s1 + w2 * s2 + w3 * s3) + thetadot2 * Rvy)
        b = -(J_y_inv @ c)
        y_arr = np.array(y)
        sol = ClosureSolution(phi, y_arr, self._q_from(phi.tolist(), y), _max_abs(r), it, y_arr[3:6])
        return TaskKinematics(sol, y_arr[3:6].copy(), D[3:6].copy(), ydot[3:6], b[3:6], NUM_LEGS, D, b)

    def _task(self, phi, phidot, y0) -> TaskKinematics:
        return self._task_from_solution(phi, phidot, self._solve(phi, y0))

    def _virtual_task(self, phi_v, phidot_v, y0) -> TaskKinematics:
        """:meth:`_task` at (phi_l, phi_s0) with phidot_s = 0, small-joint columns of G zeroed."""
        tk = self._task(phi_v, phidot_v, y0)
        G = tk.G.copy()
        G[:, NUM_LEGS:] = 0.0
        return TaskKinematics(tk.solution, tk.u, G, tk.u_dot, tk.Gdot_phidot, NUM_LEGS, tk.D, tk.b)

    # ----------------------------------------------------------------- public API
    def solve_closure(self, phi, guess=None) -> ClosureSolution:
        """The full configuration at the actuated angles phi (Newton, warm-startable).

        Args:
            phi: (6,) actuated angles (phi_l1..3, phi_s1..3) [rad].
            guess: a previous :class:`ClosureSolution`, a (6,) y or a (10,) plant q to
                start from; the home pose when None.

        Raises:
            ValueError: phi has the wrong shape or is not finite, or the guess is not finite.
            ClosureError: no assembled configuration is reachable from the guess; the
                message names the leg with the largest residual and its size.
        """
        phi = _as_vector("phi", phi, 2 * NUM_LEGS)
        y, r, _, it = self._solve(phi, self._guess(guess))
        y_arr = np.array(y)
        return ClosureSolution(phi, y_arr, self._q_from(phi.tolist(), y), _max_abs(r), it, y_arr[3:6])

    def _guess(self, guess):
        """The Newton start y0 (a (6,) array or list of floats), or None for the home pose."""
        if guess is None:
            return None
        if isinstance(guess, ClosureSolution):
            return guess.y
        g = np.asarray(guess, dtype=float)
        if g.shape == (6,):
            return g
        if g.shape == (self.num_positions,):
            return self._y_list_from_positions(g.tolist())
        raise ValueError(f"guess must be a ClosureSolution, a (6,) y or a (10,) q; got shape {g.shape}")

    def _y_list_from_positions(self, q):
        """:meth:`y_from_positions` on a list of 10 floats, returning a list of 6."""
        (l1, _, _), (s1, _, _), (e1, e2, e3), iv = self._q_slots
        bx, by, L1, L2, L3, h1, h2, h3, vx, vy = self._geometry[0]
        ql, qe, qs = q[l1], q[e1], q[s1]
        a1 = h1 + ql
        a2 = h2 + (ql + qe)
        a3 = h3 + (ql + qe + qs)
        cos, sin = math.cos, math.sin
        tip_x = bx + (L1 * cos(a1) + L2 * cos(a2) + L3 * cos(a3))
        tip_y = by + (L1 * sin(a1) + L2 * sin(a2) + L3 * sin(a3))
        theta = ql + qe + qs + q[iv]
        ct, st = cos(theta), sin(theta)
        return [qe, q[e2], q[e3], tip_x - (ct * vx - st * vy), tip_y - (st * vx + ct * vy), theta]

    def y_from_positions(self, q) -> np.ndarray:
        """Elbows and plate pose of a plant configuration q (by leg 1's chain)."""
        return np.array(self._y_list_from_positions(np.asarray(q, dtype=float).tolist()))

    def phi_indices(self) -> tuple[np.ndarray, np.ndarray]:
        """(phi's entries in q, phidot's entries in v), phi = (phi_l, phi_s)."""
        return (np.concatenate([self._q_index_l, self._q_index_s]),
                np.concatenate([self._v_index_l, self._v_index_s]))

    def kernel_layout(self) -> dict:
        """What the compiled closure reads: the legs' geometry (per leg bx, by, L1, L2, L3, h1,
        h2, h3, vx, vy), the q slots (large, small, elbow joints, the vertex joint) and the v
        slots (the same order)."""
        (l1, l2, l3), (s1, s2, s3), (e1, e2, e3), v = self._q_slots
        return {
            "geometry": self._geometry_array.copy(),
            "q_slots": np.array([l1, l2, l3, s1, s2, s3, e1, e2, e3, v], dtype=np.int64),
            "v_slots": np.array([*self._v_index_l, *self._v_index_s, *self._v_index_e, self._v_index_v],
                                dtype=np.int64),
        }

    def phi_from_positions(self, q) -> np.ndarray:
        """The actuated angles phi = (phi_l, phi_s) in a plant configuration q."""
        q = np.asarray(q, dtype=float)
        return np.concatenate([q[self._q_index_l], q[self._q_index_s]])

    def phidot_from_velocities(self, v) -> np.ndarray:
        v = np.asarray(v, dtype=float)
        return np.concatenate([v[self._v_index_l], v[self._v_index_s]])

    def residual(self, phi, y) -> np.ndarray:
        """The loop-closure residual r(y, phi) (6,), leg by leg (x, y) [m]."""
        return self._residual_parts(_as_vector("phi", phi, 6), _as_vector("y", y, 6))[0]

    def end_effector_pose(self, phi, guess=None) -> np.ndarray:
        """u = f(phi) = (x, y, theta) of the plate."""
        return self.solve_closure(phi, guess).pose.copy()

    def virtual_phi(self, phi) -> np.ndarray:
        """(phi_l, phi_s0): the large joints as given, the small joints at nominal."""
        phi = _as_vector("phi", phi, 2 * NUM_LEGS)
        return np.concatenate([phi[:NUM_LEGS], self.phi0[NUM_LEGS:]])

    def virtual_end_effector_pose(self, phi, guess=None) -> np.ndarray:
        """u_hat = f(phi_l, phi_s0) (Eq. 13)."""
        return self.solve_closure(self.virtual_phi(phi), guess).pose.copy()

    def task_kinematics(self, phi, phidot, guess=None) -> TaskKinematics:
        """u, G = [G_l G_s], u_dot and Gdot phidot at (phi, phidot) (Eqs. 2-3)."""
        phi = _as_vector("phi", phi, 2 * NUM_LEGS)
        phidot = _as_vector("phidot", phidot, 2 * NUM_LEGS)
        return self._task(phi, phidot, self._guess(guess))

    def virtual_task_kinematics(self, phi, phidot, guess=None) -> TaskKinematics:
        """u_hat, G_hat = [G_hat_l 0], u_hat_dot, and G_hat_dot phidot (Eqs. 13-14, 40-41).

        The closure is evaluated at (phi_l, phi_s0) with phidot_s treated as zero; the
        returned G has its small-joint columns zeroed, as in Eq. 40.
        """
        phi = self.virtual_phi(phi)
        phidot = _as_vector("phidot", phidot, 2 * NUM_LEGS).copy()
        phidot[NUM_LEGS:] = 0.0
        return self._virtual_task(phi, phidot, self._guess(guess))

    def task_jacobians(self, phi, guess=None) -> tuple[np.ndarray, np.ndarray]:
        """(G_l, G_s) of Eq. 2 at phi."""
        tk = self.task_kinematics(phi, np.zeros(6), guess)
        return tk.G_l.copy(), tk.G_s.copy()

    def velocity_product(self, phi, phidot, guess=None) -> np.ndarray:
        """Gdot phidot of Eq. 3 (the Hessian terms) at (phi, phidot)."""
        return self.task_kinematics(phi, phidot, guess).Gdot_phidot

    def generalized_velocity_map(self, tk: TaskKinematics) -> tuple[np.ndarray, np.ndarray]:
        """S (10x6) and s (10) with v = S phidot and vdot = S phiddot + s on the closure.

        S spans the null space of the loop-closure Jacobian (v satisfies J_c v = 0).
        The actuated rows are the identity; the elbow rows are D's (qdot_e = D[0:3] phidot);
        the vertex joint's row follows from q_v = theta - (q_l1 + q_e1 + q_s1):
        S_v = D[5] - D[0] - e_l1 - e_s1 and s_v = b[5] - b[0]. Computed as S = P D + S_0,
        s = P b with the constant 0/+-1 matrices P, S_0 built at construction (the products
        with 0 and +-1 are exact, so this is the row copy it describes, in two NumPy calls).
        """
        P = self._velocity_P
        return P @ tk.D + self._velocity_S0, P @ tk.b
