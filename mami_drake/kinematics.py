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

from .model import NUM_LEGS, MamiPlant, ModelError

__all__ = [
    "ClosureError",
    "ClosureSolution",
    "MamiKinematics",
    "TaskKinematics",
]

_ROT90 = np.array([[0.0, -1.0], [1.0, 0.0]])


class ClosureError(RuntimeError):
    """A loop cannot close at the requested actuated angles.

    Attributes:
        leg: 1-based number of the leg whose residual is largest.
        residual: that leg's residual norm [m].
        phi: the actuated angles asked for.
    """

    def __init__(self, message: str, *, leg: int, residual: float, phi: np.ndarray):
        super().__init__(message)
        self.leg = leg
        self.residual = residual
        self.phi = phi


@dataclass(frozen=True)
class ClosureSolution:
    """The assembled configuration at phi.

    Attributes:
        phi: actuated angles (phi_l, phi_s) [rad].
        y: passive elbows q_e1..3 [rad] and plate pose (x [m], y [m], theta [rad]).
        q: all 10 plant joint coordinates, in the plant's order.
        residual: max |r_k| over the legs after the solve [m].
        iterations: Newton iterations used.
    """

    phi: np.ndarray
    y: np.ndarray
    q: np.ndarray
    residual: float
    iterations: int

    @property
    def pose(self) -> np.ndarray:
        """Plate pose u = f(phi) = (x, y, theta)."""
        return self.y[3:6]


@dataclass(frozen=True)
class TaskKinematics:
    """Task-space kinematics at (phi, phidot) for one closure (actual or virtual).

    Attributes:
        solution: the closure solution.
        u: plate pose (x, y, theta).
        G: 3x6 task Jacobian [G_l G_s] (Eq. 2); for the virtual closure the small-joint
           columns are those of the closure with phi_s fixed, and only G_l is used.
        u_dot: G phidot.
        Gdot_phidot: velocity-product term of Eq. 3 (phidot^T (x) {H} (x) phidot).
        D: 6x6 derivative of y w.r.t. phi; b: y's acceleration bias (6).
    """

    solution: ClosureSolution
    u: np.ndarray
    G: np.ndarray
    u_dot: np.ndarray
    Gdot_phidot: np.ndarray
    D: np.ndarray
    b: np.ndarray

    @property
    def G_l(self) -> np.ndarray:
        return self.G[:, :NUM_LEGS]

    @property
    def G_s(self) -> np.ndarray:
        return self.G[:, NUM_LEGS:]


def _as_vector(name: str, value, n: int) -> np.ndarray:
    arr = np.asarray(value, dtype=float)
    if arr.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} must be finite, got {arr}")
    return arr


class MamiKinematics:
    """Closure kinematics, read from a loaded :class:`MamiPlant`.

    The geometry is extracted once from the plant's default (home) context; after
    construction no Drake call is made, so the per-step cost is a few small NumPy
    operations.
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
        r0 = self._residual_parts(self.phi0, self.y_home)[0]
        if np.max(np.abs(r0)) > 1e-9:
            k = int(np.argmax(np.linalg.norm(r0.reshape(3, 2), axis=1)))
            raise ClosureError(
                f"{mami.model_path}: the zero configuration is not assembled: loop of leg "
                f"{k + 1} is open by {np.linalg.norm(r0.reshape(3, 2)[k]):.3g} m",
                leg=k + 1,
                residual=float(np.linalg.norm(r0.reshape(3, 2)[k])),
                phi=self.phi0,
            )

    # ----------------------------------------------------------------- internals
    def _angles(self, phi, y):
        """Absolute angles (3 legs x 3 links) of proximal, distal and small links."""
        q_l = phi[:NUM_LEGS]
        q_s = phi[NUM_LEGS:]
        q_e = y[:NUM_LEGS]
        a = self.home_angles
        alpha = np.empty((NUM_LEGS, 3))
        alpha[:, 0] = a[:, 0] + q_l
        alpha[:, 1] = a[:, 1] + q_l + q_e
        alpha[:, 2] = a[:, 2] + q_l + q_e + q_s
        return alpha

    def _residual_parts(self, phi, y):
        """Residual r (6), the link unit vectors, and the plate vertex offsets R v."""
        alpha = self._angles(phi, y)
        c, s = np.cos(alpha), np.sin(alpha)
        Lc = self.lengths * c
        Ls = self.lengths * s
        tip = self.base + np.stack([Lc.sum(axis=1), Ls.sum(axis=1)], axis=1)
        ct, st = math.cos(y[5]), math.sin(y[5])
        v = self.vertices_P
        Rv = np.stack([ct * v[:, 0] - st * v[:, 1], st * v[:, 0] + ct * v[:, 1]], axis=1)
        r = (tip - y[3:5] - Rv).reshape(-1)
        return r, Lc, Ls, Rv

    def _jacobians(self, Lc, Ls, Rv):
        """dr/dy (6x6) and dr/dphi (6x6) from the parts of :meth:`_residual_parts`."""
        # Planar derivative of L e(alpha) w.r.t. alpha is L (-sin, cos).
        J_y = np.zeros((6, 6))
        J_phi = np.zeros((6, 6))
        for k in range(NUM_LEGS):
            rows = slice(2 * k, 2 * k + 2)
            d_small = np.array([-Ls[k, 2], Lc[k, 2]])
            d_elbow = d_small + np.array([-Ls[k, 1], Lc[k, 1]])
            d_large = d_elbow + np.array([-Ls[k, 0], Lc[k, 0]])
            J_y[rows, k] = d_elbow
            J_y[rows, 3:5] = -np.eye(2)
            J_y[rows, 5] = -(_ROT90 @ Rv[k])
            J_phi[rows, k] = d_large
            J_phi[rows, NUM_LEGS + k] = d_small
        return J_y, J_phi

    def _fail(self, phi, r, iterations, why):
        norms = np.linalg.norm(r.reshape(NUM_LEGS, 2), axis=1)
        k = int(np.argmax(norms))
        raise ClosureError(
            f"loop of leg {k + 1} cannot close at phi={np.array2string(phi, precision=4)}: "
            f"residual {norms[k]:.3g} m after {iterations} Newton iterations ({why})",
            leg=k + 1,
            residual=float(norms[k]),
            phi=phi.copy(),
        )

    def _solve(self, phi, y0):
        y = self.y_home.copy() if y0 is None else np.array(y0, dtype=float)
        r, Lc, Ls, Rv = self._residual_parts(phi, y)
        err = np.max(np.abs(r))
        it = 0
        while err > self.tolerance:
            if it >= self.max_iterations:
                self._fail(phi, r, it, "no convergence")
            J_y, _ = self._jacobians(Lc, Ls, Rv)
            try:
                step = np.linalg.solve(J_y, r)
            except np.linalg.LinAlgError:
                self._fail(phi, r, it, "singular closure Jacobian")
            # Backtracking keeps Newton from jumping to another assembly mode.
            t = 1.0
            while True:
                y_new = y - t * step
                r_new, Lc_n, Ls_n, Rv_n = self._residual_parts(phi, y_new)
                err_new = np.max(np.abs(r_new))
                if err_new < err or t < 1e-4:
                    break
                t *= 0.5
            it += 1
            if not err_new < err:
                if err_new <= 10 * self.tolerance:
                    y, r, err = y_new, r_new, err_new
                    break
                self._fail(phi, r, it, "residual stopped decreasing")
            y, r, Lc, Ls, Rv, err = y_new, r_new, Lc_n, Ls_n, Rv_n, err_new
        return y, r, Lc, Ls, Rv, it

    def _q_from(self, phi, y):
        q = np.empty(self.num_positions)
        q[self._q_index_l] = phi[:NUM_LEGS]
        q[self._q_index_s] = phi[NUM_LEGS:]
        q[self._q_index_e] = y[:NUM_LEGS]
        # Plate yaw = home yaw + q_l1 + q_e1 + q_s1 + q_v1 (all axes are +z).
        q[self._q_index_v] = y[5] - (phi[0] + y[0] + phi[NUM_LEGS])
        return q

    # ----------------------------------------------------------------- public API
    def solve_closure(self, phi, guess=None) -> ClosureSolution:
        """The full configuration at the actuated angles phi (Newton, warm-startable).

        Args:
            phi: (6,) actuated angles (phi_l1..3, phi_s1..3) [rad].
            guess: a previous :class:`ClosureSolution`, a (6,) y or a (10,) plant q to
                start from; the home pose when None.

        Raises:
            ValueError: phi has the wrong shape or is not finite.
            ClosureError: no assembled configuration is reachable from the guess; the
                message names the leg with the largest residual and its size.
        """
        phi = _as_vector("phi", phi, 2 * NUM_LEGS)
        y0 = self._guess(guess)
        y, r, _, _, _, it = self._solve(phi, y0)
        return ClosureSolution(phi, y, self._q_from(phi, y), float(np.max(np.abs(r))), it)

    def _guess(self, guess):
        if guess is None:
            return None
        if isinstance(guess, ClosureSolution):
            return guess.y
        g = np.asarray(guess, dtype=float)
        if g.shape == (6,):
            return g
        if g.shape == (self.num_positions,):
            return self.y_from_positions(g)
        raise ValueError(f"guess must be a ClosureSolution, a (6,) y or a (10,) q; got shape {g.shape}")

    def y_from_positions(self, q) -> np.ndarray:
        """Elbows and plate pose of a plant configuration q (by leg 1's chain)."""
        q = np.asarray(q, dtype=float)
        phi = self.phi_from_positions(q)
        q_e = q[self._q_index_e]
        alpha = self.home_angles[0] + np.array(
            [phi[0], phi[0] + q_e[0], phi[0] + q_e[0] + phi[NUM_LEGS]]
        )
        L = self.lengths[0]
        tip = self.base[0] + (L[:, None] * np.stack([np.cos(alpha), np.sin(alpha)], 1)).sum(0)
        theta = phi[0] + q_e[0] + phi[NUM_LEGS] + q[self._q_index_v]
        ct, st = math.cos(theta), math.sin(theta)
        v = self.vertices_P[0]
        c = tip - np.array([ct * v[0] - st * v[1], st * v[0] + ct * v[1]])
        return np.concatenate([q_e, c, [theta]])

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
        tk = self._task(phi, phidot, self._guess(guess))
        G = tk.G.copy()
        G[:, NUM_LEGS:] = 0.0
        return TaskKinematics(tk.solution, tk.u, G, tk.u_dot, tk.Gdot_phidot, tk.D, tk.b)

    def _task(self, phi, phidot, y0) -> TaskKinematics:
        y, r, Lc, Ls, Rv, it = self._solve(phi, y0)
        J_y, J_phi = self._jacobians(Lc, Ls, Rv)
        try:
            D = -np.linalg.solve(J_y, J_phi)
        except np.linalg.LinAlgError:
            self._fail(phi, r, it, "singular closure Jacobian")
        ydot = D @ phidot
        # Angular rates of the three links of each leg.
        w1 = phidot[:NUM_LEGS]
        w2 = w1 + ydot[:NUM_LEGS]
        w3 = w2 + phidot[NUM_LEGS:]
        w2s = np.stack([w1 * w1, w2 * w2, w3 * w3], axis=1)
        c_tip = -np.stack([(w2s * Lc).sum(axis=1), (w2s * Ls).sum(axis=1)], axis=1)
        c = (c_tip + ydot[5] ** 2 * Rv).reshape(-1)
        b = -np.linalg.solve(J_y, c)
        sol = ClosureSolution(phi, y, self._q_from(phi, y), float(np.max(np.abs(r))), it)
        return TaskKinematics(sol, y[3:6].copy(), D[3:6].copy(), ydot[3:6], b[3:6], D, b)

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
        """
        D, b = tk.D, tk.b
        S = np.zeros((self.num_velocities, 2 * NUM_LEGS))
        s = np.zeros(self.num_velocities)
        S[self._v_index_l, np.arange(NUM_LEGS)] = 1.0
        S[self._v_index_s, NUM_LEGS + np.arange(NUM_LEGS)] = 1.0
        S[self._v_index_e] = D[:NUM_LEGS]
        S[self._v_index_v] = D[5] - D[0]
        S[self._v_index_v, 0] -= 1.0
        S[self._v_index_v, NUM_LEGS] -= 1.0
        s[self._v_index_e] = b[:NUM_LEGS]
        s[self._v_index_v] = b[5] - b[0]
        return S, s
